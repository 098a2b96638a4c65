"""bench: benchmarks beside rps (the Robotarium simulator) and of the distributed bus (benchmarks.py)."""
