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

Chaos report (`chaos`), figures defined. Every fault has a planned end (its start + its hold); the
observation of the tick stream runs from 1.5 s before the chaos (the rate before) through the faults, the
final heal and SETTLE_S, and on (up to RESTART_TIMEOUT_S) while a node live at the start is missing or no
tick came in the last TICKING_S.
- faults: per event its times in s from the chaos start: at_s, planned_end_s, ended_s (when its end was
  done: heal / SIGCONT / respawn answered; for the router, end_seen_by "process": when its process on
  this host was seen running again, or "traffic": when a tick or the directive's reply first came
  through it; null if never) and late_s (ended - planned); for the router also seen_back_s, when this
  session saw traffic through it again (its own link reconnects later; the next fault waits for it).
  The router can carry no directive while
  stopped: the launcher sends its SIGCONT after the hold (`stop --for`); a router still stopped
  HEAL_GRACE_S after the planned end is continued by this tool itself (SIGCONT when it runs on this
  host, and a `cont` through the launcher) every RESEND_EVERY_S, counted in heal_retries. late_heals:
  the faults that ended more than LATE_S late, or never.
- longest_stall_s: the largest gap in the tick stream over the whole observation, between two
  consecutive `tick` messages or from the last one to the end of the observation (longest_stall_open);
  longest_stall_at_s: where it began.
- stopped: no tick in the last STOPPED_S of the observation, every fault healed; stopped_at_tick and
  stopped_at_s: the last tick seen and when.
- recovery_s (per fault): from its PLANNED end (the earliest it could end, so never shorter than the
  truth) to the first moment the world's tick rate over RECOVERY_WINDOW_S is back to half its rate before
  the chaos; null (and recovered false, listed in unrecovered_faults) if that never happened in the
  observation. recovery_s_median / _max count such a fault as endless: null where that decides them.
- knowledge_lost_rows: after healing and SETTLE_S, with the world stopped for SETTLE_IN_FLIGHT_S (no
  row in flight; a swarm that stopped by itself is left as it is): the set of (agent, state, action,
  tick) updates that did not reach the swarm table.
  Coordinator mode: entries of the coordinator's copy of an agent's table (`qsw/member/<id>`) equal to
  neither the agent's newest published row (its table at the chaos start, then every `q/<agent>`
  message seen) nor its current table (`q/<agent>/table`: a newer row the observer missed). p2p and
  relay: entries of an agent's view (`q/<agent>/view`) smaller in magnitude than eq. 3 over every
  agent's current table (the update eq. 3 takes there is the one that did not arrive; a view holding
  MORE, e.g. a restarted peer's rows it lost itself, is not counted, so a missed update that only
  lowered the winning value is not seen either). Its size; the first 20 in `knowledge_lost`.
- agreement (at agreement_tick): the monitor's, after the settle.
- verdict: {ok, problems}, a problem each (reason, detail, and its node or tick): knowledge_lost,
  stopped, not_back (a node live at the start that is not at the end, with the error of its respawn or
  SIGCONT if one failed; or the router when the launcher does not answer through it), fault_failed (a
  fault that could not be applied, a router not back or carrying no traffic within RESTART_TIMEOUT_S,
  no live agent left for as long (the chaos ends there), the final heal or the knowledge check
  refused). `fault chaos` exits 1 then.
Roles, hit in turn (a seeded order each round): agents (drop, delay, partition, stop, kill), the world
and the coordinator (partition alone against every other node, stop, kill then spawn), the router
(stop, kill: the launcher continues or restarts it itself).
"""

from __future__ import annotations

import bisect
import json
import os
import random
import signal
import socket
import threading
import time
from typing import Any, NamedTuple

import numpy as np

from qrts_swarm.bus import Inbox, keys
from qrts_swarm.core.qrts import swarm_aggregate
from qrts_swarm.core.state import N_STATES
from qrts_swarm.core.sites import agent_site
from qrts_swarm.nodes.run_config import fetch_config
from qrts_swarm.ops.live.control import RESEND_EVERY_S, Control, OpsError, Pending, new_request_id, request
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
RESTART_TIMEOUT_S = 20.0  # how long a router, a node or the tick stream is waited for to come back before it is reported
TICKING_S = 1.0  # after the settle, a tick this recent says the swarm ticks (else it is waited for)
STOPPED_S = 5.0  # no tick for this long at the end of the observation, every fault healed: the swarm stopped
HEAL_GRACE_S = 1.0  # a router still stopped (or unseen) this long after its planned end is continued from here
LATE_S = 0.5  # a fault ended more than this after its planned end is listed in `late_heals`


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

    def partition_sites(self, groups: list[list[int]]) -> list[dict]:
        """A partition between groups of sites (a run with sites): each group is its sites' worlds and the agents
        of those sites alive now (agent a<i> is in site i mod K), so the sites learn apart until `heal`."""
        cfg = fetch_config(self.bus)
        if cfg is None:
            raise OpsError(f"run {self.ref.run_id}: no world answered with the run's config; is the run live?")
        flat = [site for group in groups for site in group]
        if cfg.sites < 2 or any(not 0 <= site < cfg.sites for site in flat):
            raise OpsError(f"partition --sites: this run has {cfg.sites} site(s), numbered 0 to {cfg.sites - 1}")
        if len(flat) != len(set(flat)):
            raise OpsError("partition --sites: a site is in two groups")
        agents = self.membership.ids("agent")
        return self.partition([[keys.site_world_id(s) for s in group] + [a for a in agents if agent_site(a, cfg.sites) in group]
                               for group in groups])

    def heal(self) -> list[dict]:
        return self.inject("heal", {})

    def chaos(self, duration_s: float, seed: int, *, hold_s: tuple[float, float] = (1.0, 3.0),
              gap_s: tuple[float, float] = (0.5, 1.5), kinds: tuple[str, ...] = CHAOS_KINDS,
              roles: tuple[str, ...] = CHAOS_ROLES) -> dict[str, Any]:
        """A random schedule of faults (seeded) on nodes of `roles` for `duration_s`, each held then healed;
        the report of the module docstring (its `verdict` says whether the swarm came through)."""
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
        expected = {(m.role, m.node_id) for m in self.membership.current() if m.role in NODE_ROLES}  # live at the end too
        monitor = Monitor(self.ref, bus=self.bus)
        arrivals: list[tuple[float, int]] = []
        problems: list[dict[str, Any]] = []

        def take_ticks() -> None:
            arrivals.extend(ticks.drain())

        before_rate = _rate_before(ticks, arrivals)
        events: list[dict[str, Any]] = []
        daters: list[threading.Thread] = []  # router stops dated by their process (_date_by_process)
        turn: list[str] = []
        started, started_at = time.monotonic(), time.time()
        if not self.membership.ids("agent"):
            raise OpsError("chaos: no live agent in the run")
        while time.monotonic() - started < duration_s:
            self.membership.wait_for("agent", 1, timeout=RESTART_TIMEOUT_S)  # e.g. tokens coming back after the router
            agents = [m.node_id for m in self.membership.current("agent")]
            if not agents:
                problems.append({"reason": "fault_failed", "detail": f"no live agent at "
                                 f"{time.monotonic() - started:.1f} s: the chaos ended there"})
                break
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
            at = time.monotonic()
            planned = at + hold  # the end is due then, whatever the start cost
            event: dict[str, Any] = {"kind": kind, "role": role, "node": victim, "at_s": round(at - started, 3),
                                     "hold_s": round(hold, 3), "planned_end_s": round(planned - started, 3)}
            events.append(event)
            try:
                router = self._start_router_fault(event) if role == "router" else self._start_fault(event, rng, agents)
            except OpsError as exc:
                event.update(applied=False, error=str(exc), ended_s=None, late_s=None)
                problems.append({"reason": "fault_failed", "node": victim,
                                 "detail": f"{kind} of {victim} at {event['at_s']} s could not be applied: {exc}"})
            else:
                event["applied"] = True
                _wait_until(planned, take_ticks)
                if role == "router":
                    ended, seen = self._end_router_fault(event, *router, planned, arrivals, take_ticks)
                    event["seen_back_s"] = None if seen is None else round(seen - started, 3)
                else:
                    ended, seen = self._end_fault(event), True
                event["ended_s"] = None if ended is None else round(ended - started, 3)
                event["late_s"] = None if ended is None else round(ended - planned, 3)
                if role == "router" and kind == "stop" and router[1] and event.get("end_seen_by") == "traffic":
                    daters.append(_date_by_process(event, router[1], started, planned))
                if ended is None or seen is None:  # only a router fault: not back, or no traffic through it
                    problems.append({"reason": "fault_failed", "node": victim,
                                     "detail": f"{kind} of {victim} at {event['at_s']} s: {event['error']}"})
            _wait(rng.uniform(*gap_s), take_ticks)
        try:
            self.heal()
        except OpsError as exc:
            problems.append({"reason": "fault_failed", "detail": f"the final heal: {exc}"})
        for dater in daters:
            dater.join(timeout=RESTART_TIMEOUT_S)
        chaos_s = time.monotonic() - started
        _wait(SETTLE_S, take_ticks)
        back_by = time.monotonic() + RESTART_TIMEOUT_S  # only a missing node or a silent tick stream waits this long
        while time.monotonic() < back_by and (self._missing(expected) or time.monotonic() - arrivals[-1][0] > TICKING_S):
            _wait(0.1, take_ticks)
        observed = time.monotonic()
        take_ticks()
        del arrivals[bisect.bisect_right(arrivals, (observed, float("inf"))):]  # the observation ends here
        missing = self._missing(expected)
        router_answers = "router" not in launched or self._answers_through_router()
        monitor.poll()
        view = monitor.view()
        stall = longest_stall(arrivals, observed)
        silent_s = observed - arrivals[-1][0]
        stopped = silent_s >= STOPPED_S
        try:
            lost: set[tuple[str, int, int, int]] | None = self._knowledge_lost(
                rows, coordinated, freeze=not stopped and ("world", "world") not in missing)
        except OpsError as exc:
            lost = None
            problems.append({"reason": "fault_failed", "detail": f"the knowledge check: {exc}"})
        for event in events:  # from the planned end: the earliest the fault could end, so never shorter than it was
            event["recovery_s"] = _recovery(arrivals, started + event["planned_end_s"], before_rate)
            event["recovered"] = event["recovery_s"] is not None
        if lost:
            problems.append({"reason": "knowledge_lost", "rows": len(lost),
                             "detail": f"{len(lost)} published update(s) did not reach the swarm table"})
        if stopped:
            problems.append({"reason": "stopped", "tick": arrivals[-1][1],
                             "detail": f"the swarm stopped ticking at tick {arrivals[-1][1]} "
                                       f"({silent_s:.1f} s without a tick at the end)"})
        errors = {e["node"]: e["error"] for e in events if e.get("error")}  # the last one per node
        for role, node in sorted(missing):
            problems.append({"reason": "not_back", "role": role, "node": node,
                             "detail": f"{node} ({role}) was live at the start and is not at the end"
                                       + (f" ({errors[node]})" if node in errors else "")})
        if not router_answers:
            problems.append({"reason": "not_back", "role": "router", "node": "router",
                             "detail": "the launcher does not answer through the router at the end"
                                       + (f" ({errors['router']})" if "router" in errors else "")})
        median, top = _recovery_figures([e["recovery_s"] for e in events])
        return {"run_id": self.ref.run_id, "seed": seed, "duration_s": duration_s, "started_at": round(started_at, 3),
                "chaos_s": round(chaos_s, 3), "observed_s": round(observed - started, 3), "faults": events,
                "faults_applied": sum(e["applied"] for e in events),
                "roles_hit": sorted({e["role"] for e in events if e["applied"]}),
                "ticks": [arrivals[0][1], arrivals[-1][1]], "tick_rate_before": round(before_rate, 1),
                "longest_stall_s": round(stall.seconds, 3), "longest_stall_at_s": round(stall.began - started, 3),
                "longest_stall_open": stall.open, "stopped": stopped,
                "stopped_at_tick": arrivals[-1][1] if stopped else None,
                "stopped_at_s": round(arrivals[-1][0] - started, 3) if stopped else None,
                "recovery_s_median": median, "recovery_s_max": top,
                "unrecovered_faults": [i for i, e in enumerate(events) if not e["recovered"]],
                "late_heals": [i for i, e in enumerate(events) if e["applied"] and (e["late_s"] is None or e["late_s"] > LATE_S)],
                "published_updates": rows.updates, "knowledge_checked_against": "coordinator" if coordinated else "views",
                "knowledge_lost_rows": None if lost is None else len(lost),
                "knowledge_lost": None if lost is None else sorted(lost)[:20],
                "agreement": view["swarm"]["agreement"], "agreement_tick": view["swarm"].get("agreement_tick"),
                "verdict": {"ok": not problems, "problems": problems}}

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
            self.stop(victim)
        elif kind == "kill":
            self.kill(victim)

    def _end_fault(self, event: dict[str, Any]) -> float:
        """Heal, SIGCONT or respawn the fault's node; when that was done (an error is kept in the event: a node
        that does not come back is reported by the check at the end)."""
        kind, role, victim = event["kind"], event["role"], event["node"]
        try:
            if kind == "stop":
                self.cont(victim)
            elif kind == "kill":
                self.membership.wait_gone(role, victim, timeout=2.0)
                if role == "agent":
                    self.spawn(victim)
                else:
                    self.spawn(role=role)
            else:
                self.heal()
        except OpsError as exc:
            event["error"] = str(exc)
        return time.monotonic()

    def _start_router_fault(self, event: dict[str, Any]) -> tuple[Pending, int | None]:
        """Stop (for the hold: the launcher sends the SIGCONT) or kill (the launcher restarts it) the router,
        without waiting for the reply, which the router carries only once it runs again; and the router's pid
        when it runs on this host (a SIGCONT from here reaches it without passing through it)."""
        router = next((m for m in self.list() if m["id"] == "router"), {})
        local_pid = router.get("pid") if router.get("host") == socket.gethostname() else None
        args = {"id": "router", **({"for_s": event["hold_s"]} if event["kind"] == "stop" else {})}
        return self.begin(event["kind"], args), local_pid

    def _end_router_fault(self, event: dict[str, Any], pending: Pending, local_pid: int | None, planned: float,
                          arrivals: list[tuple[float, int]], take_ticks) -> tuple[float | None, float | None]:
        """(when the router's fault was over, when this session next saw traffic through it), each at or after
        the planned end, None if not within RESTART_TIMEOUT_S of it. Over: for a stopped router on this host,
        the first look at its process (/proc) that finds it running again (`end_seen_by` "process"), else the
        first traffic through it (a tick, or the directive's reply: "traffic"). The traffic is waited for as
        well: this session's link reconnects after the router, and the next directive needs it. A router
        still stopped HEAL_GRACE_S after the planned end is continued again from here, every RESEND_EVERY_S,
        each retry counted in `heal_retries`: by SIGCONT if it runs on this host, and by a `cont` through the
        launcher (carried once the router runs)."""
        retries, retry_at, cont, ended = 0, planned + HEAL_GRACE_S, None, None
        watched = local_pid if event["kind"] == "stop" else None  # a killed router comes back with a new pid
        try:
            while True:
                take_ticks()
                pending.wait(0)  # a refused directive raises here
                now = time.monotonic()
                state = _process_state(watched) if watched and ended is None else None
                if state in _RUNNING:
                    ended, event["end_seen_by"] = now, "process"
                first = bisect.bisect_left(arrivals, (planned,))
                seen = [arrivals[first][0]] if first < len(arrivals) else []
                if pending.answered_at is not None:
                    seen.append(max(planned, pending.answered_at))
                if seen:  # traffic through the router: it ran by then at the latest
                    if ended is None or min(seen) < ended:
                        ended, event["end_seen_by"] = min(seen), "traffic"
                    return ended, min(seen)
                if now >= planned + RESTART_TIMEOUT_S:
                    event["error"] = (f"the router was not back within {RESTART_TIMEOUT_S:.0f} s of its planned end"
                                      if ended is None else
                                      f"the router runs but carried no traffic within {RESTART_TIMEOUT_S:.0f} s")
                    return ended, None
                if event["kind"] == "stop" and ended is None and now >= retry_at:
                    retries, retry_at = retries + 1, now + RESEND_EVERY_S
                    event["heal_retries"] = retries
                    if local_pid:
                        try:
                            os.kill(local_pid, signal.SIGCONT)
                        except ProcessLookupError:
                            pass
                    cont = cont or self.begin("cont", {"id": "router"})
                if cont is not None:
                    try:
                        cont.wait(0)  # re-sent until the router carries it
                    except OpsError:
                        pass  # the router was continued meanwhile: nothing to do
                pending.wait(0.05)
        except OpsError as exc:
            event["error"] = str(exc)
            return ended, None

    def _missing(self, expected: set[tuple[str, str]]) -> set[tuple[str, str]]:
        """The (role, id) of `expected` whose token is not live now."""
        return {(role, node) for role, node in expected if node not in self.membership.ids(role)}

    def _answers_through_router(self) -> bool:
        try:
            request(self.bus, "list", timeout=self.timeout)
            return True
        except OpsError:
            return False

    def _knowledge_lost(self, rows: "PublishedRows", coordinated: bool, freeze: bool = True
                        ) -> set[tuple[str, int, int, int]]:
        """The (agent, state, action, tick) updates agents published that did not reach the swarm table (see
        the module docstring). `freeze`: the world is stopped meanwhile, so no row is in flight (a swarm that
        stopped by itself has none in flight, and its world is left as it is)."""
        if freeze:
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
            if freeze:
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


_RUNNING = ("R", "S", "D", "I")  # /proc states of a process that runs (or waits to)


def _date_by_process(event: dict[str, Any], pid: int, started: float, planned: float) -> threading.Thread:
    """A router stop whose end traffic dated (its stop's reply can get through before the stop takes hold, and
    counts from the planned end): once its process on this host is seen running, that time is the end, if later.
    A thread, so the chaos goes on as before meanwhile; it only rewrites the event's ended_s and late_s."""
    def watch() -> None:
        give_up = time.monotonic() + RESTART_TIMEOUT_S
        while time.monotonic() < give_up:
            if _process_state(pid) in _RUNNING:
                now = time.monotonic()
                if event["ended_s"] is not None and now - started > event["ended_s"]:
                    event.update(ended_s=round(now - started, 3), late_s=round(now - planned, 3), end_seen_by="process")
                return
            time.sleep(0.005)

    thread = threading.Thread(target=watch, name="qrts-router-end", daemon=True)
    thread.start()
    return thread


def _process_state(pid: int) -> str | None:
    """A local process's state letter from /proc (None: no such process, or no /proc)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def _wait(seconds: float, during) -> None:
    _wait_until(time.monotonic() + seconds, during)


def _wait_until(until: float, during) -> None:
    """Until time.monotonic() `until`, calling `during` every 50 ms."""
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


def _recovery_figures(recoveries: list[float | None]) -> tuple[float | None, float | None]:
    """Median and max of the faults' recoveries, one that never came counting as endless: None where that
    decides the figure, so neither is ever smaller than what happened."""
    if not recoveries:
        return None, None
    values = np.array([np.inf if r is None else r for r in recoveries])
    median, top = float(np.median(values)), float(values.max())
    return (round(median, 3) if np.isfinite(median) else None), (round(top, 3) if np.isfinite(top) else None)


class Stall(NamedTuple):
    seconds: float  # the gap's length
    began: float  # the arrival time of the tick before it
    tick: int  # that tick
    open: bool  # no tick came after it before the end of the observation


def longest_stall(arrivals: list[tuple[float, int]], until: float) -> Stall:
    """The longest gap of a tick stream, given as (arrival time, tick) pairs in arrival order and observed until
    `until`: between two consecutive ticks, or from the last one to `until` (`open`: the stream was silent then)."""
    if not arrivals:
        raise ValueError("longest_stall: no tick arrived")
    times = np.array([t for t, _ in arrivals] + [max(until, arrivals[-1][0])])
    i = int(np.argmax(np.diff(times)))
    return Stall(float(times[i + 1] - times[i]), float(times[i]), int(arrivals[i][1]), i == len(arrivals) - 1)


def report_json(report: dict[str, Any]) -> str:
    return json.dumps(report, default=lambda o: o.item() if hasattr(o, "item") else str(o))


__all__ = ["Faults", "OpsError", "CHAOS_KINDS", "longest_stall", "report_json"]
