"""ms a tick of one scale-study arm in process, after a 300-tick warm-up (scale.py's MEASURED_MS_PER_TICK and
docs/performance.md's relay figures come from it; run two at once to load both cores as the grid does).

    python scripts/scale_tick_rates.py fleet 64 --ticks 2000
    python scripts/scale_tick_rates.py qrts 64 --ticks 5000 & python scripts/scale_tick_rates.py independent 64 --ticks 5000
"""

from __future__ import annotations

import argparse
import json

from qrts_swarm.core.config import Config
from qrts_swarm.engine.train import train
from qrts_swarm.ops.analysis import scale


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("arm", choices=sorted(scale.arms(scale.FULL)))
    parser.add_argument("robots", type=int)
    parser.add_argument("--ticks", type=int, default=4000)
    args = parser.parse_args()
    cfg = Config.from_dict({**scale.arm_changes(args.arm, args.robots, scale.FULL), "agents": args.robots,
                            "iterations": 300, "episodes": 1})
    train(cfg)  # the warm-up: compiled kernels, first allocations
    timed = train(cfg.replace(iterations=args.ticks))
    print(json.dumps({"arm": args.arm, "robots": args.robots, "sites": cfg.sites,
                      "ms_per_tick": round(1000 * timed.wall_s / args.ticks, 3)}))


if __name__ == "__main__":
    main()
