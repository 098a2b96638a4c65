"""Fault injection in a live run: link faults and partitions applied by every node's bus, signals via the launcher.

    from qrts_swarm.ops.live.faults import Faults
    with Faults("runs/first") as faults:
        faults.link(src="a0", dst="a1", rate=0.3)       # a1 drops 30 % of what it receives from a0
        faults.link(src="*", dst="*", rate=0.3, channel="q")  # every node drops 30 % of the Q-row messages
        faults.partition([["a0", "a1"], ["a2", "a3"]])  # each side drops the other's messages
        faults.heal()                                   # every node clears its faults
        report = faults.chaos(duration_s=20, seed=1)

A directive is one `fault` message on `fault/req`; every node applies it to its own `Bus`
(`set_fault` / `clear_faults`, see nodes.fault_directives.apply_fault) and replies on `fault/reply/<request_id>`
with its active faults; `inject` returns those replies once every live node answered (re-sending
the same directive, which is idempotent, until then or the timeout). A directive applies to the
nodes live when it is sent: a node started later starts without faults (send it again). kill / stop / cont are
real signals sent by the launcher (ops.live.control). The launcher records every directive in
summary.json "faults".

Chaos report (`chaos`), figures defined:
- longest_stall_s: the largest gap between two consecutive `tick` messages seen during the chaos.
- recovery_s (per fault): from the fault's end (heal / SIGCONT / respawn) to the first moment the
  world's tick rate over RECOVERY_WINDOW_S is back to half its rate before the chaos.
- knowledge_lost_rows: after healing and SETTLE_S: rows that some agent published non-zero (every
  `q/<agent>` message seen) minus the rows filled in Q_sw (coordinator mode: the coordinator's
  Q_sw; p2p: the emptiest agent's view), counted; 0 = nothing an agent shared was lost.
"""

from __future__ import annotations

import json
import random
import time
from typing import Any

import numpy as np

from qrts_swarm.bus import Inbox, keys
from qrts_swarm.ops.live.control import RESEND_EVERY_S, Control, OpsError, new_request_id
from qrts_swarm.ops.live.monitor import Monitor

REPLY_TIMEOUT_S = 3.0
SETTLE_S = 3.0
RECOVERY_WINDOW_S = 0.5
CHAOS_KINDS = ("drop", "delay", "partition", "stop", "kill")
NODE_ROLES = ("world", "agent", "coordinator")  # the roles that apply fault directives


class Faults(Control):
    """A Control session that also sends fault directives (every node applies them); works on a run
    without a launcher too (nodes started by hand), except for kill / stop / cont / spawn."""

    needs_launcher = False

    def __post_init__(self) -> None:
        super().__post_init__()
        roles = ("world", "agent", "coordinator")
        if not any(self.membership.wait_for(role, 1, timeout=0.5) for role in roles):
            self.bus.close()
            raise OpsError(f"run {self.ref.run_id}: no node on {', '.join(self.ref.connect)} (is the run live?)")

    def inject(self, op: str, args: dict[str, Any] | None = None, timeout: float = REPLY_TIMEOUT_S) -> list[dict]:
        """Send one fault directive; every live node's reply result ({node, role, applied, faults})."""
        request_id = new_request_id()
        replies = self.bus.inbox(keys.fault_reply(self.bus.run_id, request_id), "reply")
        def live() -> set[str]:  # a node that hangs or dies meanwhile is no longer waited for
            return {m.node_id for m in self.membership.current() if m.role in NODE_ROLES}

        expected = live()
        answered: dict[str, dict] = {}
        errors: list[str] = []
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not expected <= set(answered):
            expected &= live()
            self.bus.put(keys.fault(self.bus.run_id), "fault", op=op, args=args or {}, request_id=request_id)
            until = min(deadline, time.monotonic() + RESEND_EVERY_S)
            while time.monotonic() < until and not expected <= set(answered):
                item = replies.get(max(0.0, until - time.monotonic()))
                if item is None:
                    continue
                reply = item[1]
                if reply["ok"]:
                    answered[reply["result"]["node"]] = reply["result"]
                else:
                    errors.append(reply.get("error", "refused"))
        if errors:
            raise OpsError(f"{op}: {errors[0]}")
        missing = sorted(expected - set(answered))
        if missing:
            raise OpsError(f"{op}: no answer from {', '.join(missing)} within {timeout:.0f} s")
        return [answered[n] for n in sorted(answered)]

    def link(self, src: str = "*", dst: str = "*", rate: float = 0.0, delay_s: float = 0.0,
             channel: str | None = None) -> list[dict]:
        """Drop `rate` of the messages from src to dst and delay them `delay_s` ("*" = every node);
        `channel` (e.g. "q", "tick", "act") limits a src="*" fault to one kind of traffic."""
        if not 0.0 <= rate <= 1.0:
            raise OpsError(f"--rate {rate}: use a probability in [0, 1]")
        if not 0.0 <= delay_s <= 60.0:
            raise OpsError(f"--delay {delay_s}: use seconds in [0, 60]")
        return self.inject("link", {"src": src, "dst": dst, "rate": rate, "delay_s": delay_s,
                                    **({"channel": channel} if channel else {})})

    def node(self, node_id: str, rate: float = 0.0, delay_s: float = 0.0) -> list[dict]:
        """Every link of one node: what it sends and what it receives."""
        out = self.link(src=node_id, dst="*", rate=rate, delay_s=delay_s)
        self.link(src="*", dst=node_id, rate=rate, delay_s=delay_s)
        return out

    def partition(self, groups: list[list[str]]) -> list[dict]:
        if len(groups) < 2 or any(not g for g in groups):
            raise OpsError("partition: give at least two non-empty groups, e.g. a0,a1 a2,a3")
        flat = [member for group in groups for member in group]
        if len(flat) != len(set(flat)):
            raise OpsError("partition: a node is in two groups")
        for member in flat:
            try:
                keys.check_id(member)
            except keys.BadKey as exc:
                raise OpsError(f"partition: {exc}") from None
        return self.inject("partition", {"groups": groups})

    def heal(self) -> list[dict]:
        return self.inject("heal", {})

    def chaos(self, duration_s: float, seed: int, *, hold_s: tuple[float, float] = (1.0, 3.0),
              gap_s: tuple[float, float] = (0.5, 1.5), kinds: tuple[str, ...] = CHAOS_KINDS) -> dict[str, Any]:
        """A random schedule of faults (seeded) for `duration_s`, each held then healed; the report above."""
        rng = random.Random(seed)
        ticks = Inbox()
        self.bus.subscribe(keys.tick(self.bus.run_id), "tick", lambda _k, m: ticks(time.monotonic(), m["tick"]))  # (time, tick) pairs
        published = np.zeros(162, dtype=bool)

        def on_rows(_key: str, message: dict) -> None:
            published[message["states"][np.any(message["values"] != 0, axis=1)]] = True

        self.bus.subscribe(keys.q_rows_all(self.bus.run_id), "q_rows", on_rows)
        monitor = Monitor(self.ref, bus=self.bus)
        arrivals: list[tuple[float, int]] = []

        def take_ticks() -> None:
            arrivals.extend(ticks.drain())

        before_rate = _rate_before(ticks, arrivals)
        events: list[dict[str, Any]] = []
        started = time.monotonic()
        while time.monotonic() - started < duration_s:
            kind = rng.choice(kinds)
            agents = [m.node_id for m in self.membership.current("agent")]
            if not agents:
                raise OpsError("chaos: no live agent in the run")
            victim = rng.choice(agents)
            hold = rng.uniform(*hold_s)
            event: dict[str, Any] = {"kind": kind, "at_s": round(time.monotonic() - started, 3), "hold_s": round(hold, 3)}
            if kind == "drop":
                event.update(node=victim, rate=round(rng.uniform(0.2, 0.6), 2))
                self.node(victim, rate=event["rate"])
            elif kind == "delay":
                event.update(node=victim, delay_s=round(rng.uniform(0.01, 0.1), 3))
                self.node(victim, delay_s=event["delay_s"])
            elif kind == "partition":
                shuffled = agents[:]
                rng.shuffle(shuffled)
                cut = max(1, len(shuffled) // 2)
                event["groups"] = [sorted(shuffled[:cut]), sorted(shuffled[cut:])]
                if event["groups"][1]:
                    self.partition(event["groups"])
            elif kind == "stop":
                event["node"] = victim
                self.stop(victim)
            elif kind == "kill":
                event["node"] = victim
                self.kill(victim)
            _wait(hold, take_ticks)
            if kind == "stop":
                self.cont(victim)
            elif kind == "kill":
                self.membership.wait_gone("agent", victim, timeout=2.0)
                self.spawn(victim)
            else:
                self.heal()
            event["ended_s"] = round(time.monotonic() - started, 3)
            events.append(event)
            _wait(rng.uniform(*gap_s), take_ticks)
        self.heal()
        _wait(SETTLE_S, take_ticks)
        monitor.poll()
        view = monitor.view()
        take_ticks()
        base = started  # event times are relative to the chaos start
        for event in events:
            event["recovery_s"] = _recovery(arrivals, base + event["ended_s"], before_rate)
        gaps = np.diff([t for t, _ in arrivals]) if len(arrivals) > 1 else np.zeros(1)
        filled = view["swarm"]["qsw_rows_filled"]
        recoveries = [e["recovery_s"] for e in events if e["recovery_s"] is not None]
        return {"run_id": self.ref.run_id, "seed": seed, "duration_s": duration_s, "faults": events,
                "faults_applied": len(events), "ticks": [arrivals[0][1], arrivals[-1][1]] if arrivals else None,
                "tick_rate_before": round(before_rate, 1), "longest_stall_s": round(float(gaps.max()), 3),
                "recovery_s_median": round(float(np.median(recoveries)), 3) if recoveries else None,
                "recovery_s_max": round(max(recoveries), 3) if recoveries else None,
                "published_rows": int(published.sum()), "qsw_rows_filled": filled,
                "knowledge_lost_rows": None if filled is None else max(0, int(published.sum()) - int(filled)),
                "agreement": view["swarm"]["agreement"]}


def _wait(seconds: float, during) -> None:
    until = time.monotonic() + seconds
    while time.monotonic() < until:
        time.sleep(min(0.05, max(0.0, until - time.monotonic())))  # a fixed schedule, not a synchronisation
        during()


def _rate_before(ticks: Inbox, arrivals: list[tuple[float, int]], listen_s: float = 1.5) -> float:
    """The world's tick rate before the chaos (ticks per second over `listen_s`)."""
    until = time.monotonic() + listen_s
    while time.monotonic() < until:
        item = ticks.get(max(0.0, until - time.monotonic()))
        if item is not None:
            arrivals.append(item)
    if len(arrivals) < 2:
        raise OpsError("chaos: the world is not ticking (no tick messages in 1.5 s)")
    return (arrivals[-1][1] - arrivals[0][1]) / max(1e-6, arrivals[-1][0] - arrivals[0][0])


def _recovery(arrivals: list[tuple[float, int]], ended: float, before_rate: float) -> float | None:
    """Seconds after `ended` until a RECOVERY_WINDOW_S window of ticks runs at >= half `before_rate`."""
    times = np.array([t for t, _ in arrivals])
    ticks = np.array([k for _, k in arrivals])
    for i in np.flatnonzero(times >= ended):
        j = np.searchsorted(times, times[i] + RECOVERY_WINDOW_S)
        if j >= len(times):
            return None
        if (ticks[j] - ticks[i]) / (times[j] - times[i]) >= before_rate / 2:
            return round(float(times[i] - ended), 3)
    return None


def report_json(report: dict[str, Any]) -> str:
    return json.dumps(report, default=lambda o: o.item() if hasattr(o, "item") else str(o))


__all__ = ["Faults", "OpsError", "CHAOS_KINDS", "report_json"]
