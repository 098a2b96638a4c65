"""How long after a killed router listens again data flows through it: a peer publishes every 10 ms to a client
(as the tools are) through a router that is killed and restarted on the same port after --outage seconds.

    python scripts/router_reconnect.py --outage 3.5            # the links' retry of bus/session.py
    python scripts/router_reconnect.py --outage 3.5 --zenoh-default   # Zenoh's own retry (1 s, doubling to 4 s)

Prints one line: the seconds from the new router's listening to the first message through it (docs/operations.md).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import threading
import time

from qrts_swarm.bus import Bus, SessionOptions, keys
from qrts_swarm.bus.session import free_port, loopback_endpoint, wait_for_listener

ZENOH_DEFAULT_RETRY = '{connect: {retry: {period_init_ms: 1000, period_max_ms: 4000, period_increase_factor: 2}}}'


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--outage", type=float, default=3.5, help="seconds between the kill and the restart")
    parser.add_argument("--zenoh-default", action="store_true", help="Zenoh's default link retry instead of ours")
    args = parser.parse_args()
    port = free_port()
    endpoint = loopback_endpoint(port)
    with tempfile.NamedTemporaryFile("w", suffix=".json5") as retry:
        retry.write(ZENOH_DEFAULT_RETRY)
        retry.flush()
        config = retry.name if args.zenoh_default else None

        def router() -> subprocess.Popen:
            proc = subprocess.Popen([sys.executable, "-m", "qrts_swarm", "router", "--listen", endpoint],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            wait_for_listener(port, lambda: proc.poll() is None, 10)
            return proc

        proc = router()
        sender = Bus.open(SessionOptions(mode="peer", connect=[endpoint], listen=["tcp/127.0.0.1:0"],
                                         config_file=config), "rreconnect", "agent", "a1", q_bound=1.0, token=False)
        tool = Bus.open(SessionOptions(mode="client", connect=[endpoint], config_file=config), "rreconnect",
                        "monitor", "m1", q_bound=1.0, token=False)
        key, seen, stop = keys.metrics("rreconnect", "agent", "a1"), [], threading.Event()
        sender.publisher(key)
        tool.subscribe(key, "metrics", lambda _k, _m: seen.append(time.monotonic()))

        def publish() -> None:
            while not stop.wait(0.01):
                sender.put(key, "metrics", time=time.time(), role="agent", id="a1", pid=1, host="h", tick=1)

        threading.Thread(target=publish, daemon=True).start()
        try:
            time.sleep(1.0)
            proc.kill()
            proc.wait()
            time.sleep(args.outage)
            proc = router()
            back = time.monotonic()
            time.sleep(10.0)
        finally:
            stop.set()
            proc.kill()
            sender.close()
            tool.close()
    after = [t for t in seen if t > back]
    print(f"first message through the restarted router: {after[0] - back:.2f} s after it listened" if after
          else "no message through the restarted router within 10 s")


if __name__ == "__main__":
    main()
