"""Is a Table 2 shortfall the policy or the crowd? Train the experiment's N-agent D = 1 run (the same
seeded run as `qrts-swarm experiment table2`, or with --arm the study's run of that arm), then evaluate
its trained tables greedily with N robots, N robots without the barrier certificate, N/2 and 1 robots
(robot i keeps agent i's table), on the Table 2 protocol otherwise.

    python scripts/crowding_check.py --agents 8 --episodes 40 --out runs/crowding.json
    python scripts/crowding_check.py --arm figures --agents 8 --episodes 20 --seed 3 --out runs/crowding_s3.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from qrts_swarm.core.metrics import srp_per_episode
from qrts_swarm.engine import rundir
from qrts_swarm.engine.train import train
from qrts_swarm.ops.analysis import study
from qrts_swarm.ops.analysis.experiments import EVALUATION_SEED_OFFSET, FULL, training_run


def main() -> None:
    parser = argparse.ArgumentParser(description="Evaluate an N-agent run's trained tables with N, N/2 and 1 robots.")
    parser.add_argument("--agents", type=int, default=8, help="agents trained together (default 8)")
    parser.add_argument("--episodes", type=int, default=40, help="greedy episodes per robot count (default 40)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--arm", choices=sorted(study.ARMS), default=None,
                        help="train the study's run of this arm (500k iterations) instead of the paper's 1M run")
    parser.add_argument("--out", type=Path, default=Path("runs/crowding.json"))
    args = parser.parse_args()
    if args.agents < 1 or args.episodes < 2:
        parser.error("--agents must be >= 1 and --episodes >= 2")

    if args.arm:
        cfg = next(s for s in study.plan(study.FULL) if s.name == study.run_name(args.arm, args.agents, args.seed)).config()
    else:
        cfg = training_run(args.agents, 1, FULL, args.seed).config()
    trained = train(cfg)  # 200 x 5000 iterations: ~4 min for 8 agents on one core
    results = {}
    cases = [(robots, True) for robots in sorted({args.agents, max(1, args.agents // 2), 1}, reverse=True)]
    cases.insert(1, (args.agents, False))
    for robots, certificate in cases:
        eval_cfg = cfg.replace(agents=robots, episodes=args.episodes, seed=cfg.seed + EVALUATION_SEED_OFFSET,
                               avoidance=dataclasses.replace(cfg.avoidance, certificate=certificate))
        evaluated = train(eval_cfg, training=False, q_init=trained.q_local[:robots])
        per_episode = srp_per_episode(evaluated.inside, eval_cfg.iterations)
        name = str(robots) if certificate else f"{robots}_no_certificate"
        results[name] = {"srp_mean": round(float(per_episode.mean()), 2),
                         "srp_std": round(float(per_episode.std(ddof=1)), 2),
                         "certificate": evaluated.certificate, "violations": evaluated.violations}
        print(f"{robots} robot(s){'' if certificate else ' without the certificate'} with the {args.agents}-agent "
              f"tables: SRP {results[name]['srp_mean']:.2f} ± {results[name]['srp_std']:.2f} %, "
              f"collisions {evaluated.violations['collision']}", flush=True)
    rundir.write_json(args.out, {"trained_agents": args.agents, "episodes": args.episodes, "seed": args.seed,
                                 "arm": args.arm, "by_robots": results})


if __name__ == "__main__":
    main()
