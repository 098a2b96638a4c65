#!/usr/bin/env python
"""Benchmarks as a script: the same code as `qrts-swarm bench` (qrts_swarm.ops.bench.benchmarks).

    python scripts/bench.py [--json] [--quick] [--only NAME ...]
"""

import sys

from qrts_swarm.cli.main import cli

if __name__ == "__main__":
    cli.main(args=["bench", *sys.argv[1:]], prog_name="scripts/bench.py")
