"""What the codec costs per message, with its checks (docs/performance.md, bus_ceiling): encode and decode of
representative messages of an N-agent run, the ones `qrts_swarm.bus.ceiling.Plan.sizes` sizes.

    python scripts/codec_cost.py [--agents 8] [--calls 2000]
"""

from __future__ import annotations

import argparse
import timeit

import numpy as np

from qrts_swarm.bus.codec import decode, encode
from qrts_swarm.core.state import N_ACTIONS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=8)
    parser.add_argument("--calls", type=int, default=2000)
    args = parser.parse_args()
    n, ids = args.agents, [f"a{i}" for i in range(args.agents)]
    messages = {
        "tick": dict(tick=10_000, episode=0, training=True, agents=ids, distances=np.ones((n, 4)),
                     inside=np.ones(n, bool), nearby=np.zeros(n, bool), poses=np.ones((3, n))),
        "act": dict(tick=10_000, agent="a0", action=2, reward=-0.5),
        "q_rows": dict(tick=10_000, agent="a0", states=np.array([7]), values=np.zeros((1, N_ACTIONS))),
        "qsw_rows": dict(tick=10_000, states=np.arange(n), values=np.zeros((n, N_ACTIONS)), members=ids),
    }
    for kind, fields in messages.items():
        payload = encode(kind, **fields)
        encode_us = min(timeit.repeat(lambda: encode(kind, **fields), number=args.calls, repeat=3)) / args.calls * 1e6
        decode_us = min(timeit.repeat(lambda: decode(kind, payload, q_bound=100.0), number=args.calls,
                                      repeat=3)) / args.calls * 1e6
        print(f"{kind:9} {len(payload):5d} B  encode {encode_us:6.1f} us  decode {decode_us:6.1f} us")


if __name__ == "__main__":
    main()
