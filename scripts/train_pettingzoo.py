"""Train the paper's Q-RTS through the PettingZoo interface, then evaluate greedily; prints SRP.

    python scripts/train_pettingzoo.py                       # 4 agents, 10 episodes of 2000 steps
    python scripts/train_pettingzoo.py --agents 8 --episodes 20

A short example of driving qrts_swarm.envs.parallel_env with your own loop. The math is the
project's one copy in qrts_swarm.core.qrts: Q' = qrts_blend (eq. 2's blend), qrts_update (eq. 2),
swarm_aggregate (eq. 3, recomputed on the changed rows after every step). Simpler than the engine's
learner (qrts_swarm.core.learner): every step is a decision step (no step delay) and there is no
far-away search; an agent whose action was overridden by collision avoidance (info "nearby") is
not updated, as in the paper.
"""

from __future__ import annotations

import argparse

import numpy as np

from qrts_swarm.core.config import LearningConfig
from qrts_swarm.core.qrts import qrts_blend, qrts_update, swarm_aggregate
from qrts_swarm.core.state import N_ACTIONS, N_STATES
from qrts_swarm.envs import parallel_env


def choose(q_local, q_swarm, states, epsilon, beta, rng):
    """Epsilon-greedy on Q'_i(s) for every agent (ties at random): (A,) actions."""
    blended = qrts_blend(q_local[np.arange(len(states)), states], q_swarm[states], beta)  # (A, 3)
    greedy = [rng.choice(np.flatnonzero(row == row.max())) for row in blended]
    explore = rng.random(len(states)) < epsilon
    return np.where(explore, rng.integers(0, N_ACTIONS, len(states)), greedy)


def run_episode(env, q_local, q_swarm, learning: LearningConfig, rng, training: bool, seed=None) -> float:
    """One episode; updates q_local and q_swarm in place when training. Returns its SRP (%)."""
    observations, infos = env.reset(seed=seed)
    agents = list(env.agents)
    index = np.arange(len(agents))
    inside = steps = 0
    epsilon = learning.epsilon if training else 0.0
    while env.agents:
        states = np.array([observations[a] for a in agents])
        actions = choose(q_local, q_swarm, states, epsilon, learning.beta, rng)
        overridden = np.array([infos[a]["nearby"] for a in agents])  # avoidance drove this step
        observations, rewards, terminations, truncations, infos = env.step(dict(zip(agents, actions.tolist())))
        next_states = np.array([observations[a] for a in agents])
        inside += sum(infos[a]["inside"] for a in agents)
        steps += len(agents)
        learn = index[~overridden]
        if training and learn.size:
            r = np.array([rewards[a] for a in agents])
            qrts_update(q_local, q_swarm, states[learn], actions[learn], r[learn], next_states[learn],
                        learning.alpha, learning.gamma, learning.beta, agents=learn)
            rows = np.unique(states[learn])
            q_swarm[rows] = swarm_aggregate(q_local[:, rows])
    return 100.0 * inside / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=4)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--iterations", type=int, default=2000, help="steps per episode")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    learning = LearningConfig()  # the paper's alpha 0.2, gamma 0.8, epsilon 0.8, beta 0.1
    env = parallel_env(agents=args.agents, iterations=args.iterations, reset="track", seed=args.seed)
    rng = np.random.default_rng(args.seed)
    q_local = np.zeros((args.agents, N_STATES, N_ACTIONS))
    q_swarm = swarm_aggregate(q_local)
    for episode in range(args.episodes):
        srp = run_episode(env, q_local, q_swarm, learning, rng, training=True,
                          seed=args.seed if episode == 0 else None)
        print(f"training episode {episode + 1:>3}/{args.episodes}: SRP {srp:5.1f} % (epsilon {learning.epsilon})")
    # Evaluation: every agent greedy on the swarm table alone (Q_i = Q_sw, so Q' = Q_sw).
    shared = np.repeat(q_swarm[None], args.agents, axis=0)
    srp = run_episode(env, shared, q_swarm, learning, rng, training=False)
    print(f"evaluation, greedy on Q_sw: SRP {srp:.1f} %")
    env.close()


if __name__ == "__main__":
    main()
