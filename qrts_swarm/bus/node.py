"""`Bus`: one node's use of one Zenoh session — token, validated pub/sub, queries, counters, fault hook.

    with Bus.open(opts, run_id, "agent", "a0", q_bound=q_bound(1.0, 0.8)) as bus:
        ticks = bus.inbox(keys.tick(run_id), "tick")             # validated messages, in a queue
        bus.serve(keys.q_table(run_id, "a0"), "table", lambda: {"tick": t, "owner": "a0", "q": q})
        while running:
            item = ticks.get(timeout=1.0)                       # (key, message) or None
            ...
            bus.put(keys.act(run_id, "a0"), "act", tick=t, agent="a0", action=2)

Incoming payloads are decoded and validated in Zenoh's thread; a rejected one is counted by reason
(`stats()["rejected"]`) and logged at most once per `LOG_EVERY_S` per reason, never raised, so a bad
sender cannot stop a node. A handler's own exception is counted as `handler_errors` and logged.

Fault hook: `set_fault("out"|"in", drop_rate=, delay_s=, peer=)` drops (seeded rng) or delays
(a timer thread, order kept) messages. "out" applies to everything this node puts; "in" looks up the
sender by the key's node id (e.g. `q/a3` -> "a3"), then the channel name ("tick", "qsw", ...), then "*",
and also filters `get` replies (a partition cuts table queries too). Control and observation traffic
(ctl, fault, reply, metrics, liveliness, config) is never faulted, so a heal always gets through.
"""

from __future__ import annotations

import functools
import heapq
import itertools
import logging
import queue
import random
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Callable

import zenoh

from qrts_swarm.bus import keys
from qrts_swarm.bus.codec import TICK_AHEAD, TICK_BEHIND, TICK_GUARDED_KINDS, Rejected, decode, encode
from qrts_swarm.bus.session import SessionOptions, open_session

log = logging.getLogger("qrts_swarm.bus")
LOG_EVERY_S = 5.0
# Kinds that carry the lockstep barrier must not be dropped by Zenoh under load: block instead.
_BEST_EFFORT_KINDS = frozenset({"metrics"})
CARRIED_KINDS = ("q_rows", "qsw_rows")  # what a `tick` may carry (staleness >= 1)
# The control and observation plane is never faulted, so a directive can always heal what it broke.
_UNFAULTED_KINDS = frozenset({"metrics", "ctl", "fault", "reply"})
_UNFAULTED_CHANNELS = frozenset({"metrics", "ctl", "ctl_reply", "fault", "fault_reply", "alive", "config"})

Handler = Callable[[str, dict[str, Any]], None]
Kind = str | dict[str, str] | None  # what a subscription decodes: one kind, a kind per key channel, or any


@dataclass
class LinkFault:
    """Fault applied to one direction (and, for "in", one sender): drop probability and added delay."""

    drop_rate: float = 0.0
    delay_s: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.drop_rate <= 1.0:
            raise ValueError(f"drop_rate {self.drop_rate!r}: use a probability in [0, 1]")
        if not 0.0 <= self.delay_s <= 60.0:
            raise ValueError(f"delay_s {self.delay_s!r}: use seconds in [0, 60]")


LOCKSTEP_ROLES = ("world", "agent", "coordinator")


class TickGuard:
    """The receiver's current tick and the window a tick-stamped message must fall in.

    `current` is None until known (a late joiner accepts its first tick from anywhere); an accepted
    `tick` message moves it forward, except at a node that sends ticks (the world, `follows=False`),
    which sets it itself: a tick someone else sends must not move the world's window. After
    RESYNC_S without an accepted tick (a partition, a restarted world) the next tick is taken whatever
    its number, so a node cut off for longer than the window can rejoin. A `tick` that says it jumped from a tick
    inside the window (`jumped_from`: a world of several sites joining the others after a partition) is taken
    at once: its agents follow it without waiting out RESYNC_S."""

    RESYNC_S = 3.0

    def __init__(self, behind: int = TICK_BEHIND, ahead: int = TICK_AHEAD, follows: bool = True):
        self.behind, self.ahead, self.follows = behind, ahead, follows
        self.current: int | None = None
        self._last_tick_at = 0.0
        self._lock = threading.Lock()

    def check(self, message: dict[str, Any]) -> None:
        """Raise `Rejected("stale_tick" | "future_tick")` if message["tick"] is outside the window;
        an accepted `tick` message becomes the current tick."""
        with self._lock:
            current, tick = self.current, message["tick"]
            is_tick = message["kind"] == "tick"
            left = message.get("jumped_from") if is_tick else None
            jumped = left is not None and current is not None and current - self.behind <= left <= current + self.ahead < tick
            if current is not None and not jumped and not (is_tick and time.monotonic() - self._last_tick_at > self.RESYNC_S):
                if tick < current - self.behind:
                    raise Rejected("stale_tick", f"{message['kind']} tick {tick} < current {current} - {self.behind}")
                if tick > current + self.ahead:
                    raise Rejected("future_tick", f"{message['kind']} tick {tick} > current {current} + {self.ahead}")
            if is_tick and self.follows:
                if current is None or tick > current or jumped or time.monotonic() - self._last_tick_at > self.RESYNC_S:
                    self.current = tick
                self._last_tick_at = time.monotonic()

    def advance(self, tick: int) -> None:
        """The sender of ticks (the world) sets the current tick."""
        with self._lock:
            if self.current is None or tick > self.current:
                self.current = tick


class Inbox:
    """A queue of validated (key, message) pairs, filled from Zenoh's thread, read by the node's loop."""

    def __init__(self, maxsize: int = 0):
        self._queue: queue.Queue[tuple[str, dict[str, Any]]] = queue.Queue(maxsize)

    def __call__(self, key: str, message: dict[str, Any]) -> None:
        self._queue.put((key, message))

    def get(self, timeout: float) -> tuple[str, dict[str, Any]] | None:
        """The next message, or None after `timeout` seconds."""
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def drain(self, wait: float = 0.0) -> list[tuple[str, dict[str, Any]]]:
        """Every message waiting now; if there is none, wait up to `wait` seconds for a first one."""
        items = []
        if wait > 0 and not self._queue.qsize():
            first = self.get(wait)
            if first is None:
                return items
            items.append(first)
        while True:
            try:
                items.append(self._queue.get_nowait())
            except queue.Empty:
                return items

    def __len__(self) -> int:
        return self._queue.qsize()


class _Delayer:
    """Runs callables after a delay on one thread (so delayed messages keep their order)."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._cond = threading.Condition()
        self._stopped = False
        self._thread: threading.Thread | None = None

    def schedule(self, delay_s: float, fn: Callable[[], None]) -> None:
        with self._cond:
            if self._stopped:
                return
            heapq.heappush(self._heap, (time.monotonic() + delay_s, next(self._seq), fn))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="qrts-bus-delay", daemon=True)
                self._thread.start()
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._stopped and (not self._heap or self._heap[0][0] > time.monotonic()):
                    wait = self._heap[0][0] - time.monotonic() if self._heap else 1.0
                    self._cond.wait(timeout=max(0.0, min(wait, 1.0)))
                if self._stopped:
                    return
                _, _, fn = heapq.heappop(self._heap)
            try:
                fn()
            except Exception:  # a delayed put on a closing session must not kill the thread
                log.exception("delayed bus operation failed")

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._heap.clear()
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(timeout=2.0)


class Bus:
    """One node (run_id, role, node_id) on one Zenoh session; owns the session and closes it."""

    def __init__(self, session: zenoh.Session, run_id: str, role: str, node_id: str, *,
                 q_bound: float | None = None, token: bool = True, seed: int = 0):
        self.run_id = keys.check_id(run_id, "run id")
        self.role = keys.check_role(role)
        self.node_id = keys.check_id(node_id)
        self.session = session
        self.q_bound = q_bound
        # tick/act/q_rows/qsw_rows outside its window are rejected by the lockstep's nodes; an observer (monitor,
        # launcher) is not in the lockstep, so a burst after a partition must not hide rows from it
        self.tick_guard = TickGuard(follows=role != "world") if role in LOCKSTEP_ROLES else None
        self._lock = threading.Lock()
        self._counts: dict[str, dict[str, list[int]]] = {"in": defaultdict(lambda: [0, 0]),
                                                          "out": defaultdict(lambda: [0, 0])}
        self._rejected: dict[str, int] = defaultdict(int)
        self._dropped = {"in": 0, "out": 0}
        self._delayed = {"in": 0, "out": 0}
        self._handler_errors = 0
        self._last_log: dict[str, float] = {}
        self._faults: dict[str, dict[str, LinkFault]] = {"in": {}, "out": {}}
        self._rng = random.Random(seed)
        self._delayer = _Delayer()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list[Any] = []  # subscribers and queryables, kept alive until close
        self._closed = False
        self.token = session.liveliness().declare_token(keys.alive(run_id, role, node_id)) if token else None

    @classmethod
    def open(cls, opts: SessionOptions, run_id: str, role: str, node_id: str, **kwargs: Any) -> "Bus":
        """Open a session with `opts` and wrap it (ids are checked before the session opens)."""
        keys.check_id(run_id, "run id"), keys.check_role(role), keys.check_id(node_id)
        session = open_session(opts)
        try:
            return cls(session, run_id, role, node_id, **kwargs)
        except BaseException:
            session.close()
            raise

    def declare_token(self) -> None:
        """Declare the liveliness token now (open with token=False, subscribe, then call this: whoever
        sees the token can already reach the node's subscribers)."""
        if self.token is None:
            self.token = self.session.liveliness().declare_token(keys.alive(self.run_id, self.role, self.node_id))

    # -- sending -------------------------------------------------------------------------------

    def publisher(self, key: str) -> zenoh.Publisher:
        """Declare (once) a publisher for `key`; later `put`s on that key go through it."""
        if key not in self._publishers:
            self._publishers[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        return self._publishers[key]

    def put(self, key: str, kind: str, **fields: Any) -> bool:
        """Encode (validating) and publish; False if the fault hook dropped it."""
        return self.put_payload(key, kind, encode(kind, **fields))

    def put_payload(self, key: str, kind: str, payload: bytes) -> bool:
        """Publish a `kind` payload as it was encoded (put's, or a row message the world carries on unchanged)."""
        fault = None if kind in _UNFAULTED_KINDS else self._fault_for("out", self.node_id)
        if self._drops(fault, "out"):
            return False
        if fault is not None and fault.delay_s > 0:
            self._bump_fault(self._delayed, "out")
            self._delayer.schedule(fault.delay_s, lambda: self._send(key, kind, payload))
        else:
            self._send(key, kind, payload)
        return True

    def _send(self, key: str, kind: str, payload: bytes) -> None:
        if self._closed:
            return
        publisher = self._publishers.get(key)
        if publisher is not None:
            publisher.put(payload)
        elif kind in _BEST_EFFORT_KINDS:
            self.session.put(key, payload, congestion_control=zenoh.CongestionControl.DROP)
        else:
            self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        self._count("out", kind, len(payload))

    # -- receiving -----------------------------------------------------------------------------

    def subscribe(self, key_expr: str, kind: Kind, handler: Handler, *,
                  keep_payload: bool = False) -> zenoh.Subscriber:
        """Call `handler(key, message)` (in Zenoh's thread) for every valid `kind` payload on `key_expr`
        (kind None: any known kind, e.g. a monitor on `keys.everything(run)`; a dict: the kind each key
        channel must carry, e.g. {"act": "act", "q": "q_rows"}, other channels ignored unread);
        `keep_payload`: the message also holds the bytes it came in as, under "payload" (the world carries
        row messages on, unchanged)."""
        subscriber = self.session.declare_subscriber(
            key_expr, lambda sample: self._on_sample(kind, handler, sample, keep_payload))
        self._declared.append(subscriber)
        return subscriber

    def inbox(self, key_expr: str, kind: str | None, maxsize: int = 0) -> Inbox:
        """Subscribe into a queue the node's main loop reads (`inbox.get(timeout)`)."""
        box = Inbox(maxsize)
        self.subscribe(key_expr, kind, box)
        return box

    def _on_sample(self, kind: Kind, handler: Handler, sample: zenoh.Sample, keep_payload: bool = False) -> None:
        if self._closed or sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        fault = self._fault_in(key)
        if self._drops(fault, "in"):
            return
        if fault is not None and fault.delay_s > 0:
            self._bump_fault(self._delayed, "in")
            self._delayer.schedule(fault.delay_s, lambda: self._deliver(kind, handler, key, payload, keep_payload))
        else:
            self._deliver(kind, handler, key, payload, keep_payload)

    def _deliver(self, kind: Kind, handler: Handler, key: str, payload: bytes, keep_payload: bool = False) -> None:
        message = self._decode(kind, key, payload)
        if message is None:
            return
        if keep_payload:
            message["payload"] = payload
        try:
            handler(key, message)
        except Exception:  # never into Zenoh's thread: count, log, keep running
            with self._lock:
                self._handler_errors += 1
            if self._should_log("handler_error"):
                log.exception("%s/%s: handler for %s on %s failed", self.role, self.node_id, kind, key)

    def _decode(self, kind: Kind, key: str, payload: bytes) -> dict[str, Any] | None:
        if isinstance(kind, dict):
            parsed = _parsed(key)
            kind = kind.get(parsed.channel) if parsed is not None else None
            if kind is None:
                return None  # a channel this subscriber does not read
        try:
            message = decode(kind, payload, key_id=_key_id(key), q_bound=self.q_bound)
            if self.tick_guard is not None and message["kind"] in TICK_GUARDED_KINDS:
                self.tick_guard.check(message)
        except Rejected as exc:
            self.reject(exc.reason, f"a {kind} payload on {key}: {exc}")
            return None
        self._count("in", message["kind"], len(payload))
        if "carried" in message:
            message["carried"] = self._unwrap(message["carried"], key)
        return message

    def _unwrap(self, payloads: list[bytes], key: str) -> list[dict[str, Any]]:
        """The row messages a `tick` carries, decoded and checked as if each had come on its own key (its id
        cannot be checked against a key: the world did that when it took it); refused ones are counted, left out."""
        messages = []
        for payload in payloads:
            try:
                message = decode(None, payload, q_bound=self.q_bound)
                if message["kind"] not in CARRIED_KINDS:
                    raise Rejected("wrong_kind", f"a tick carries only {', '.join(CARRIED_KINDS)}, not {message['kind']}")
                if self.tick_guard is not None:
                    self.tick_guard.check(message)
            except Rejected as exc:
                self.reject(exc.reason, f"a row message carried on {key}: {exc}")
                continue
            messages.append(message)
        return messages

    def reject(self, reason: str, detail: str) -> None:
        """Count (and log, rate-limited) a refused message; nodes call it for checks only they can make
        (e.g. "unknown_sender": rows from an id that is neither a member nor alive)."""
        with self._lock:
            self._rejected[reason] += 1
            count = self._rejected[reason]
        if self._should_log(reason):
            log.warning("%s/%s rejected %s (%d %s so far)", self.role, self.node_id, detail, count, reason)

    # -- queries -------------------------------------------------------------------------------

    def serve(self, key: str, kind: str, provide: Callable[[], dict[str, Any]]) -> zenoh.Queryable:
        """Answer every query on `key` with `encode(kind, **provide())` (e.g. a whole table)."""
        return self.serve_each(key, kind, lambda _query_key: (key, provide()))

    def serve_each(self, key_expr: str, kind: str,
                   provide: Callable[[str], tuple[str, dict[str, Any]] | None]) -> zenoh.Queryable:
        """Answer queries on `key_expr` (may be a wildcard): provide(the query's key expression) gives
        (the concrete key to reply on, the fields), or None for no reply."""
        def on_query(query: zenoh.Query) -> None:
            try:
                answer = provide(str(query.key_expr))
                if answer is None:
                    return
                key, fields = answer
                payload = encode(kind, **fields)
            except Exception as exc:
                log.exception("%s/%s: cannot answer query on %s", self.role, self.node_id, key_expr)
                query.reply_err(str(exc).encode())
                return
            query.reply(key, payload)
            self._count("out", kind, len(payload))

        queryable = self.session.declare_queryable(key_expr, on_query)
        self._declared.append(queryable)
        return queryable

    def get(self, selector: str, kind: str, timeout: float = 1.0) -> list[tuple[str, dict[str, Any]]]:
        """Query `selector`; every valid reply as (key, message). Waits at most `timeout` seconds
        (a hung queryable stalls a get until then); no consolidation, so every replier is heard."""
        replies = self.session.get(selector, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout)
        results = []
        for reply in replies:
            sample = reply.ok
            if sample is None:
                with self._lock:
                    self._rejected["reply_error"] += 1
                continue
            key = str(sample.key_expr)
            if self._drops(self._fault_in(key), "in"):  # a partition cuts queries too
                continue
            message = self._decode(kind, key, sample.payload.to_bytes())
            if message is not None:
                results.append((key, message))
        return results

    # -- faults, counters, lifetime ------------------------------------------------------------

    def set_fault(self, direction: str, drop_rate: float = 0.0, delay_s: float = 0.0, peer: str = "*") -> None:
        """Drop/delay messages: direction "out" (all this node sends) or "in" (from `peer`: a node id,
        a channel name such as "tick", or "*"). drop_rate=0 and delay_s=0 heals that entry."""
        if direction not in self._faults:
            raise ValueError(f"direction {direction!r}: use 'in' or 'out'")
        fault = LinkFault(drop_rate, delay_s)
        with self._lock:
            if fault.drop_rate == 0 and fault.delay_s == 0:
                self._faults[direction].pop(peer, None)
            else:
                self._faults[direction][peer] = fault

    def faults(self) -> dict[str, dict[str, dict[str, float]]]:
        """The active fault entries: {"in"|"out": {peer: {"drop_rate", "delay_s"}}}."""
        with self._lock:
            return {d: {p: {"drop_rate": f.drop_rate, "delay_s": f.delay_s} for p, f in t.items()}
                    for d, t in self._faults.items()}

    def clear_faults(self) -> None:
        with self._lock:
            self._faults["in"].clear()
            self._faults["out"].clear()

    def stats(self) -> dict[str, Any]:
        """Counters as plain JSON data: messages/bytes per kind in and out, rejections by reason, faults."""
        with self._lock:
            return {
                "node": {"run_id": self.run_id, "role": self.role, "id": self.node_id},
                "in": {k: {"messages": n, "bytes": b} for k, (n, b) in sorted(self._counts["in"].items())},
                "out": {k: {"messages": n, "bytes": b} for k, (n, b) in sorted(self._counts["out"].items())},
                "rejected": dict(sorted(self._rejected.items())),
                "dropped": dict(self._dropped),
                "delayed": dict(self._delayed),
                "handler_errors": self._handler_errors,
            }

    def close(self) -> None:
        """Stop the delay thread and close the session (undeclares the token and everything else)."""
        if self._closed:
            return
        self._closed = True
        self._delayer.stop()
        self.session.close()

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *_exc: Any) -> None:
        self.close()

    def _count(self, direction: str, kind: str, size: int) -> None:
        with self._lock:
            entry = self._counts[direction][kind]
            entry[0] += 1
            entry[1] += size

    def _bump_fault(self, table: dict[str, int], direction: str) -> None:
        with self._lock:
            table[direction] += 1

    def _draw(self) -> float:
        with self._lock:
            return self._rng.random()

    def _fault_in(self, key: str) -> LinkFault | None:
        """The "in" fault for a message (or reply) on `key`: by its sender, then its channel; none on
        the control and observation channels."""
        senders = self._senders(key)
        return None if senders[-1:] and senders[-1] in _UNFAULTED_CHANNELS else self._fault_for("in", *senders)

    def _drops(self, fault: LinkFault | None, direction: str) -> bool:
        """Draw whether `fault` drops this message; a drop is counted."""
        if fault is not None and fault.drop_rate and self._draw() < fault.drop_rate:
            self._bump_fault(self._dropped, direction)
            return True
        return False

    def _fault_for(self, direction: str, *senders: str) -> LinkFault | None:
        table = self._faults[direction]
        if not table:
            return None
        for sender in (*senders, "*"):
            if sender in table:
                return table[sender]
        return None

    @staticmethod
    def _senders(key: str) -> tuple[str, ...]:
        parsed = _parsed(key)
        return () if parsed is None else tuple(s for s in (parsed.node_id, parsed.channel) if s)

    def _should_log(self, reason: str) -> bool:
        now = time.monotonic()
        with self._lock:
            if now - self._last_log.get(reason, -LOG_EVERY_S) < LOG_EVERY_S:
                return False
            self._last_log[reason] = now
            return True


def _key_id(key: str) -> str | None:
    """The node/request id a key carries (checked against the payload's id field), if any."""
    parsed = _parsed(key)
    return None if parsed is None else parsed.node_id


@functools.lru_cache(maxsize=8192)  # a world hears two keys per agent (act, q) every tick; bounded against key floods
def _parsed(key: str) -> keys.ParsedKey | None:
    try:
        return keys.parse(key)
    except keys.BadKey:
        return None
