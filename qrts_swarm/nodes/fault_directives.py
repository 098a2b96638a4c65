"""Fault directives (`qrts-swarm fault`, ops.live.faults): what one node does with a `fault` message."""

from __future__ import annotations

from typing import Any

from qrts_swarm.bus import Bus


FAULT_OPS = ("link", "partition", "heal")


def apply_fault(bus: Bus, op: str, args: dict[str, Any]) -> int:
    """One fault directive on this node's bus; returns the fault entries it set (0: not for this node).

    link {src, dst, rate, delay_s, channel?}: messages from src to dst ("*" = any node) are dropped with
    probability rate and delayed delay_s; applied by the receiver dst (an "in" fault on src, or on
    `channel` when src is "*"), or by src itself on everything it sends when dst is "*".
    partition {groups: [[ids]...]}: a member of one group drops every message from the members of
    the others; nodes in no group (world, coordinator unless listed) stay linked to all.
    heal {}: clear every fault of this node.
    """
    me = bus.node_id
    if op == "heal":
        bus.clear_faults()
        return 1
    if op == "link":
        src, dst = str(args.get("src", "*")), str(args.get("dst", "*"))
        rate, delay = float(args.get("rate", 0.0)), float(args.get("delay_s", 0.0))
        if src == me and dst == "*":
            bus.set_fault("out", rate, delay)
            return 1
        if dst in (me, "*") and src != me:
            bus.set_fault("in", rate, delay, peer=src if src != "*" else str(args.get("channel") or "*"))
            return 1
        return 0
    if op == "partition":
        groups = [[str(member) for member in group] for group in args["groups"]]
        mine = [group for group in groups if me in group]
        if not mine:
            return 0
        others = {member for group in groups if group is not mine[0] for member in group} - set(mine[0])
        for member in sorted(others):
            bus.set_fault("in", 1.0, peer=member)
        return len(others)
    raise ValueError(f"unknown fault op {op!r}: use one of {', '.join(FAULT_OPS)}")
