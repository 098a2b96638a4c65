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
- knowledge_lost_rows: after healing and SETTLE_S, with the world stopped for SETTLE_IN_FLIGHT_S (no
  row in flight): the set of (agent, state, action, tick) updates that did not reach the swarm table.
  Coordinator mode: entries of the coordinator's copy of an agent's table (`qsw/member/<id>`) equal to
  neither the agent's newest published row (its table at the chaos start, then every `q/<agent>`
  message seen) nor its current table (`q/<agent>/table`: a newer row the observer missed). p2p and
  relay: entries of an agent's view (`q/<agent>/view`) smaller in magnitude than eq. 3 over every
  agent's current table (the update eq. 3 takes there is the one that did not arrive; a view holding
  MORE, e.g. a restarted peer's rows it lost itself, is not counted, so a missed update that only
  lowered the winning value is not seen either). Its size; the first 20 in `knowledge_lost`.
Roles, hit in turn (a seeded order each round): agents (drop, delay, partition, stop, kill), the world
and the coordinator (partition alone against every other node, stop, kill then spawn), the router
(stop, kill: the launcher continues or restarts it itself).
"""

from __future__ import annotations

import json
import random
import threading
import time
from typing import Any

import numpy as np

from qrts_swarm.bus import Inbox, keys
from qrts_swarm.core.qrts import swarm_aggregate
from qrts_swarm.core.state import N_STATES
from qrts_swarm.ops.live.control import RESEND_EVERY_S, Control, OpsError, new_request_id
from qrts_swarm.ops.live.monitor import Monitor

REPLY_TIMEOUT_S = 3.0
SETTLE_S = 3.0
RECOVERY_WINDOW_S = 0.5
CHAOS_KINDS = ("drop", "delay", "partition", "stop", "kill")
CHAOS_ROLES = ("agent", "world", "coordinator", "router")
ROLE_KINDS = {"agent": CHAOS_KINDS, "world": ("partition", "stop", "kill"), "coordinator": ("partition", "stop", "kill"),
              "router": ("stop", "kill")}  # the router applies no directives: it is only signalled
NODE_ROLES = ("world", "agent", "coordinator")  # the roles that apply fault directives
SETTLE_IN_FLIGHT_S = 1.0  # the world stopped: rows still travelling arrive within this
RESTART_TIMEOUT_S = 20.0  # a killed router is back (the launcher restarts it) and the world ticks again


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
              gap_s: tuple[float, float] = (0.5, 1.5), kinds: tuple[str, ...] = CHAOS_KINDS,
              roles: tuple[str, ...] = CHAOS_ROLES) -> dict[str, Any]:
        """A random schedule of faults (seeded) on nodes of `roles` for `duration_s`, each held then healed;
        the report of the module docstring."""
        usable = [r for r in roles if r in ROLE_KINDS and set(ROLE_KINDS[r]) & set(kinds)]
        if not usable:
            raise OpsError(f"chaos: no fault of {', '.join(kinds)} applies to {', '.join(roles)} "
                           f"(e.g. the router takes only stop and kill)")
        rng = random.Random(seed)
        ticks = Inbox()
        self.bus.subscribe(keys.tick(self.bus.run_id), "tick", lambda _k, m: ticks(time.monotonic(), m["tick"]))  # (time, tick) pairs
        rows = PublishedRows()
        self.bus.subscribe(keys.q_rows_all(self.bus.run_id), "q_rows", rows.take)
        for _, m in self.bus.get(keys.q_table_all(self.bus.run_id), "table", timeout=REPLY_TIMEOUT_S):
            rows.start_table(m["owner"], m["tick"], m["q"])  # after subscribing: no row falls between the two
        coordinated = bool(self.membership.ids("coordinator"))
        launched = {m["role"] for m in self.list() if m.get("started_by") == "launcher"}
        monitor = Monitor(self.ref, bus=self.bus)
        arrivals: list[tuple[float, int]] = []

        def take_ticks() -> None:
            arrivals.extend(ticks.drain())

        before_rate = _rate_before(ticks, arrivals)
        events: list[dict[str, Any]] = []
        turn: list[str] = []
        started = time.monotonic()
        while time.monotonic() - started < duration_s:
            agents = [m.node_id for m in self.membership.current("agent")]
            if not agents:
                raise OpsError("chaos: no live agent in the run")
            present = [r for r in roles if set(ROLE_KINDS[r]) & set(kinds)
                       and (r == "agent" or (r == "router" and "router" in launched) or self.membership.ids(r))]
            if not present:
                raise OpsError(f"chaos: no node of {', '.join(usable)} is in the run")
            if not turn:  # every present role in turn (a seeded order per round): each one is hit
                turn = rng.sample(present, len(present))
            role = turn.pop()
            if role not in present:
                continue
            kind = rng.choice([k for k in ROLE_KINDS[role] if k in kinds])
            victim = rng.choice(agents) if role == "agent" else role
            hold = rng.uniform(*hold_s)
            event: dict[str, Any] = {"kind": kind, "role": role, "node": victim,
                                     "at_s": round(time.monotonic() - started, 3), "hold_s": round(hold, 3)}
            self._start_fault(event, rng, agents)
            _wait(hold, take_ticks)
            self._end_fault(event)
            event["ended_s"] = round(time.monotonic() - started, 3)
            events.append(event)
            _wait(rng.uniform(*gap_s), take_ticks)
        self.heal()
        _wait(SETTLE_S, take_ticks)
        monitor.poll()
        view = monitor.view()
        take_ticks()
        lost = self._knowledge_lost(rows, coordinated)
        for event in events:  # event times are relative to the chaos start
            event["recovery_s"] = _recovery(arrivals, started + event["ended_s"], before_rate)
        gaps = np.diff([t for t, _ in arrivals]) if len(arrivals) > 1 else np.zeros(1)
        recoveries = [e["recovery_s"] for e in events if e["recovery_s"] is not None]
        return {"run_id": self.ref.run_id, "seed": seed, "duration_s": duration_s, "faults": events,
                "faults_applied": len(events), "roles_hit": sorted({e["role"] for e in events}),
                "ticks": [arrivals[0][1], arrivals[-1][1]] if arrivals else None,
                "tick_rate_before": round(before_rate, 1), "longest_stall_s": round(float(gaps.max()), 3),
                "recovery_s_median": round(float(np.median(recoveries)), 3) if recoveries else None,
                "recovery_s_max": round(max(recoveries), 3) if recoveries else None,
                "published_updates": rows.updates, "knowledge_checked_against": "coordinator" if coordinated else "views",
                "knowledge_lost_rows": len(lost), "knowledge_lost": sorted(lost)[:20],
                "agreement": view["swarm"]["agreement"]}

    def _start_fault(self, event: dict[str, Any], rng: random.Random, agents: list[str]) -> None:
        kind, victim = event["kind"], event["node"]
        if kind == "drop":
            event["rate"] = round(rng.uniform(0.2, 0.6), 2)
            self.node(victim, rate=event["rate"])
        elif kind == "delay":
            event["delay_s"] = round(rng.uniform(0.01, 0.1), 3)
            self.node(victim, delay_s=event["delay_s"])
        elif kind == "partition":
            if event["role"] == "agent":
                shuffled = agents[:]
                rng.shuffle(shuffled)
                cut = max(1, len(shuffled) // 2)
                event["groups"] = [sorted(shuffled[:cut]), sorted(shuffled[cut:])]
            else:  # the world or the coordinator alone on one side, every other node on the other
                others = [m.node_id for m in self.membership.current() if m.role in NODE_ROLES and m.node_id != victim]
                event["groups"] = [[victim], sorted(others)]
            if event["groups"][1]:
                self.partition(event["groups"])
        elif kind == "stop":
            self.stop(victim, for_s=event["hold_s"] if event["role"] == "router" else None)
        elif kind == "kill":
            self.kill(victim)

    def _end_fault(self, event: dict[str, Any]) -> None:
        kind, role, victim = event["kind"], event["role"], event["node"]
        if role == "router" and kind in ("stop", "kill"):  # the launcher continues or restarts it by itself
            _wait_ticking(self, RESTART_TIMEOUT_S)
        elif kind == "stop":
            self.cont(victim)
        elif kind == "kill":
            self.membership.wait_gone(role, victim, timeout=2.0)
            if role == "agent":
                self.spawn(victim)
            else:
                self.spawn(role=role)
        else:
            self.heal()

    def _knowledge_lost(self, rows: "PublishedRows", coordinated: bool) -> set[tuple[str, int, int, int]]:
        """The (agent, state, action, tick) updates agents published that did not reach the swarm table (see
        the module docstring). The world is stopped meanwhile, so no row is in flight."""
        self.stop("world")
        try:
            time.sleep(SETTLE_IN_FLIGHT_S)
            run = self.bus.run_id
            current = {m["owner"]: m["q"] for _, m in self.bus.get(keys.q_table_all(run), "table", timeout=REPLY_TIMEOUT_S)}
            if coordinated:  # one query per agent: the coordinator answers no wildcard on its members
                held = {m["owner"]: m["q"] for agent in sorted(set(rows.tables) | set(current))
                        for _, m in self.bus.get(keys.qsw_member(run, agent), "table", timeout=REPLY_TIMEOUT_S)}
                return rows.missing_from_members(held, current)
            views = [m["q"] for _, m in self.bus.get(keys.q_view_all(run), "table", timeout=REPLY_TIMEOUT_S)]
            return rows.missing_from_views(views, current)
        finally:
            self.cont("world")


class PublishedRows:
    """Every agent's newest published row per state: its table at the chaos start, then each `q_rows` in
    arrival order (one publisher's messages arrive in order; ticks replay after a world restart), with
    the tick it was sent at."""

    def __init__(self):
        self.tables: dict[str, np.ndarray] = {}
        self.ticks: dict[str, np.ndarray] = {}
        self.updates = 0
        self._lock = threading.Lock()  # rows arrive on Zenoh's thread

    def _of(self, agent: str) -> tuple[np.ndarray, np.ndarray]:
        if agent not in self.tables:
            self.tables[agent], self.ticks[agent] = np.zeros((N_STATES, 3)), np.full(N_STATES, -1, dtype=np.int64)
        return self.tables[agent], self.ticks[agent]

    def start_table(self, agent: str, tick: int, q: np.ndarray) -> None:
        """The table an agent answered with: the states no row of it was seen for yet (a row seen is as new)."""
        with self._lock:
            table, ticks = self._of(agent)
            unseen = ticks < 0
            table[unseen], ticks[unseen] = q[unseen], tick

    def take(self, _key: str, message: dict) -> None:
        with self._lock:
            table, ticks = self._of(message["agent"])
            table[message["states"]], ticks[message["states"]] = message["values"], message["tick"]
            self.updates += int(message["states"].size)

    def missing_from_members(self, held: dict[str, np.ndarray], current: dict[str, np.ndarray]
                             ) -> set[tuple[str, int, int, int]]:
        """Entries of the coordinator's copy of an agent's table equal to neither the agent's newest published
        row nor its current table (a newer update the observer may have missed)."""
        with self._lock:
            lost = set()
            for agent in set(self.tables) | set(current):
                published, ticks = self._of(agent)
                now = current.get(agent, published)
                copy = held.get(agent, np.zeros_like(published))
                for s, k in zip(*np.nonzero((copy != published) & (copy != now))):
                    lost.add((agent, int(s), int(k), int(ticks[s])))
            return lost

    def missing_from_views(self, views: list[np.ndarray], current: dict[str, np.ndarray]
                           ) -> set[tuple[str, int, int, int]]:
        """Entries where an agent's view holds less than eq. 3 over every agent's current table: the update
        eq. 3 takes there (its agent, and the tick it was published at, -1 if unseen) did not reach it."""
        with self._lock:
            agents = sorted(current)
            stacked = np.stack([current[a] for a in agents])
            expected = swarm_aggregate(stacked)
            winner = np.argmax(stacked == expected[None], axis=0)  # whose row eq. 3 takes, per entry
            lost = set()
            for view in views:
                view = np.asarray(view)
                for s, k in zip(*np.nonzero((view != expected) & (np.abs(view) <= np.abs(expected)))):
                    agent = agents[winner[s, k]]
                    lost.add((agent, int(s), int(k), int(self._of(agent)[1][s])))
            return lost


def _wait_ticking(faults: "Faults", timeout: float) -> None:
    """Until the world's ticks reach this session again (after the router came back), or `timeout`."""
    seen = Inbox()
    faults.bus.subscribe(keys.tick(faults.bus.run_id), "tick", seen)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and seen.get(0.1) is None:
        pass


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
