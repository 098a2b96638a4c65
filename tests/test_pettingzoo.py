"""The PettingZoo adapter: the official API and seed tests, and that it is the core World underneath."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from qrts_swarm.core.config import Config
from qrts_swarm.core.reward import reward
from qrts_swarm.core.state import N_STATES, encode_state, sensor_states
from qrts_swarm.core.streams import world_rng
from qrts_swarm.core.world import World
from qrts_swarm.envs import parallel_env


@pytest.mark.parametrize("observation", ["state", "raw"])
def test_parallel_api_test_passes(observation):
    parallel_api_test(parallel_env(agents=3, iterations=120, observation=observation), num_cycles=200)


@pytest.mark.parametrize("observation", ["state", "raw"])
def test_parallel_seed_test_passes(observation):
    # sensor noise on: the world stream is then drawn every tick, so seeding is really exercised
    noisy = {"sensors": {"noise_std": 0.01, "dropout": 0.05}}
    parallel_seed_test(lambda: parallel_env(noisy, agents=3, iterations=100, observation=observation), num_cycles=100)


def test_steps_are_the_core_world_with_its_reward_and_state():
    cfg = Config(agents=4, iterations=60, seed=5)
    env = parallel_env(cfg)
    observations, infos = env.reset(seed=11)
    world = World(cfg, 4, world_rng(11))
    obs = world.reset()
    assert [observations[f"a{i}"] for i in range(4)] == list(
        encode_state(sensor_states(obs.distances, cfg.sensors), obs.inside))
    rng = np.random.default_rng(0)
    for _ in range(40):
        actions = rng.integers(0, 3, 4)
        observations, rewards, _, _, infos = env.step({f"a{i}": int(a) for i, a in enumerate(actions)})
        obs = world.step(actions)
        expected, cases = reward(obs.distances, obs.inside, cfg.reward, cfg.sensors)
        for i in range(4):
            agent = f"a{i}"
            assert observations[agent] == encode_state(sensor_states(obs.distances[i:i + 1], cfg.sensors),
                                                       obs.inside[i:i + 1])[0]
            assert rewards[agent] == expected[i] and infos[agent]["case"] == cases[i]
            assert infos[agent]["nearby"] == obs.nearby[i] and np.array_equal(infos[agent]["pose"], obs.poses[:, i])
    assert all(0 <= o < N_STATES for o in observations.values())


def test_raw_observation_reads_no_echo_as_max_range():
    env = parallel_env(agents=2, iterations=10, observation="raw")
    env.reset(seed=0, options={"poses": np.array([[-1.45, 0.0], [0.9, 0.5], [np.pi, 0.0]])})
    observations, *_, infos = env.step({})
    far = observations["a0"]  # in the corner, facing the wall: some sensors see no border
    assert np.isinf(infos["a0"]["distances"]).any()
    assert far.shape == (6,) and np.all(far[:4] <= 1.0)
    assert np.allclose(far[:4], np.where(np.isinf(infos["a0"]["distances"]), 1.0, infos["a0"]["distances"]))
    assert env.observation_space("a0").contains(far)


def test_every_agent_is_truncated_after_iterations():
    env = parallel_env(agents=2, iterations=25)
    env.reset(seed=1)
    for k in range(25):
        *_, terminations, truncations, _ = env.step({"a0": 0, "a1": 1})
        assert all(truncations.values()) == (k == 24) and not any(terminations.values())
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_removed_agents_terminate_and_leave_the_arena():
    env = parallel_env(agents=4, iterations=100)
    env.reset(seed=2, options={"remove_at": {"a1": 3}})
    env.step({})
    env.remove_agent("a3")
    _, _, terminations, _, _ = env.step({})
    assert terminations == {"a0": False, "a1": False, "a2": False, "a3": True}
    assert env.agents == ["a0", "a1", "a2"] and env.state().shape == (3, 3)
    _, _, terminations, _, _ = env.step({})
    assert terminations["a1"] and env.agents == ["a0", "a2"] and env.state().shape == (3, 2)
    observations, *_ = env.step({"a0": 2, "a2": 2})
    assert set(observations) == {"a0", "a2"}
    with pytest.raises(ValueError, match="not a live agent"):
        env.step({"a1": 0})
    env.reset(seed=2)
    assert env.agents == env.possible_agents and env.state().shape == (3, 4)


def test_seed_reproduces_and_no_seed_continues_the_stream():
    env = parallel_env(agents=3, iterations=10)
    first, _ = env.reset(seed=4)
    poses = env.state()
    env.reset()
    assert not np.array_equal(env.state(), poses)  # the next episode starts elsewhere
    again, _ = env.reset(seed=4)
    assert again == first and np.array_equal(env.state(), poses)


def test_bad_input_is_refused():
    env = parallel_env(agents=2, iterations=10)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="Discrete"):
        env.step({"a0": 3})
    with pytest.raises(ValueError, match="observation"):
        parallel_env(observation="pixels")
    with pytest.raises(ValueError, match="unknown agents"):
        env.reset(options={"remove_at": {"b7": 1}})


def test_render_rgb_array_and_headless_human():
    env = parallel_env(agents=3, iterations=10, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[0] > 200
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 10  # the track and robots are drawn, not a blank
    env.close()
    import matplotlib

    matplotlib.use("Agg")  # as on a machine without a display, whatever this one has
    human = parallel_env(agents=2, iterations=5, render_mode="human")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        human.reset(seed=0)
        human.step({})
    assert sum("non-interactive" in str(w.message) for w in caught) == 1  # headless: warned once, not crashed


def test_the_pettingzoo_training_example_runs_and_prints_srp():
    script = Path(__file__).parents[1] / "scripts" / "train_pettingzoo.py"
    done = subprocess.run([sys.executable, str(script), "--agents", "2", "--episodes", "2", "--iterations", "150"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = [line for line in done.stdout.splitlines() if "SRP" in line]
    assert len(lines) == 3 and lines[-1].startswith("evaluation")
    assert 0.0 <= float(lines[-1].split("SRP")[1].strip(" %")) <= 100.0
