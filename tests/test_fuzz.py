"""Hostile input on a live lockstep run: >= 10,000 malformed messages on every key, from a raw Zenoh session.

What is asserted (and why it is exact enough):
- no node dies: every node writes its stats file, no handler error, the world runs every tick;
- every fuzz message is refused by every node subscribed to its key: each node's rejected count is at
  least the number of fuzz messages sent on the keys it subscribes to (world: act/*, coordinator:
  tick + q/*, agents: tick + qsw, launcher: metrics/world/world). ">=" and not "==" because other
  nodes' subscriptions (ctl, fault) may be added; the clean run must reject exactly nothing;
- summary.json's "bus"/"rejected" is the sum of the nodes' counts, by reason;
- the run ends with the same q_swarm_sha256 as the same seeded run without the fuzzer.
Every fuzz payload is checked locally to be refused before it is sent (decode, tick window, sender).
The fuzzing must end END_MARGIN ticks before the run does: a refusal is only counted by a node still
running. Fuzz messages go through the router while the run's own go peer to peer, so load slows the
fuzzer (its own Python, ~0.15 ms a message) more than the run: with six busy loops on the 2 cores,
10,000 messages took 7-13 s, i.e. 2,300 to 4,800 ticks (a 2,500-tick run once ended first).
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from qrts_swarm.bus import keys
from qrts_swarm.bus.codec import (MAX_PAYLOAD_BYTES, TICK_AHEAD, TICK_BEHIND, Rejected, decode, encode)
from qrts_swarm.core.config import Config
from qrts_swarm.nodes.run_config import run_q_bound

pytestmark = pytest.mark.timeout(240)
AGENTS = ("a0", "a1")
ITERATIONS = 12_000  # long enough that the fuzzing ends mid-run even on a loaded machine (see above)
END_MARGIN = 500  # ticks the run still has to go when the last fuzz message is sent
SEED = 11
FUZZ_MESSAGES = 10_000
FUZZ_START_TICK = TICK_BEHIND + 100  # stale ticks below the window stay >= 0
TICK_MARGIN = 50  # the fuzzer's view of the tick lags the nodes' by a few ticks at most
OVERSIZED_EVERY = 1000  # 1 MiB payloads are costly: one in a thousand
RUN_ARGS = ("--agents", str(len(AGENTS)), "--iterations", str(ITERATIONS), "--episodes", "1",
            "--aggregation", "coordinator", "--clock", "lockstep", "--seed", str(SEED), "--deadline", "60")


def start_run(out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "qrts_swarm", "run", "--out", str(out), "--quiet", *RUN_ARGS],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:  # the run's own process group: the launcher and the nodes it started
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)


def wait_for_run_json(out: Path, proc: subprocess.Popen, timeout: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            return json.loads((out / "run.json").read_text())
        except (OSError, ValueError):
            time.sleep(0.05)
    raise AssertionError(f"no run.json in {out} (launcher exit code {proc.poll()})")


class Forger:
    """Malformed payloads for each key, each one checked to be refused (`refused`)."""

    def __init__(self, run_id: str, bound: float, rng: random.Random):
        self.run_id, self.bound, self.rng = run_id, bound, rng
        self.tick = 0  # the newest tick the fuzzer saw

    def stale(self) -> int:
        return self.tick - TICK_BEHIND - TICK_MARGIN - self.rng.randrange(100)

    def future(self) -> int:
        return self.tick + TICK_AHEAD + TICK_MARGIN + self.rng.randrange(10**6)

    def valid(self, kind: str, sender: str, tick: int) -> dict:
        n = len(AGENTS)
        rows = np.array([3, 40], dtype=np.int32)
        if kind == "tick":
            return dict(tick=tick, episode=0, training=True, agents=list(AGENTS), distances=np.ones((n, 4)),
                        inside=np.ones(n, bool), nearby=np.zeros(n, bool), poses=np.zeros((3, n)))
        if kind == "act":
            return dict(tick=tick, agent=sender, action=1, reward=0.5)
        if kind == "q_rows":
            return dict(tick=tick, agent=sender, states=rows, values=np.full((2, 3), 0.5))
        if kind == "qsw_rows":
            return dict(tick=tick, states=rows, values=np.full((2, 3), 0.5), members=list(AGENTS))
        if kind == "metrics":
            return dict(time=1.0, role="world", id=sender, pid=1, host="h", tick=tick)
        if kind == "ctl":
            return dict(op="stop", target=sender, args={}, request_id="r1")
        return dict(op="partition", args={}, request_id="r1")  # fault

    def corrupt(self, kind: str, sender: str) -> tuple[str, bytes]:
        """(category, payload): a payload of `kind` broken one way."""
        rng = self.rng
        choices = ["random_bytes", "wrong_msgpack_type", "wrong_field_type", "unknown_field", "bad_version",
                   "wrong_kind", "spoofed_id"]
        if kind in ("tick", "q_rows", "qsw_rows"):
            choices += ["nan", "inf", "wrong_shape", "out_of_range"]
        if kind == "act":
            choices += ["out_of_range", "nan"]
        if kind in ("tick", "act", "q_rows", "qsw_rows"):
            choices += ["stale_tick", "future_tick"]
        if kind in ("act", "q_rows"):
            choices += ["unknown_sender"]
        category = rng.choice(choices)
        fields = self.valid(kind, sender, self.tick)
        wire = msgpack.unpackb(encode(kind, **fields), raw=False)
        if category == "random_bytes":
            return category, rng.randbytes(rng.randrange(1, 300))
        if category == "wrong_msgpack_type":
            return category, msgpack.packb(rng.choice([[1, 2], 7, "tick", None, 1.5, b"\x00"]))
        if category == "wrong_field_type":
            name = rng.choice(sorted(set(wire) - {"v", "kind"}))
            wire[name] = rng.choice([[1], None, b"b"])  # wrong for every field type (str, id, map, ids, int, array)
        elif category == "unknown_field":
            wire["colour" if kind != "metrics" else "Bad-Name"] = "red"
        elif category == "bad_version":
            wire["v"] = rng.choice([0, 2, "1", None])
        elif category == "wrong_kind":
            wire["kind"] = rng.choice([k for k in ("tick", "act", "q_rows", "qsw_rows", "nope") if k != kind])
        elif category == "spoofed_id":
            if kind in ("act", "q_rows", "metrics", "ctl"):
                wire["agent" if kind in ("act", "q_rows") else ("id" if kind == "metrics" else "target")] = \
                    "a1" if sender != "a1" else "a0"
            else:
                wire["v"] = 99  # no id to spoof on this key: a version nobody speaks
        elif category in ("nan", "inf"):
            bad = np.nan if category == "nan" else -np.inf
            if kind == "act":
                wire["reward"] = bad
            else:
                field = "distances" if kind == "tick" else "values"
                array = np.frombuffer(wire[field]["data"], "<f8").copy()
                array[rng.randrange(array.size)] = bad
                wire[field]["data"] = array.tobytes()
        elif category == "wrong_shape":
            field = "distances" if kind == "tick" else "values"
            wire[field]["shape"] = [wire[field]["shape"][0] + 1, *wire[field]["shape"][1:]]
        elif category == "out_of_range":
            if kind == "act":
                wire["action"] = rng.choice([3, -1, 2**40])
            elif kind == "tick":
                wire["tick"] = -1
            elif rng.random() < 0.5:
                wire["states"]["data"] = np.array([3, 162], "<i4").tobytes()  # an unknown state
            else:  # one forged row of large magnitude would take over Q_sw under eq. 3
                wire["values"]["data"] = np.full((2, 3), self.bound * rng.choice([1.5, -3.0, 1e6])).tobytes()
        elif category == "stale_tick":
            wire["tick"] = max(0, self.stale())
        elif category == "future_tick":
            wire["tick"] = self.future()
        elif category == "unknown_sender":
            return category, encode(kind, **self.valid(kind, "zz9", self.tick))
        return category, msgpack.packb(wire, use_bin_type=True)

    def refused(self, kind: str, key: str, payload: bytes) -> bool:
        """Would a node refuse it? decode (with the key's id and the run's bound), the tick window, the sender."""
        parsed = keys.parse(key)
        try:
            message = decode(kind, payload, key_id=parsed.node_id, q_bound=self.bound)
        except Rejected:
            return True
        if "tick" in message and kind in ("tick", "act", "q_rows", "qsw_rows"):
            if message["tick"] < self.tick - TICK_BEHIND - 10 or message["tick"] > self.tick + TICK_AHEAD + 10:
                return True
        return message.get("agent") not in (None, *AGENTS)


def fuzz_targets(run_id: str) -> list[tuple[str, str, str, tuple[str, ...]]]:
    """(key, kind, sender id, nodes subscribed to it) for every key of the run."""
    r = run_id
    subscribers_tick = ("agent-a0", "agent-a1", "coordinator-coordinator")
    targets = [(keys.tick(r), "tick", "world", subscribers_tick),
               (keys.qsw(r), "qsw_rows", "coordinator", ("agent-a0", "agent-a1")),
               (keys.metrics(r, "world", "world"), "metrics", "world", ("launcher-launcher",)),
               (keys.metrics(r, "agent", "a0"), "metrics", "a0", ()),
               (keys.ctl(r, "all"), "ctl", "all", ()),
               (keys.ctl(r, "a0"), "ctl", "a0", ()),
               (keys.fault(r), "fault", "x", ()),
               (keys.qsw_table(r), "table", "coordinator", ()),
               (keys.config(r), "reply", "config", ())]
    for agent in (*AGENTS, "zz9"):
        targets.append((keys.act(r, agent), "act", agent, ("world-world",)))
        targets.append((keys.q_rows(r, agent), "q_rows", agent, ("coordinator-coordinator",)))
        targets.append((keys.q_table(r, agent), "table", agent, ()))
    return targets


def corrupt_any(forger: Forger, kind: str, sender: str) -> tuple[str, bytes]:
    if kind in ("table", "reply"):  # queryable keys: a put reaches no subscriber; still broken
        return "random_bytes", forger.rng.randbytes(40)
    return forger.corrupt(kind, sender)


def fuzz(endpoint: str, run_id: str, bound: float, report: dict) -> None:
    """Send FUZZ_MESSAGES refused payloads round-robin over every key, once the run is FUZZ_START_TICK in."""
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    deadline = time.monotonic() + 30
    while True:  # run.json is written before the router listens
        try:
            session = zenoh.open(config)
            break
        except zenoh.ZError:
            assert time.monotonic() < deadline, f"no router on {endpoint} in 30 s"
            time.sleep(0.1)
    forger = Forger(run_id, bound, random.Random(SEED))
    sent: Counter = Counter()
    per_node: Counter = Counter()
    categories: Counter = Counter()

    def on_tick(sample: zenoh.Sample) -> None:
        try:  # our own forged ticks land here too: keep only valid ones next to the last (the world's)
            tick = decode("tick", sample.payload.to_bytes())["tick"]
        except Rejected:
            return
        if forger.tick < tick <= forger.tick + TICK_AHEAD:
            forger.tick = tick

    subscriber = session.declare_subscriber(keys.tick(run_id), on_tick)
    try:
        deadline = time.monotonic() + 60
        while forger.tick < FUZZ_START_TICK:
            assert time.monotonic() < deadline, f"the run did not reach tick {FUZZ_START_TICK} in 60 s"
            time.sleep(0.01)
        report["start_tick"] = forger.tick
        targets = fuzz_targets(run_id)
        started = time.perf_counter()
        for i in range(FUZZ_MESSAGES):
            key, kind, sender, subscribers = targets[i % len(targets)]
            if i % OVERSIZED_EVERY == OVERSIZED_EVERY - 1:
                category, payload = "oversized", b"\x00" * (MAX_PAYLOAD_BYTES + 1)
            else:
                category, payload = corrupt_any(forger, kind, sender)
            assert forger.refused(kind, key, payload), (category, key)
            session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            sent[key] += 1
            categories[category] += 1
            per_node.update(subscribers)
        report.update(sent=sum(sent.values()), keys=len(sent), per_node=dict(per_node), categories=dict(categories),
                      end_tick=forger.tick, fuzz_s=time.perf_counter() - started)
    finally:
        subscriber.undeclare()
        session.close()


def node_stats(out: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((out / "nodes").glob("*.json"))}


def test_fuzzed_run_rejects_everything_and_learns_the_same_table(tmp_path):
    cfg = Config(agents=len(AGENTS), iterations=ITERATIONS, episodes=1, aggregation="coordinator", seed=SEED)
    bound = run_q_bound(cfg)
    clean_out, fuzz_out = tmp_path / "clean", tmp_path / "fuzzed"
    clean = start_run(clean_out)
    try:
        clean_log = clean.communicate(timeout=180)[0].decode(errors="replace")
    finally:
        stop(clean)
    assert clean.returncode == 0, clean_log[-2000:]
    clean_summary = json.loads((clean_out / "summary.json").read_text())
    assert clean_summary["bus"]["rejected"] == {}, "a clean run must refuse no message"

    report: dict = {}
    run = start_run(fuzz_out)
    try:
        run_json = wait_for_run_json(fuzz_out, run)
        fuzzer_errors: list[BaseException] = []

        def fuzz_thread() -> None:
            try:
                fuzz(run_json["endpoint"], run_json["run_id"], bound, report)
            except BaseException as exc:  # surfaced below, in the test's thread
                fuzzer_errors.append(exc)

        thread = threading.Thread(target=fuzz_thread, daemon=True)
        thread.start()
        thread.join(timeout=150)
        assert not thread.is_alive(), "the fuzzer did not finish in 150 s"
        if fuzzer_errors:
            raise fuzzer_errors[0]
        fuzz_log = run.communicate(timeout=180)[0].decode(errors="replace")
    finally:
        stop(run)
    assert run.returncode == 0, fuzz_log[-2000:]
    summary = json.loads((fuzz_out / "summary.json").read_text())
    print(json.dumps({k: report[k] for k in ("sent", "keys", "start_tick", "end_tick", "fuzz_s", "categories")}))
    print(json.dumps(summary["bus"]["rejected"]))

    assert report["sent"] >= FUZZ_MESSAGES
    # every node must still be running when the last fuzz message arrives, or its refusal is not counted
    assert report["end_tick"] < ITERATIONS - END_MARGIN, f"the fuzzer ended at tick {report['end_tick']}: too late"
    stats = node_stats(fuzz_out)
    assert set(stats) == {"world-world", "coordinator-coordinator", "launcher-launcher",
                          *(f"agent-{a}" for a in AGENTS)}, "every node must live to write its stats"
    world = json.loads((fuzz_out / "world.json").read_text())
    assert world["ticks"] == ITERATIONS and world["deadline_misses"] == 0
    for name, record in stats.items():
        assert record["stats"]["handler_errors"] == 0, name
        rejected = sum(record["stats"]["rejected"].values())
        assert rejected >= report["per_node"].get(name, 0), (name, rejected, report["per_node"].get(name))
    by_reason: Counter = Counter()
    for record in stats.values():
        by_reason.update(record["stats"]["rejected"])
    assert summary["bus"]["rejected"] == dict(by_reason)
    for reason in ("oversized", "not_msgpack", "not_a_map", "bad_type", "bad_shape", "non_finite", "out_of_range",
                   "id_mismatch", "stale_tick", "future_tick", "unknown_sender", "bad_version", "wrong_kind"):
        assert by_reason[reason] > 0, f"no {reason} rejection counted: {dict(by_reason)}"
    assert summary["q_swarm_sha256"] == clean_summary["q_swarm_sha256"]
