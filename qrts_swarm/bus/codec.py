"""Bus payloads: msgpack maps with a schema version `v` and a `kind`, one schema per kind, validated both ways.

    payload = encode("act", tick=12, agent="a0", action=2)
    message = decode("act", payload, key_id="a0")   # -> {"v": 1, "kind": "act", "tick": 12, ...}

Each schema below is data (field -> `Spec`), read by the one validator that `encode` runs before
packing and `decode` runs after unpacking, so a sender cannot emit what a receiver would refuse.
A refused payload raises `Rejected(reason, detail)`; `reason` is one of `REASONS` (or, from a node's
own checks, `NODE_REASONS`).

Wire format of an array: a map {"dtype": "<f8" | "<i4" | "|b1", "shape": [d0, ...], "data": bin}
(little-endian, C order; `|b1` is one byte 0/1 per element). `decode` returns read-only numpy views
on the received bytes (`np.frombuffer`, no copy): call `.copy()` before modifying one.

Unknown fields are REJECTED ("unknown_field"): a typo must not pass silently, and a new field is a
new schema version. Exception: `metrics` carries free numeric fields (finite int/float, snake_case).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Mapping

import msgpack
import numpy as np

from qrts_swarm.bus.keys import ID_PATTERN, ROLES
from qrts_swarm.core.state import N_ACTIONS, N_STATES  # 162 states, actions 0 right, 1 left, 2 straight

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 1 << 20  # 1 MiB; a tick of 50 robots with in_range is ~6 KiB, of 256 ~80 KiB
# Items of one list (ids, carried payloads) at most, a cap on a forged list's per-item checks: a robot takes ~64
# bytes of a tick, a relayed row ~45 of a q_rows, a carried message 100 or more, so MAX_PAYLOAD_BYTES binds first
MAX_AGENTS = MAX_PAYLOAD_BYTES // 16
MAX_INT = 2**62
Q_BOUND_SLACK = 1e-9  # relative: eqs. 1-2 keep |Q| <= |r|max/(1-gamma) exactly, up to rounding

REASONS = (
    "oversized", "not_msgpack", "not_a_map", "wrong_kind", "bad_version", "missing_field",
    "unknown_field", "bad_type", "bad_shape", "non_finite", "out_of_range", "bad_id", "duplicate",
    "id_mismatch",
)
# Reasons only a node can decide (it knows the current tick and the members); counted like REASONS.
NODE_REASONS = ("stale_tick", "future_tick", "unknown_sender")
# A tick-stamped message (tick, act, q_rows, qsw_rows) is accepted only within this many ticks of the
# receiver's current tick: behind, a slow (e.g. SIGSTOPped) member's late rows; ahead, a message sent
# just before the receiver saw that tick. Outside: "stale_tick" / "future_tick" (Bus.tick_guard).
TICK_BEHIND = 100
TICK_AHEAD = 4
TICK_GUARDED_KINDS = frozenset({"tick", "act", "q_rows", "qsw_rows"})


class Rejected(ValueError):
    """A payload that does not match its schema. `reason` is a short machine string from REASONS."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class Spec:
    """One field. type: int | float | bool | str | id | ids | role | array | map.

    lo/hi: inclusive value range (scalars and array elements). shape: array dims, an int or a symbol
    ("N" agents, "k" rows) that must agree across the message. dtype: array wire dtype.
    allow_inf: +inf accepted in a float array (sensor with no echo). q_bounded: |value| <= the
    caller's q_bound. unique: no repeated element (ids, state indices). length: symbol bound by an ids list
    (absent_length: the symbol it equals when the optional list is left out).
    """

    type: str
    lo: float | None = None
    hi: float | None = None
    shape: tuple[int | str, ...] = ()
    dtype: str | None = None
    allow_inf: bool = False
    q_bounded: bool = False
    unique: bool = False
    length: str | None = None
    optional: bool = False
    absent_length: str | None = None  # an optional ids field left out: its length symbol takes this symbol's value
    pattern: re.Pattern[str] | None = None
    max_len: int = 256


@dataclass(frozen=True)
class Schema:
    fields: Mapping[str, Spec]
    id_field: str | None = None  # must equal the id in the message's key, when the caller gives it
    free_numeric: bool = False  # extra finite numeric fields allowed (metrics)


_TICK = Spec("int", 0, MAX_INT)
# which start of the world a tick (and what answers it) is of: ticks replay from a snapshot after a restart
_START = Spec("int", 0, MAX_INT, optional=True)
_OP = re.compile(r"[a-z][a-z0-9_]{0,31}")
_FREE_FIELD = re.compile(r"[a-z][a-z0-9_]{0,63}")
_STATES = Spec("array", 0, N_STATES - 1, shape=("k",), dtype="<i4", unique=True)
_VALUES = Spec("array", shape=("k", N_ACTIONS), dtype="<f8", q_bounded=True)

SCHEMAS: dict[str, Schema] = {
    "tick": Schema({
        "tick": _TICK,
        "start": _START,
        # with sites: the tick this world left to join the other sites' (its agents follow it out of their window)
        "jumped_from": Spec("int", 0, MAX_INT, optional=True),
        "episode": Spec("int", 0, MAX_INT),
        "training": Spec("bool"),
        "agents": Spec("ids", length="N", unique=True),
        "distances": Spec("array", 0.0, None, shape=("N", 4), dtype="<f8", allow_inf=True),
        "inside": Spec("array", shape=("N",), dtype="|b1"),
        "nearby": Spec("array", shape=("N",), dtype="|b1"),
        "poses": Spec("array", shape=(3, "N"), dtype="<f8"),
        # with sites > 1: every site's members of this tick (the peers whose rows count); absent, the members are `agents`
        "swarm": Spec("ids", length="M", unique=True, optional=True, absent_length="N"),
        "in_range": Spec("array", shape=("N", "M"), dtype="|b1", optional=True),  # agent i hears swarm member j
        # staleness >= 1: the row messages (`qsw_rows`, or every agent's `q_rows`) of tick - 1 and any late ones,
        # as their senders published them; a receiver decodes each as if it had come on its own key
        "carried": Spec("payloads", optional=True),
    }),
    # with sites > 1, each world's members of a tick, to every other world before it puts that tick
    "roster": Schema({
        "tick": _TICK,
        "start": _START,
        "site": Spec("int", 0, MAX_AGENTS),
        "agents": Spec("ids", unique=True),
        # staleness >= 1, p2p and relay: that site's agents' `q_rows` of the tick before, as they published them,
        # for every site's tick to carry (kept as bytes here: the agents check each as a tick's `carried`)
        "rows": Spec("payloads", optional=True),
    }),
    "act": Schema({
        "tick": _TICK,
        "agent": Spec("id"),
        "action": Spec("int", 0, N_ACTIONS - 1),
        "reward": Spec("float", optional=True),  # the agent's recorded reward this tick (MCR at the world)
    }, id_field="agent"),
    "q_rows": Schema({
        "tick": _TICK,
        "start": _START,
        "agent": Spec("id"),
        "states": _STATES,
        "values": _VALUES,
        # aggregation "relay": rows of other agents' tables the sender forwards, each with its origin agent
        # and the world start and tick its origin made it at (all five or none; docs/bus.md)
        "relay_origins": Spec("ids", length="r", optional=True),
        "relay_states": Spec("array", 0, N_STATES - 1, shape=("r",), dtype="<i4", optional=True),
        "relay_values": Spec("array", shape=("r", N_ACTIONS), dtype="<f8", q_bounded=True, optional=True),
        "relay_starts": Spec("array", 0, 2**31 - 1, shape=("r",), dtype="<i4", optional=True),
        "relay_ticks": Spec("array", 0, MAX_INT, shape=("r",), dtype="<i8", optional=True),
    }, id_field="agent"),
    "qsw_rows": Schema({
        "tick": _TICK,
        "states": _STATES,
        "values": _VALUES,
        "members": Spec("ids", unique=True),
    }),
    "table": Schema({
        "tick": _TICK,
        "start": _START,
        "owner": Spec("id"),
        "q": Spec("array", shape=(N_STATES, N_ACTIONS), dtype="<f8", q_bounded=True),
    }, id_field="owner"),
    "metrics": Schema({
        "time": Spec("float", 0.0, None),
        "role": Spec("role"),
        "id": Spec("id"),
        "pid": Spec("int", 1, 2**31),
        "host": Spec("str", max_len=255),
        "tick": _TICK,
    }, id_field="id", free_numeric=True),
    "ctl": Schema({
        "op": Spec("str", pattern=_OP),
        "target": Spec("id"),
        "args": Spec("map"),
        "request_id": Spec("id"),
    }, id_field="target"),
    "fault": Schema({
        "op": Spec("str", pattern=_OP),
        "args": Spec("map"),
        "request_id": Spec("id"),
    }),
    "reply": Schema({
        "request_id": Spec("id"),
        "ok": Spec("bool"),
        "error": Spec("str", max_len=1024, optional=True),
        "result": Spec("map", optional=True),
    }, id_field="request_id"),
}
KINDS = tuple(SCHEMAS)
# (min, max) of each integer wire dtype, once: np.iinfo builds a new object on every call, and decode checks every array
_INT_LIMITS = {spec.dtype: (int(np.iinfo(spec.dtype).min), int(np.iinfo(spec.dtype).max))
               for schema in SCHEMAS.values() for spec in schema.fields.values()
               if spec.type == "array" and np.dtype(spec.dtype).kind == "i"}


def q_bound(reward_abs_max: float, gamma: float) -> float:
    """The largest |Q| that eqs. 1-3 can produce from zero tables: |r|max / (1 - gamma)."""
    if not 0.0 <= gamma < 1.0 or not math.isfinite(reward_abs_max) or reward_abs_max < 0:
        raise ValueError(f"q_bound needs |r|max >= 0 and gamma in [0, 1), got {reward_abs_max!r}, {gamma!r}")
    return reward_abs_max / (1.0 - gamma)


def encode(kind: str, **fields: Any) -> bytes:
    """Pack one message of `kind`; raises `Rejected` if the fields do not match the schema."""
    schema = _schema(kind)
    wire: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": kind}
    for name, value in fields.items():
        spec = schema.fields.get(name)
        if value is None and spec is not None and spec.optional:
            continue  # an omitted optional field
        wire[name] = _to_wire(name, spec, value) if spec is not None else value
    _validate(schema, wire, key_id=None, q_limit=None)
    try:
        payload = msgpack.packb(wire, use_bin_type=True)
    except (OverflowError, TypeError) as exc:  # e.g. an int beyond 64 bits in a free metrics field
        raise Rejected("bad_type", f"{kind}: {exc}") from None
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise Rejected("oversized", f"{kind} payload is {len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    return payload


def decode(kind: str | None, payload: bytes, *, key_id: str | None = None, q_bound: float | None = None,
           max_bytes: int = MAX_PAYLOAD_BYTES) -> dict[str, Any]:
    """Unpack and validate one message of `kind` (None: whatever known kind the payload declares, for
    monitors). `key_id`: the id in the key it arrived on (checked against the schema's id field);
    `q_bound`: max |Q| in q_rows/qsw_rows/table. Raises `Rejected`."""
    if kind is not None:
        _schema(kind)
    if len(payload) > max_bytes:
        raise Rejected("oversized", f"{len(payload)} bytes > {max_bytes}")
    try:
        wire = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types (ExtraData, ValueError, ...)
        raise Rejected("not_msgpack", type(exc).__name__) from None
    if not isinstance(wire, dict):
        raise Rejected("not_a_map", f"top level is {type(wire).__name__}")
    if "kind" not in wire:
        raise Rejected("missing_field", "kind")
    if (kind is None and (type(wire["kind"]) is not str or wire["kind"] not in SCHEMAS)) or \
            (kind is not None and wire["kind"] != kind):
        raise Rejected("wrong_kind", f"expected {kind or 'a known kind'}, got {str(wire['kind'])[:32]!r}")
    return _validate(SCHEMAS[wire["kind"]], wire, key_id=key_id, q_limit=q_bound)


def _schema(kind: str) -> Schema:
    try:
        return SCHEMAS[kind]
    except (KeyError, TypeError):
        raise Rejected("wrong_kind", f"unknown kind {kind!r}; kinds: {', '.join(SCHEMAS)}") from None


def _to_wire(name: str, spec: Spec, value: Any) -> Any:
    """Python value -> msgpack-ready value (arrays to {dtype, shape, data})."""
    if spec.type == "array":
        array = np.asarray(value)
        wanted = np.dtype(spec.dtype)
        allowed = {"f": "fiu", "i": "iu", "b": "b"}[wanted.kind]
        if array.dtype.kind not in allowed:
            raise Rejected("bad_type", f"{name}: dtype {array.dtype} cannot be sent as {spec.dtype}")
        if wanted.kind == "i" and array.size and (array.min() < _INT_LIMITS[spec.dtype][0]
                                                  or array.max() > _INT_LIMITS[spec.dtype][1]):
            raise Rejected("out_of_range", f"{name}: does not fit {spec.dtype}")
        data = np.ascontiguousarray(array, dtype=wanted)
        return {"dtype": spec.dtype, "shape": list(data.shape), "data": data.tobytes()}
    if spec.type in ("ids", "payloads"):
        return list(value) if isinstance(value, (list, tuple)) else value
    if isinstance(value, np.generic):  # numpy scalars -> Python scalars msgpack can pack
        return value.item()
    return value


def _validate(schema: Schema, wire: dict[str, Any], *, key_id: str | None, q_limit: float | None) -> dict[str, Any]:
    """Check every field of an unpacked message; return it with arrays as numpy views."""
    if "v" not in wire:
        raise Rejected("missing_field", "v")
    if type(wire["v"]) is not int or wire["v"] != SCHEMA_VERSION:
        raise Rejected("bad_version", f"v={str(wire['v'])[:16]!r}, this reader speaks v{SCHEMA_VERSION}")
    out: dict[str, Any] = {"v": wire["v"], "kind": wire["kind"]}
    sizes: dict[str, int] = {}
    for name, spec in schema.fields.items():
        if name not in wire:
            if spec.optional:
                if spec.absent_length is not None and spec.absent_length in sizes:
                    sizes[spec.length] = sizes[spec.absent_length]
                continue
            raise Rejected("missing_field", name)
        out[name] = _check_field(name, spec, wire[name], sizes, q_limit)
    for name in wire.keys() - schema.fields.keys() - {"v", "kind"}:
        if not schema.free_numeric:
            raise Rejected("unknown_field", str(name)[:64])
        out[name] = _check_free_numeric(name, wire[name])
    if key_id is not None and schema.id_field is not None and out[schema.id_field] != key_id:
        raise Rejected("id_mismatch", f"key says {key_id!r}, payload {schema.id_field} is {out[schema.id_field]!r}")
    return out


def _check_field(name: str, spec: Spec, value: Any, sizes: dict[str, int], q_limit: float | None) -> Any:
    kind = spec.type
    if kind == "int":
        if type(value) is not int:  # bool is an int subclass: refuse it
            raise Rejected("bad_type", f"{name}: expected int, got {type(value).__name__}")
        _check_range(name, spec, value)
        return value
    if kind == "float":
        if type(value) not in (int, float):
            raise Rejected("bad_type", f"{name}: expected a number, got {type(value).__name__}")
        if not math.isfinite(value):
            raise Rejected("non_finite", name)
        _check_range(name, spec, value)
        return float(value)
    if kind == "bool":
        if type(value) is not bool:
            raise Rejected("bad_type", f"{name}: expected bool, got {type(value).__name__}")
        return value
    if kind == "str":
        if type(value) is not str:
            raise Rejected("bad_type", f"{name}: expected str, got {type(value).__name__}")
        if len(value) > spec.max_len or (spec.pattern is not None and not spec.pattern.fullmatch(value)):
            raise Rejected("out_of_range", f"{name}: {value[:32]!r}")
        return value
    if kind in ("id", "role"):
        if type(value) is not str:
            raise Rejected("bad_type", f"{name}: expected str, got {type(value).__name__}")
        valid = value in ROLES if kind == "role" else ID_PATTERN.fullmatch(value) is not None
        if not valid:
            raise Rejected("bad_id", f"{name}: {value[:70]!r}")
        return value
    if kind == "ids":
        return _check_ids(name, spec, value, sizes)
    if kind == "map":
        _check_plain(name, value, depth=0)
        return value
    if kind == "array":
        return _check_array(name, spec, value, sizes, q_limit)
    if kind == "payloads":
        if type(value) is not list or not all(type(item) is bytes for item in value):
            raise Rejected("bad_type", f"{name}: expected a list of msgpack bin")
        if len(value) > MAX_AGENTS:
            raise Rejected("out_of_range", f"{name}: {len(value)} payloads > {MAX_AGENTS}")
        return value
    raise AssertionError(f"schema field {name} has unknown type {kind}")


def _check_range(name: str, spec: Spec, value: float) -> None:
    if (spec.lo is not None and value < spec.lo) or (spec.hi is not None and value > spec.hi):
        raise Rejected("out_of_range", f"{name}={value!r} not in [{spec.lo}, {spec.hi}]")


def _check_ids(name: str, spec: Spec, value: Any, sizes: dict[str, int]) -> list[str]:
    if type(value) is not list or not all(type(item) is str for item in value):
        raise Rejected("bad_type", f"{name}: expected a list of str")
    if len(value) > MAX_AGENTS:
        raise Rejected("out_of_range", f"{name}: {len(value)} ids > {MAX_AGENTS}")
    for item in value:
        if not ID_PATTERN.fullmatch(item):
            raise Rejected("bad_id", f"{name}: {item[:70]!r}")
    if spec.unique and len(set(value)) != len(value):
        raise Rejected("duplicate", f"{name}: repeated id")
    if spec.length is not None:
        sizes[spec.length] = len(value)
    return value


def _check_array(name: str, spec: Spec, value: Any, sizes: dict[str, int], q_limit: float | None) -> np.ndarray:
    if type(value) is not dict or value.keys() != {"dtype", "shape", "data"}:
        raise Rejected("bad_type", f"{name}: expected an array map {{dtype, shape, data}}")
    if value["dtype"] != spec.dtype:
        raise Rejected("bad_type", f"{name}: dtype {str(value['dtype'])[:16]!r}, expected {spec.dtype}")
    shape, data = value["shape"], value["data"]
    if type(data) is not bytes:
        raise Rejected("bad_type", f"{name}: data must be msgpack bin")
    if type(shape) is not list or len(shape) != len(spec.shape) or not all(type(d) is int and d >= 0 for d in shape):
        raise Rejected("bad_shape", f"{name}: shape {str(shape)[:40]}, expected {spec.shape}")
    for dim, expected in zip(shape, spec.shape):
        if isinstance(expected, int):
            if dim != expected:
                raise Rejected("bad_shape", f"{name}: shape {shape}, expected {spec.shape}")
        elif sizes.setdefault(expected, dim) != dim:
            raise Rejected("bad_shape", f"{name}: shape {shape} disagrees with {expected}={sizes[expected]}")
    dtype = np.dtype(spec.dtype)
    if len(data) != math.prod(shape) * dtype.itemsize:
        raise Rejected("bad_shape", f"{name}: {len(data)} bytes for shape {shape} of {spec.dtype}")
    if dtype.kind == "b":
        raw = np.frombuffer(data, dtype=np.uint8)
        if raw.size and raw.max() > 1:
            raise Rejected("out_of_range", f"{name}: bool bytes must be 0 or 1")
    array = np.frombuffer(data, dtype=dtype).reshape(shape)
    if dtype.kind == "f":
        if not np.isfinite(array).all() and (not spec.allow_inf or np.isnan(array).any() or np.isneginf(array).any()):
            raise Rejected("non_finite", name)
        if q_limit is not None and spec.q_bounded and array.size and np.abs(array).max() > q_limit * (1 + Q_BOUND_SLACK):
            raise Rejected("out_of_range", f"{name}: |Q| {np.abs(array).max():.6g} > bound {q_limit:.6g}")
    if dtype.kind != "b" and array.size:
        if (spec.lo is not None and array.min() < spec.lo) or (spec.hi is not None and array.max() > spec.hi):
            raise Rejected("out_of_range", f"{name}: elements outside [{spec.lo}, {spec.hi}]")
    if spec.unique and array.size > 1 and _has_repeats(array):
        raise Rejected("duplicate", f"{name}: repeated element")
    return array


def _has_repeats(array: np.ndarray) -> bool:
    """True if an element occurs twice (sorted neighbours equal: np.unique's test without its bookkeeping)."""
    ordered = np.sort(array, axis=None)
    return bool((ordered[1:] == ordered[:-1]).any())


def _check_plain(name: str, value: Any, depth: int) -> None:
    """Control/fault args: JSON-like data (str keys; None/bool/int/finite float/str/list/map), <= 4 deep."""
    if depth > 4:
        raise Rejected("bad_type", f"{name}: nested deeper than 4")
    if depth == 0 and type(value) is not dict:
        raise Rejected("bad_type", f"{name}: expected a map")
    if type(value) is dict:
        if len(value) > 256 or not all(type(k) is str for k in value):
            raise Rejected("bad_type", f"{name}: map keys must be str (at most 256 keys)")
        for item in value.values():
            _check_plain(name, item, depth + 1)
    elif type(value) is list:
        if len(value) > 4096:
            raise Rejected("out_of_range", f"{name}: list longer than 4096")
        for item in value:
            _check_plain(name, item, depth + 1)
    elif type(value) is float:
        if not math.isfinite(value):
            raise Rejected("non_finite", name)
    elif value is not None and type(value) not in (bool, int, str):
        raise Rejected("bad_type", f"{name}: {type(value).__name__} is not JSON-like")


def _check_free_numeric(name: Any, value: Any) -> float | int:
    if type(name) is not str or not _FREE_FIELD.fullmatch(name):
        raise Rejected("unknown_field", str(name)[:64])
    if type(value) not in (int, float):
        raise Rejected("bad_type", f"{name}: free metrics fields are numbers")
    if not math.isfinite(value):
        raise Rejected("non_finite", name)
    return value
