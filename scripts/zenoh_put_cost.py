"""What one Zenoh `Publisher.put` costs the caller, from an otherwise idle process (docs/performance.md,
bus_ceiling): a router and a subscriber in two other processes, session options as every node's.

    python scripts/zenoh_put_cost.py [--puts 3000] [--bytes 120]

Prints the mean wall time of a put, express and not, in a burst and paced at 500 puts/s.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

KEY = "qrts/put-cost/x"


def _subscriber(endpoint: str, ready, stop) -> None:
    from qrts_swarm.bus.session import SessionOptions, open_session

    session = open_session(SessionOptions(mode="peer", listen=["tcp/127.0.0.1:0"], connect=[endpoint]))
    try:
        session.declare_subscriber(KEY, lambda sample: None)
        ready.set()
        stop.wait(60)
    finally:
        session.close()


def main() -> None:
    import zenoh

    from qrts_swarm.bus.session import SessionOptions, free_port, loopback_endpoint, open_session, run_router

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--puts", type=int, default=3000)
    parser.add_argument("--bytes", type=int, default=120)
    args = parser.parse_args()
    context = mp.get_context("spawn")
    endpoint, stop, ready = loopback_endpoint(free_port()), context.Event(), context.Event()
    router = context.Process(target=run_router, args=(SessionOptions(listen=[endpoint]), stop))
    router.start()
    time.sleep(1.0)
    subscriber = context.Process(target=_subscriber, args=(endpoint, ready, stop))
    subscriber.start()
    ready.wait(10)
    session = open_session(SessionOptions(mode="peer", listen=["tcp/127.0.0.1:0"], connect=[endpoint]))
    try:
        time.sleep(1.0)  # the subscriber's declaration reaches this session
        payload = b"x" * args.bytes
        for express in (True, False):
            publisher = session.declare_publisher(KEY, express=express, congestion_control=zenoh.CongestionControl.BLOCK)
            for pace in (None, 500.0):
                spent = 0.0
                for _ in range(args.puts):
                    start = time.perf_counter()
                    publisher.put(payload)
                    spent += time.perf_counter() - start
                    if pace:
                        time.sleep(1.0 / pace)
                print(f"express={express!s:5} {'paced 500/s' if pace else 'burst':11} {spent / args.puts * 1e6:6.1f} us per put")
            publisher.undeclare()
    finally:
        session.close()
        stop.set()
        subscriber.join(10)
        router.join(10)


if __name__ == "__main__":
    main()
