"""The transport's own ceiling: a bare replay of the bus engine's lockstep traffic, no learning, no physics.

    plan = Plan("coordinator", agents=8, staleness=0)
    result = replay(plan, "zenoh", ticks=1000)   # {"ticks_per_s", "cpu_ms_per_tick"}; "pipes": the same over pipes

What is replayed is what `qrts-swarm run --engine bus` sends each tick (nodes/agent.py, coordinator.py,
world.py): the same processes (a router, the world, the coordinator, one per agent), the same keys and
subscriptions, session options and publishers as `Bus`, payloads of the sizes the codec gives real
messages, and the same waits. The world puts `tick` t and waits for every `act` t. An agent takes the
tick and puts `q_rows` t. A deciding agent then waits for the rows it decides on and puts `act`; a holding
one (default step delay: every other tick, all agents in phase here, the fastest case) acts first and
waits after. The rows are the coordinator's `qsw_rows` (put once every `q_rows` t is in) or every peer's
`q_rows` (p2p), of tick t - staleness. A payload carries its tick and sender in its first 9 bytes;
receivers count, never decode. Zenoh deliveries go through callbacks into a queue, as `Bus` does.
With `carried` (staleness >= 1) the world takes the rows as the engine does and the agents only the tick;
the replay's p2p world subscribes to acts and rows on two subscribers, where the engine's uses one.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import resource
import struct
import time
from collections import Counter
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait

import numpy as np

from qrts_swarm.bus import keys
from qrts_swarm.bus.codec import encode
from qrts_swarm.bus.session import (SessionOptions, free_port, loopback_endpoint, open_session, run_router,
                                    wait_for_listener)
from qrts_swarm.core.state import N_ACTIONS

HEADER = struct.Struct("<qB")  # tick, sender slot (255: world or coordinator)
NO_SLOT = 255
RUN_ID = "ceiling"
SETTLE_S = 0.5  # after every process is ready: declarations reach every peer (nodes/world.py SETTLE_S is 0.3)
TRANSPORTS = ("zenoh", "pipes")
ROUTER_READY_S = 10.0


@dataclass(frozen=True)
class Plan:
    """Which traffic: aggregation "coordinator" or "p2p", N agents, rows of tick t - staleness decided on."""

    aggregation: str
    agents: int
    staleness: int = 0
    carried: bool = False  # rows of tick t reach the agents inside the world's tick t + 1 (staleness >= 1)

    def sizes(self) -> dict[str, int]:
        """Bytes of each kind's payload, encoded by the codec from representative fields (one changed row per
        agent, the coordinator's message with one row per agent)."""
        n, rows = self.agents, np.zeros((1, N_ACTIONS))
        ids = [f"a{i}" for i in range(n)]
        tick = encode("tick", tick=10_000, episode=0, training=True, agents=ids, distances=np.ones((n, 4)),
                      inside=np.ones(n, bool), nearby=np.zeros(n, bool), poses=np.ones((3, n)))
        act = encode("act", tick=10_000, agent="a0", action=2, reward=-0.5)
        q_rows = encode("q_rows", tick=10_000, agent="a0", states=np.array([7]), values=rows)
        qsw_rows = encode("qsw_rows", tick=10_000, states=np.arange(n), values=np.zeros((n, N_ACTIONS)), members=ids)
        carried = (len(qsw_rows) if self.aggregation == "coordinator" else n * len(q_rows)) if self.carried else 0
        return {"tick": len(tick) + carried, "act": len(act), "q_rows": len(q_rows), "qsw_rows": len(qsw_rows)}

    def messages_per_tick(self) -> dict[str, tuple[int, int]]:
        """kind -> (puts, deliveries) per tick: what `summary.json` -> bus -> out / in count for the engine
        (a Zenoh session's own subscriber gets its own puts too: a p2p agent's rows come back to it)."""
        roles = _roles(self)
        counts = {}
        for kind in ("tick", "act", "q_rows", "qsw_rows"):
            puts = sum(1 for role, _ in roles if kind in _publishes(self, role))
            receivers = sum(1 for role, _ in roles if kind in _subscriptions(self, role))
            if puts:
                counts[kind] = (puts, puts * receivers)
        return counts


# -- the per-tick programs: (op, kind) steps; a wait names how many senders and which tick ------------------

def _rows_wait(plan: Plan) -> tuple:
    if plan.aggregation == "coordinator":
        return ("wait", "qsw_rows", 1, plan.staleness)
    return ("wait", "q_rows", plan.agents - 1, plan.staleness)  # every peer but itself


def program(plan: Plan, role: str, tick: int) -> list[tuple]:
    """The steps of `role` ("world", "coordinator", "agent") at `tick`: ("put", kind) or ("wait", kind, senders, back)."""
    rows_kind = "qsw_rows" if plan.aggregation == "coordinator" else "q_rows"
    if role == "world":
        carried = [("wait", rows_kind, 1 if plan.aggregation == "coordinator" else plan.agents, 0)] if plan.carried else []
        return [("put", "tick"), ("wait", "act", plan.agents, 0)] + carried
    if plan.carried and role == "agent":
        return [("wait", "tick", 1, 0), ("put", "q_rows"), ("put", "act")]
    if role == "coordinator":
        return [("wait", "tick", 1, 0), ("wait", "q_rows", plan.agents, 0), ("put", "qsw_rows")]
    rows = [_rows_wait(plan)] if tick - plan.staleness >= 0 and (plan.aggregation == "coordinator" or plan.agents > 1) else []
    holding = tick % 2 == 1
    decide = [("put", "act")] + rows if holding else rows + [("put", "act")]
    return [("wait", "tick", 1, 0), ("put", "q_rows")] + decide


def _subscriptions(plan: Plan, role: str) -> list[str]:
    """The kinds a role receives, as its node subscribes to them."""
    if role == "world":
        return ["act"] + ([("qsw_rows" if plan.aggregation == "coordinator" else "q_rows")] if plan.carried else [])
    if plan.carried and role == "agent":
        return ["tick"]
    if role == "coordinator":
        return ["tick", "q_rows"]
    return ["tick", "qsw_rows" if plan.aggregation == "coordinator" else "q_rows"]


def _publishes(plan: Plan, role: str) -> list[str]:
    return {"world": ["tick"], "coordinator": ["qsw_rows"], "agent": ["q_rows", "act"]}[role]


def _roles(plan: Plan) -> list[tuple[str, int]]:
    """(role, slot) of every process but the router."""
    coordinator = [("coordinator", NO_SLOT)] if plan.aggregation == "coordinator" else []
    return [("world", NO_SLOT)] + coordinator + [("agent", k) for k in range(plan.agents)]


# -- one process ------------------------------------------------------------------------------------------

class _Ends:
    """Where a role's messages go and come from; `put(kind, tick)`, and `take()` -> (kind, tick, slot), blocking."""

    def put(self, kind: str, tick: int) -> None:
        raise NotImplementedError

    def take(self) -> tuple[str, int, int]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class _ZenohEnds(_Ends):
    def __init__(self, plan: Plan, role: str, slot: int, endpoint: str):
        import zenoh

        self.session = open_session(SessionOptions(mode="peer", listen=["tcp/127.0.0.1:0"], connect=[endpoint]))
        self.slot, self.sizes, self.inbox = slot, plan.sizes(), queue.Queue()
        agent = f"a{slot}"
        key_of = {"tick": keys.tick(RUN_ID), "qsw_rows": keys.qsw(RUN_ID), "act": keys.act(RUN_ID, agent),
                  "q_rows": keys.q_rows(RUN_ID, agent)}
        self.publishers = {kind: self.session.declare_publisher(key_of[kind], express=True,
                                                                congestion_control=zenoh.CongestionControl.BLOCK)
                           for kind in _publishes(plan, role)}
        subscribed = {"tick": keys.tick(RUN_ID), "qsw_rows": keys.qsw(RUN_ID), "act": keys.act_all(RUN_ID),
                      "q_rows": keys.q_rows_all(RUN_ID)}
        self.subscribers = [self.session.declare_subscriber(subscribed[kind], self._callback(kind))
                            for kind in _subscriptions(plan, role)]

    def _callback(self, kind: str):
        def on_sample(sample) -> None:
            tick, slot = HEADER.unpack_from(sample.payload.to_bytes())
            self.inbox.put((kind, tick, slot))
        return on_sample

    def put(self, kind: str, tick: int) -> None:
        payload = HEADER.pack(tick, self.slot).ljust(self.sizes[kind], b"\0")
        self.publishers[kind].put(payload)

    def take(self) -> tuple[str, int, int]:
        return self.inbox.get()

    def close(self) -> None:
        self.session.close()


class _PipeEnds(_Ends):
    def __init__(self, plan: Plan, slot: int, outgoing: dict[str, list[Connection]], incoming: list[tuple[str, Connection]]):
        self.slot, self.sizes, self.outgoing = slot, plan.sizes(), outgoing
        self.kind_of = {conn: kind for kind, conn in incoming}
        self.pending: list[tuple[str, int, int]] = []

    def put(self, kind: str, tick: int) -> None:
        payload = HEADER.pack(tick, self.slot).ljust(self.sizes[kind], b"\0")
        for conn in self.outgoing.get(kind, []):
            conn.send_bytes(payload)

    def take(self) -> tuple[str, int, int]:
        while not self.pending:
            for conn in wait(list(self.kind_of)):
                tick, slot = HEADER.unpack_from(conn.recv_bytes())
                self.pending.append((self.kind_of[conn], tick, slot))
        return self.pending.pop(0)


def _run_role(plan: Plan, role: str, slot: int, ticks: int, ends: _Ends, go, results) -> None:
    """The role's loop over `ticks` ticks; reports (role, CPU seconds of every thread from the start, the
    world's ticks/s or None)."""
    heard: Counter = Counter()  # (kind, tick) -> messages from others
    go.wait()
    cpu, start = _cpu_s(), time.perf_counter()
    for t in range(ticks):
        for step in program(plan, role, t):
            if step[0] == "put":
                ends.put(step[1], t)
                continue
            _, kind, senders, back = step
            while heard[(kind, t - back)] < senders:
                got_kind, got_tick, got_slot = ends.take()
                if got_slot != slot or slot == NO_SLOT:
                    heard[(got_kind, got_tick)] += 1
            del heard[(kind, t - back)]
    results.put((role, _cpu_s() - cpu, ticks / (time.perf_counter() - start) if role == "world" else None))


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)  # every thread of the process (Zenoh's too)
    return usage.ru_utime + usage.ru_stime


def _zenoh_process(plan: Plan, role: str, slot: int, ticks: int, endpoint: str, ready, go, results) -> None:
    ends = _ZenohEnds(plan, role, slot, endpoint)
    try:
        ready.put(role)
        _run_role(plan, role, slot, ticks, ends, go, results)
        time.sleep(0.2)  # the last tick reaches everyone before this session goes
    finally:
        ends.close()


def _pipe_process(plan: Plan, role: str, slot: int, ticks: int, outgoing, incoming, ready, go, results) -> None:
    ready.put(role)
    _run_role(plan, role, slot, ticks, _PipeEnds(plan, slot, outgoing, incoming), go, results)


def _pipes(plan: Plan, context) -> dict[tuple[str, int], tuple[dict, list]]:
    """One one-way pipe per (sender, receiver, kind) the plan's subscriptions connect (no self-delivery)."""
    ends: dict[tuple[str, int], tuple[dict, list]] = {name: ({}, []) for name in _roles(plan)}
    for sender in _roles(plan):
        for kind in _publishes(plan, sender[0]):
            for receiver in _roles(plan):
                if receiver != sender and kind in _subscriptions(plan, receiver[0]):
                    reader, writer = context.Pipe(duplex=False)
                    ends[sender][0].setdefault(kind, []).append(writer)
                    ends[receiver][1].append((kind, reader))
    return ends


def replay(plan: Plan, transport: str, ticks: int, timeout_s: float = 120.0) -> dict:
    """Run the plan's traffic for `ticks` ticks over `transport` ("zenoh" or "pipes"): {"ticks_per_s": the
    world's, from its first tick (process start-up left out, as the bus engine's summary does),
    "cpu_ms_per_tick": {role: CPU of its processes (agents summed) per tick, "total"}} (the router's left out)."""
    if transport not in TRANSPORTS:
        raise ValueError(f"transport {transport!r}: use one of {', '.join(TRANSPORTS)}")
    context = mp.get_context("spawn")  # fresh interpreters, as the nodes are
    ready, results, go = context.Queue(), context.Queue(), context.Event()
    processes, router_stop = [], context.Event()
    try:
        if transport == "zenoh":
            port = free_port()
            endpoint = loopback_endpoint(port)
            router = context.Process(target=run_router, args=(SessionOptions(listen=[endpoint]), router_stop))
            processes.append(router)
            router.start()
            wait_for_listener(port, router.is_alive, ROUTER_READY_S, "the ceiling's router")
            for role, slot in _roles(plan):
                processes.append(context.Process(target=_zenoh_process,
                                                 args=(plan, role, slot, ticks, endpoint, ready, go, results)))
        else:
            for (role, slot), (outgoing, incoming) in _pipes(plan, context).items():
                processes.append(context.Process(target=_pipe_process,
                                                 args=(plan, role, slot, ticks, outgoing, incoming, ready, go, results)))
        for process in processes:
            if process.pid is None:
                process.start()
        for _ in _roles(plan):
            _get(ready, processes, timeout_s)
        time.sleep(SETTLE_S)
        go.set()
        cpu: dict[str, float] = {}
        ticks_per_s = 0.0
        for _ in _roles(plan):
            role, cpu_s, rate = _get(results, processes, timeout_s)
            cpu[role] = cpu.get(role, 0.0) + 1000 * cpu_s / ticks
            ticks_per_s = rate if rate is not None else ticks_per_s
        cpu["total"] = sum(cpu.values())
        return {"ticks_per_s": ticks_per_s, "cpu_ms_per_tick": {role: round(ms, 3) for role, ms in sorted(cpu.items())}}
    finally:
        router_stop.set()
        for process in processes:
            if process.pid is None:  # never started
                continue
            process.join(timeout=5.0)
            if process.is_alive():
                process.kill()
                process.join()


def _get(box, processes: list, timeout_s: float):
    """The next item of a multiprocessing queue; RuntimeError at once if a process of the replay died."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return box.get(timeout=0.5)
        except queue.Empty:
            dead = [p.name for p in processes if p.exitcode not in (None, 0)]
            if dead:
                raise RuntimeError(f"the ceiling's replay lost {', '.join(dead)}") from None
            if time.monotonic() > deadline:
                raise RuntimeError(f"the ceiling's replay did not answer within {timeout_s:.0f} s") from None
