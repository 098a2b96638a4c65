"""Kill an agent of a live run and add a new one, through the Python API (qrts_swarm.ops.live).

    python scripts/kill_and_add.py runs/latest a1

Kills `a1` (kill -9, by the run's launcher), waits until its liveliness token is gone, spawns a
fresh agent (the first free id a<k>), waits until it is a member, and prints the members.
"""

import sys

from qrts_swarm.ops.live.control import Control

run_dir, victim = sys.argv[1], sys.argv[2]
with Control(run_dir) as ctl:
    print("killed", ctl.kill(victim))
    if not ctl.membership.wait_gone("agent", victim, timeout=2.0):
        sys.exit(f"{victim} still has a token after 2 s")
    before = len(ctl.membership.ids("agent"))
    added = ctl.spawn()
    print("spawned", added)
    if not ctl.membership.wait_for("agent", before + 1, timeout=20.0):
        sys.exit(f"{added['id']} did not join within 20 s")
    for member in ctl.list():
        print(f"{member['id']:<12} {member['role']:<12} pid {member['pid']} alive {member['alive']} "
              f"started by {member['started_by']}")
