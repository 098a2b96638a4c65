"""A live view of a run from its bus: every node's liveliness and metrics, and swarm figures.

    from qrts_swarm.ops.live.monitor import snapshot, watch
    view = snapshot("runs/first")                 # one dict (below), after ~1 s of listening
    for view in watch("runs/first", interval=1.0):  # one dict a second until the loop breaks
        print(view["tick"], [m["id"] for m in view["members"] if m["alive"]])

Each dict: {"time": unix s, "run_id", "tick": the world's last tick (None before one), "members": [
{"id", "role", "pid", "host", "alive" (token present), "last_seen_s" (since its last metrics; None if
never), "tick", "ticks_per_s", "epsilon", "mcr" (world) / "reward" (agent), "msgs_in_per_s",
"msgs_out_per_s", "bytes_in_per_s", "bytes_out_per_s", "rejected", "dropped_in", "dropped_out",
"faults_active", "site" (a run with sites: the node's)}], "sites": (a run with sites) [{"site", "world", "alive",
"tick", "agents": its live agents}], "swarm": {"agents": live agents, "qsw_rows_filled": rows of Q_sw with a non-zero
value (coordinator; p2p: the fewest over the agents' views), "agreement": fraction of live agents
whose view digest equals the most common one at the latest digest tick all of them reported
(None until there is one), "agreement_tick"}}.
"""

from __future__ import annotations

import os
import time
from collections import Counter, defaultdict
from typing import Any, Iterator

from qrts_swarm.bus import Bus, Inbox, Membership, SessionOptions, keys
from qrts_swarm.ops.live.control import RunRef, open_bus, resolve

RATE_FIELDS = (("msgs_in", "msgs_in_per_s"), ("msgs_out", "msgs_out_per_s"), ("bytes_in", "bytes_in_per_s"),
               ("bytes_out", "bytes_out_per_s"))
COPIED_FIELDS = ("site", "tick", "ticks_per_s", "epsilon", "mcr", "reward", "rejected", "dropped_in", "dropped_out",
                 "faults_active", "rows_filled", "view_tick", "view_crc", "missed", "resyncs")
DIGESTS_KEPT = 64  # view digests kept per agent (ticks)


class Monitor:
    """Listens to a run's liveliness tokens and metrics; `view()` is the dict described in the module doc."""

    def __init__(self, run: str | os.PathLike | RunRef, options: SessionOptions | None = None, *,
                 bus: Bus | None = None):
        self.ref = run if isinstance(run, RunRef) else resolve(run, options.connect if options else ())
        self._own_bus = bus is None
        self.bus = bus if bus is not None else open_bus(self.ref, options, "monitor")
        self.metrics = Inbox()
        self.bus.subscribe(keys.metrics_all(self.ref.run_id), "metrics", self.metrics)
        self.membership = Membership(self.bus)
        self.latest: dict[tuple[str, str], dict[str, Any]] = {}
        self.previous: dict[tuple[str, str], dict[str, Any]] = {}
        self.digests: dict[str, dict[int, int]] = defaultdict(dict)  # agent -> {view_tick: view_crc}

    def poll(self, timeout: float = 0.0) -> int:
        """Take in the metrics that arrived (waiting up to `timeout` for the first); returns how many."""
        items = self.metrics.drain(timeout)
        for _, message in items:
            ident = (message["role"], message["id"])
            if ident in self.latest and self.latest[ident]["time"] < message["time"]:
                self.previous[ident] = self.latest[ident]
            self.latest[ident] = message
            if message["role"] == "agent" and "view_crc" in message:
                kept = self.digests[message["id"]]
                kept[int(message["view_tick"])] = int(message["view_crc"])
                while len(kept) > DIGESTS_KEPT:
                    kept.pop(min(kept))
        return len(items)

    def view(self) -> dict[str, Any]:
        now = time.time()
        alive = {(m.role, m.node_id) for m in self.membership.current()}
        known = {(m.role, m.node_id) for m in self.membership.history()} | set(self.latest)
        members = []
        for role, node_id in sorted(known):
            if role == "monitor":
                continue
            metrics = self.latest.get((role, node_id), {})
            row: dict[str, Any] = {"id": node_id, "role": role, "pid": metrics.get("pid"), "host": metrics.get("host"),
                                   "alive": (role, node_id) in alive,
                                   "last_seen_s": round(now - metrics["time"], 2) if metrics else None}
            row.update({f: metrics[f] for f in COPIED_FIELDS if f in metrics})
            before = self.previous.get((role, node_id))
            if before is not None and metrics["time"] > before["time"]:
                elapsed = metrics["time"] - before["time"]
                row.update({rate: round((metrics.get(f, 0) - before.get(f, 0)) / elapsed, 1) for f, rate in RATE_FIELDS})
            members.append(row)
        sites = self.sites(members)
        world = self.latest.get(("world", keys.WORLD_ID))
        # with sites, the slowest live world's tick: the swarm's lockstep is there
        tick = world["tick"] if world else min((s["tick"] for s in sites if s["alive"] and s["tick"] is not None),
                                               default=None)
        return {"time": round(now, 3), "run_id": self.ref.run_id, "tick": tick, "members": members,
                **({"sites": sites} if sites else {}), "swarm": self.swarm_figures(alive)}

    @staticmethod
    def sites(members: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """Per site (a run with sites: its worlds publish `site`): its world, whether alive, its tick, its live agents."""
        worlds = {m["site"]: m for m in members if m["role"] == "world" and m.get("site") is not None}
        return [{"site": s, "world": worlds[s]["id"], "alive": worlds[s]["alive"], "tick": worlds[s].get("tick"),
                 "agents": sum(1 for m in members if m["role"] == "agent" and m["alive"] and m.get("site") == s)}
                for s in sorted(worlds)]

    def swarm_figures(self, alive: set[tuple[str, str]]) -> dict[str, Any]:
        agents = sorted(node_id for role, node_id in alive if role == "agent")
        coordinator = self.latest.get(("coordinator", "coordinator"))
        if coordinator is not None and ("coordinator", "coordinator") in alive:
            filled = coordinator.get("rows_filled")
        else:
            counts = [self.latest[("agent", a)].get("rows_filled") for a in agents if ("agent", a) in self.latest]
            filled = min((c for c in counts if c is not None), default=None)
        agreement, at = self.agreement(agents)
        return {"agents": len(agents), "qsw_rows_filled": filled, "agreement": agreement, "agreement_tick": at}

    def agreement(self, agents: list[str]) -> tuple[float | None, int | None]:
        """(fraction of `agents` holding the most common view digest, tick) at the latest tick all reported."""
        if not agents or any(a not in self.digests for a in agents):
            return None, None
        common = set.intersection(*(set(self.digests[a]) for a in agents))
        if not common:
            return None, None
        tick = max(common)
        counts = Counter(self.digests[a][tick] for a in agents)
        return round(counts.most_common(1)[0][1] / len(agents), 3), tick

    def close(self) -> None:
        if self._own_bus:
            self.bus.close()

    def __enter__(self) -> "Monitor":
        return self

    def __exit__(self, *_exc: Any) -> None:
        self.close()


def snapshot(run: str | os.PathLike, options: SessionOptions | None = None, listen_s: float = 1.2) -> dict[str, Any]:
    """One view of the run after listening `listen_s` seconds (nodes publish metrics about once a second)."""
    with Monitor(run, options) as monitor:
        deadline = time.monotonic() + listen_s
        while time.monotonic() < deadline:
            monitor.poll(timeout=max(0.0, min(0.1, deadline - time.monotonic())))
        return monitor.view()


def watch(run: str | os.PathLike, interval: float = 1.0, options: SessionOptions | None = None) -> Iterator[dict[str, Any]]:
    """A view every `interval` seconds, for ever (break out of the loop to stop; the session closes)."""
    with Monitor(run, options) as monitor:
        next_at = time.monotonic() + interval
        while True:
            while time.monotonic() < next_at:
                monitor.poll(timeout=max(0.0, min(0.1, next_at - time.monotonic())))
            next_at += interval
            yield monitor.view()


COLUMNS = (("id", "id"), ("role", "role"), ("site", "site"), ("pid", "pid"), ("host", "host"), ("alive", "alive"),
           ("last_seen_s", "seen s"), ("tick", "tick"), ("ticks_per_s", "ticks/s"), ("epsilon", "eps"),
           ("mcr", "MCR"), ("msgs_in_per_s", "msg/s in"), ("msgs_out_per_s", "msg/s out"),
           ("bytes_in_per_s", "B/s in"), ("bytes_out_per_s", "B/s out"), ("rejected", "rejected"),
           ("dropped_in", "dropped in"), ("dropped_out", "dropped out"))


def _cell(row: dict[str, Any], field: str) -> str:
    value = row.get(field, row.get("reward") if field == "mcr" else None)
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "NO"
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:,.0f}"
    return str(value)


def _swarm_line(view: dict[str, Any]) -> str:
    swarm = view["swarm"]
    sites = "".join(f"  site {s['site']}: tick {s['tick']}, {s['agents']} agents" + ("" if s["alive"] else " (world down)")
                    for s in view.get("sites", []))
    return (f"run {view['run_id']}  tick {view['tick']}{sites}  agents {swarm['agents']}  Q_sw rows filled "
            f"{swarm['qsw_rows_filled']}  agreement {swarm['agreement']} (tick {swarm['agreement_tick']})")


def _columns(view: dict[str, Any]) -> tuple[tuple[str, str], ...]:
    """The table's columns: `site` only for a run with sites."""
    return COLUMNS if view.get("sites") else tuple(c for c in COLUMNS if c[0] != "site")


def render_text(view: dict[str, Any]) -> str:
    """A plain-text table of one view (for `monitor --once`)."""
    columns = _columns(view)
    rows = [[title for _, title in columns]] + [[_cell(m, f) for f, _ in columns] for m in view["members"]]
    widths = [max(len(r[i]) for r in rows) for i in range(len(columns))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join([_swarm_line(view), *lines])


def live(views: Iterator[dict[str, Any]]) -> None:
    """A rich.live table redrawn for every view until the iterator ends or Ctrl-C."""
    from rich.live import Live
    from rich.table import Table

    def table(view: dict[str, Any]) -> Table:
        grid = Table(title=_swarm_line(view))
        columns = _columns(view)
        for _, title in columns:
            grid.add_column(title, justify="right" if title not in ("id", "role", "host") else "left")
        for member in view["members"]:
            grid.add_row(*[_cell(member, f) for f, _ in columns], style=None if member["alive"] else "red")
        return grid

    with Live(auto_refresh=False) as screen:
        for view in views:
            screen.update(table(view), refresh=True)
