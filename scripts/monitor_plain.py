"""Follow a live qrts-swarm run with ONLY zenoh and msgpack, written from docs/bus.md (no qrts_swarm import).

    python scripts/monitor_plain.py runs/latest            # a run directory (reads run.json)
    python scripts/monitor_plain.py RUN_ID tcp/127.0.0.1:PORT

Prints, about once a second: the world's tick, then one line per node seen (liveliness token and
the last `metrics` message: tick, ticks/s, dropped/rejected counts). Ctrl-C stops (the session is closed).
"""

import json
import sys
import threading
import time
from pathlib import Path

import msgpack
import zenoh

if len(sys.argv) == 2:
    run = json.loads((Path(sys.argv[1]) / "run.json").read_text())
    run_id, endpoint = run["run_id"], run["endpoint"]
elif len(sys.argv) == 3:
    run_id, endpoint = sys.argv[1], sys.argv[2]
else:
    sys.exit("usage: monitor_plain.py RUN_DIR | RUN_ID ENDPOINT")

config = zenoh.Config()
config.insert_json5("mode", '"client"')
config.insert_json5("connect/endpoints", json.dumps([endpoint]))
config.insert_json5("scouting/multicast/enabled", "false")

lock = threading.Lock()
latest = {}  # (role, id) -> last metrics map
alive = set()  # (role, id) with a liveliness token


def on_metrics(sample):
    message = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
    if message.get("kind") == "metrics":
        with lock:
            latest[(message["role"], message["id"])] = message


def on_token(sample):
    role, node = str(sample.key_expr).split("/")[-2:]  # qrts/<run>/alive/<role>/<id>
    with lock:
        (alive.add if sample.kind == zenoh.SampleKind.PUT else alive.discard)((role, node))


with zenoh.open(config) as session:
    session.declare_subscriber(f"qrts/{run_id}/metrics/**", on_metrics)
    session.liveliness().declare_subscriber(f"qrts/{run_id}/alive/**", on_token, history=True)
    try:
        while True:
            time.sleep(1.0)
            now = time.time()
            with lock:
                world = latest.get(("world", "world"), {})
                print(f"run {run_id} tick {world.get('tick')}")
                for role, node in sorted(set(latest) | alive):
                    if role == "monitor":
                        continue
                    m = latest.get((role, node), {})
                    seen = f"{now - m['time']:.1f}s ago" if m else "no metrics"
                    print(f"  {node:<12} {role:<12} {'alive' if (role, node) in alive else 'GONE ':<6} pid {m.get('pid')} "
                          f"tick {m.get('tick')} {m.get('ticks_per_s')}/s dropped {m.get('dropped_in', 0)}+"
                          f"{m.get('dropped_out', 0)} rejected {m.get('rejected')} ({seen})")
    except KeyboardInterrupt:
        pass
