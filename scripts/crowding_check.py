"""Is a Table 2 shortfall the policy or the crowd? Train the experiment's N-agent D = 1 run (the same
seeded run as `qrts-swarm experiment table2`), then evaluate its trained tables greedily with N, N/2
and 1 robots (robot i keeps agent i's table), on the Table 2 protocol otherwise.

    python scripts/crowding_check.py --agents 8 --episodes 40 --out runs/crowding.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from qrts_swarm.core.metrics import srp_per_episode
from qrts_swarm.engine import rundir
from qrts_swarm.engine.train import train
from qrts_swarm.ops.analysis.experiments import EVALUATION_SEED_OFFSET, FULL, training_run


def main() -> None:
    parser = argparse.ArgumentParser(description="Evaluate an N-agent run's trained tables with N, N/2 and 1 robots.")
    parser.add_argument("--agents", type=int, default=8, help="agents trained together (default 8)")
    parser.add_argument("--episodes", type=int, default=40, help="greedy episodes per robot count (default 40)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/crowding.json"))
    args = parser.parse_args()
    if args.agents < 1 or args.episodes < 2:
        parser.error("--agents must be >= 1 and --episodes >= 2")

    cfg = training_run(args.agents, 1, FULL, args.seed).config()
    trained = train(cfg)  # 200 x 5000 iterations: ~4 min for 8 agents on one core
    results = {}
    for robots in sorted({args.agents, max(1, args.agents // 2), 1}, reverse=True):
        eval_cfg = cfg.replace(agents=robots, episodes=args.episodes, seed=cfg.seed + EVALUATION_SEED_OFFSET)
        evaluated = train(eval_cfg, training=False, q_init=trained.q_local[:robots])
        per_episode = srp_per_episode(evaluated.inside, eval_cfg.iterations)
        results[str(robots)] = {"srp_mean": round(float(per_episode.mean()), 2),
                                "srp_std": round(float(per_episode.std(ddof=1)), 2),
                                "certificate": evaluated.certificate}
        print(f"{robots} robot(s) with the {args.agents}-agent tables: SRP {results[str(robots)]['srp_mean']:.2f} "
              f"± {results[str(robots)]['srp_std']:.2f} %", flush=True)
    rundir.write_json(args.out, {"trained_agents": args.agents, "episodes": args.episodes, "seed": args.seed,
                                 "by_robots": results})


if __name__ == "__main__":
    main()
