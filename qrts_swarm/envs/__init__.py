"""The swarm as a PettingZoo parallel environment (Gymnasium spaces), for researchers' own learners.

    from qrts_swarm.envs import parallel_env
    env = parallel_env(agents=4, iterations=5000)      # Discrete(162) states, Discrete(3) actions
    observations, infos = env.reset(seed=0)

Needs pettingzoo and gymnasium (`pip install -e ".[test]"` installs both). See swarm_env.py.
"""

from qrts_swarm.envs.swarm_env import SwarmParallelEnv, parallel_env

__all__ = ["SwarmParallelEnv", "parallel_env"]
