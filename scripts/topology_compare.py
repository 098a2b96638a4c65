"""N agents (64 by default) on N/8 sites on the bus, the nodes as a full peer mesh and as a star through the router, side by side
(docs/bus.md, "Topology"): ticks/s, deadline misses, crashes, the CPU of the whole process tree (start-up included:
getrusage of the children) and each node's own loop CPU per agent-tick (the router has no node file: not in it).

    python scripts/topology_compare.py [--agents 64] [--iterations 300] [--out docs/bench/topology<agents>.json]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def one_run(agents: int, aggregation: str, topology: str, iterations: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="qrts-topology-") as tmp:
        out = Path(tmp) / "run"
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.monotonic()
        done = subprocess.run([sys.executable, "-m", "qrts_swarm", "run", "--engine", "bus", "--quiet", "--agents", str(agents),
                               "--sites", str(agents // 8), "--episodes", "1", "--iterations", str(iterations), "--aggregation",
                               aggregation, "--staleness", "1", "--topology", topology, "--out", str(out)],
                              capture_output=True, text=True)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        result = {"exit_code": done.returncode, "wall_s": round(time.monotonic() - start, 1),
                  "tree_cpu_s": round(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime, 1)}
        try:
            summary = json.loads((out / "summary.json").read_text())
        except (OSError, ValueError) as exc:
            return {**result, "error": str(exc)[:300]}
        loop = [json.loads(p.read_text()).get("cpu_s_loop") or 0.0 for p in (out / "nodes").glob("*.json")]
        return {**result, "ticks_per_s": summary.get("ticks_per_s"), "deadline_misses": summary.get("deadline_misses"),
                "crashes": len(summary.get("crashes", [])),
                "loop_cpu_ms_per_agent_tick": round(1000 * sum(loop) / agents / iterations, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=64, help="a multiple of 8: 8 agents per site")
    parser.add_argument("--iterations", type=int, default=300)
    parser.add_argument("--out", type=Path, help="default docs/bench/topology<agents>.json")
    args = parser.parse_args()
    if args.agents < 8 or args.agents % 8:
        parser.error(f"--agents {args.agents}: use a multiple of 8 (8 agents per site)")
    args.out = args.out or Path(f"docs/bench/topology{args.agents}.json")
    results = {"command": f"python scripts/topology_compare.py --agents {args.agents} --iterations {args.iterations}",
               "agents": args.agents, "sites": args.agents // 8, "staleness": 1, "iterations": args.iterations, "runs": {}}
    for aggregation in ("coordinator", "p2p"):
        for topology in ("mesh", "star"):  # side by side, one after the other
            results["runs"][f"{aggregation} {topology}"] = one_run(args.agents, aggregation, topology, args.iterations)
            print(aggregation, topology, results["runs"][f"{aggregation} {topology}"], flush=True)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            tmp = args.out.with_suffix(".tmp")
            tmp.write_text(json.dumps(results, indent=1) + "\n")
            tmp.replace(args.out)  # atomically, after every run: a stopped comparison keeps what it measured


if __name__ == "__main__":
    main()
