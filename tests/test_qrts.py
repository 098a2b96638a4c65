"""Eqs. 1-3 (qrts.py) and the per-agent learner state machine (learner.py)."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from qrts_swarm.core.config import Config, LearningConfig
from qrts_swarm.core.learner import Learners
from qrts_swarm.core.qrts import MEMBER_CAPACITY, MemberTables, q_learning_update, qrts_blend, qrts_update, swarm_aggregate
from qrts_swarm.core.reward import reward
from qrts_swarm.core.state import N_ACTIONS, N_STATES, encode_state, sensor_states
from qrts_swarm.core.streams import agent_rng

values = st.floats(-50, 50, allow_nan=False, width=64)
SETTINGS = settings(max_examples=60, deadline=None)


@st.composite
def tables(draw, min_agents=1, max_agents=6, states=5):
    a = draw(st.integers(min_agents, max_agents))
    # draw from a small pool so that ties and opposite values (x, -x) actually occur
    pool = draw(st.lists(values, min_size=1, max_size=6))
    pool = pool + [-v for v in pool]
    idx = draw(arrays(np.int64, (a, states, N_ACTIONS), elements=st.integers(0, len(pool) - 1)))
    return np.asarray(pool, dtype=np.float64)[idx]


@st.composite
def transitions(draw, agents, states=5):
    s = draw(arrays(np.int64, agents, elements=st.integers(0, states - 1)))
    a = draw(arrays(np.int64, agents, elements=st.integers(0, N_ACTIONS - 1)))
    r = draw(arrays(np.float64, agents, elements=values))
    s_next = draw(arrays(np.int64, agents, elements=st.integers(0, states - 1)))
    return s, a, r, s_next


@SETTINGS
@given(tables())
def test_eq3_picks_an_agents_value_of_largest_magnitude(q):
    swarm = swarm_aggregate(q)
    assert swarm.shape == q.shape[1:]
    assert np.all((q == swarm).any(axis=0))  # every entry is one of the agents' values
    assert np.array_equal(np.abs(swarm), np.abs(q).max(axis=0))  # ... of largest magnitude
    tie = np.abs(q.max(axis=0)) == np.abs(q.min(axis=0))
    assert np.array_equal(swarm[tie], q.max(axis=0)[tie])  # |max| == |min|: the max (eq. 3's >=)


@SETTINGS
@given(tables(min_agents=2), st.randoms(use_true_random=False))
def test_eq3_is_invariant_to_agent_order(q, random):
    order = list(range(q.shape[0]))
    random.shuffle(order)
    assert np.array_equal(swarm_aggregate(q[order]), swarm_aggregate(q))


@SETTINGS
@given(tables(states=6))
def test_eq3_on_selected_rows_equals_rows_of_the_whole_table(q):
    rows = np.array([4, 1, 1])
    assert np.array_equal(swarm_aggregate(q[:, rows]), swarm_aggregate(q)[rows])


def _scalar_qrts(q_i, q_sw, s, a, r, s_next, alpha, gamma, beta):
    """Eq. 2 written out for one agent, the oracle of the vectorised version."""
    blended = beta * q_i + (1 - beta) * q_sw
    return (1 - alpha) * blended[s, a] + alpha * (r + gamma * blended[s_next].max())


@SETTINGS
@given(st.data(), tables(), st.floats(0, 1), st.floats(0, 0.99), st.floats(0, 1))
def test_eq2_matches_the_formula_for_every_agent(data, q, alpha, gamma, beta):
    swarm = swarm_aggregate(q)
    s, a, r, s_next = data.draw(transitions(q.shape[0]))
    expected = [_scalar_qrts(q[i], swarm, s[i], a[i], r[i], s_next[i], alpha, gamma, beta) for i in range(len(s))]
    before = q.copy()
    new = qrts_update(q, swarm, s, a, r, s_next, alpha, gamma, beta)
    np.testing.assert_allclose(new, expected, rtol=1e-12, atol=1e-12)  # blend rounding only
    assert np.array_equal(q[np.arange(len(s)), s, a], new)
    untouched = np.ones(q.shape, dtype=bool)
    untouched[np.arange(len(s)), s, a] = False
    assert np.array_equal(q[untouched], before[untouched])  # only (s, a) of each agent changes


@SETTINGS
@given(st.data(), tables(max_agents=1), st.floats(0, 1), st.floats(0, 0.99), st.floats(0, 1))
def test_one_agent_qrts_is_exactly_plain_q_learning(data, q, alpha, gamma, beta):
    s, a, r, s_next = data.draw(transitions(1))
    plain = q.copy()
    q_learning_update(plain, s, a, r, s_next, alpha, gamma)
    shared = q.copy()  # the swarm table of one agent: eq. 3 over its own table
    qrts_update(shared, swarm_aggregate(shared), s, a, r, s_next, alpha, gamma, beta)
    independent = q.copy()  # aggregation "independent": the agent's own table as its view
    qrts_update(independent, independent, s, a, r, s_next, alpha, gamma, beta)
    assert np.array_equal(shared, plain) and np.array_equal(independent, plain)


@SETTINGS
@given(st.data(), tables(min_agents=2), tables(min_agents=1, max_agents=1), st.floats(0, 1), st.floats(0, 0.99))
def test_beta_one_makes_agents_independent(data, q, other, alpha, gamma):
    s, a, r, s_next = data.draw(transitions(q.shape[0]))
    plain = q.copy()
    q_learning_update(plain, s, a, r, s_next, alpha, gamma)
    for swarm in (swarm_aggregate(q), other[0], np.zeros_like(q[0])):  # whatever the swarm holds
        updated = q.copy()
        qrts_update(updated, swarm, s, a, r, s_next, alpha, gamma, beta=1.0)
        assert np.array_equal(updated, plain)


@SETTINGS
@given(tables(), tables(), st.floats(0, 1))
def test_blend_is_exact_where_tables_agree(q_local, q_swarm, beta):
    n = min(len(q_local), len(q_swarm))
    q_local, q_swarm = q_local[:n], q_swarm[:n]
    blended = qrts_blend(q_local, q_swarm, beta)
    same = q_local == q_swarm
    assert np.array_equal(blended[same], q_local[same])
    lo, hi = np.minimum(q_local, q_swarm), np.maximum(q_local, q_swarm)
    assert np.all((blended >= lo - 1e-12 * np.abs(lo)) & (blended <= hi + 1e-12 * np.abs(hi)))


# ---------------------------------------------------------------- Learners


def _config(**learning) -> Config:
    return Config(learning=dataclasses.replace(LearningConfig(), **learning))


def _random_observations(rng, ticks, agents, p_nearby=0.05, p_inf=0.3):
    """(T, A, 4) readings, (T, A) inside, (T, A) nearby: random poses' worth of inputs."""
    d = rng.uniform(0.0, 1.0, (ticks, agents, 4))
    d[rng.random(d.shape) < p_inf] = np.inf
    d[rng.random((ticks, agents)) < 0.05] = np.inf  # now and then nothing in range: far-away search
    return d, rng.random((ticks, agents)) < 0.5, rng.random((ticks, agents)) < p_nearby


def test_one_agent_with_eq3_swarm_equals_an_independent_learner_bit_for_bit():
    cfg = _config()
    d, inside, nearby = _random_observations(np.random.default_rng(1), 400, 1)
    swarm_learner, independent = Learners(cfg, [0], seed=5), Learners(cfg, [0], seed=5)
    swarm = swarm_aggregate(swarm_learner.q_local)
    for t in range(len(d)):
        changed = swarm_learner.observe(d[t], inside[t], nearby[t], swarm)
        if changed[0] >= 0:
            swarm[changed] = swarm_aggregate(swarm_learner.q_local[:, changed])
        independent.observe(d[t], inside[t], nearby[t], independent.q_local)
        a1 = swarm_learner.decide(swarm, training=True)
        a2 = independent.decide(independent.q_local, training=True)
        assert np.array_equal(a1, a2)
    assert np.array_equal(swarm_learner.q_local, independent.q_local)
    assert np.count_nonzero(independent.q_local) > 50  # it did learn


@pytest.mark.parametrize("aggregation", ["coordinator", "independent"])
def test_agent_process_reproduces_the_engines_agent(aggregation):
    cfg, n = _config(), 4
    d, inside, nearby = _random_observations(np.random.default_rng(2), 300, n, p_nearby=0.1)
    engine = Learners(cfg, range(n), seed=11)
    processes = [Learners(cfg, [i], seed=11) for i in range(n)]
    swarm = swarm_aggregate(engine.q_local)
    for t in range(len(d)):
        if t == 150:
            engine.reset_episode()
            for p in processes:
                p.reset_episode()
        view = engine.q_local if aggregation == "independent" else swarm
        swarm_before = swarm.copy()  # the Q_sw an agent process holds when it observes
        changed = engine.observe(d[t], inside[t], nearby[t], view)
        rows = np.unique(changed[changed >= 0])
        swarm[rows] = swarm_aggregate(engine.q_local[:, rows])
        actions = engine.decide(view, training=True)
        for i, p in enumerate(processes):
            independent = aggregation == "independent"
            p_changed = p.observe(d[t, i:i + 1], inside[t, i:i + 1], nearby[t, i:i + 1],
                                  p.q_local if independent else swarm_before)
            assert p_changed[0] == changed[i]
            assert p.decide(p.q_local if independent else swarm, training=True)[0] == actions[i]
            assert p.rewards[0] == engine.rewards[i]
    for i, p in enumerate(processes):
        assert np.array_equal(p.q_local[0], engine.q_local[i])
    assert np.count_nonzero(engine.q_local) > 100


def test_learners_update_is_eq2_on_the_pending_transition():
    cfg = _config(step_delay=0)
    rng = np.random.default_rng(4)
    learners = Learners(cfg, [0, 1], seed=0, q_init=rng.normal(size=(2, N_STATES, N_ACTIONS)))
    swarm = swarm_aggregate(learners.q_local)
    d0, d1 = np.array([[0.3, np.inf, 0.3, np.inf]] * 2), np.array([[0.15, 0.7, 0.4, 0.7]] * 2)
    inside = np.array([True, True])
    learners.observe(d0, inside, np.zeros(2, bool), swarm)
    s, a = learners.states.copy(), learners.decide(swarm, training=True)
    expected = learners.q_local.copy()
    r, _ = reward(d1, inside, cfg.reward, cfg.sensors)
    changed = learners.observe(d1, inside, np.zeros(2, bool), swarm)
    qrts_update(expected, swarm, s, a, r, learners.states, cfg.learning.alpha, cfg.learning.gamma, cfg.learning.beta)
    assert np.array_equal(changed, s) and learners.learning.all()
    assert np.array_equal(learners.q_local, expected)
    assert np.array_equal(learners.rewards, r)


def _run(learners, d, inside, nearby, training=True):
    """Per tick: (changed, learning, actions, rewards, rng draws so far) of agent 0."""
    log = []
    for t in range(len(d)):
        changed = learners.observe(d[t], inside[t], nearby[t], learners.q_local, training=training)
        actions = learners.decide(learners.q_local, training)
        log.append((changed[0], learners.learning[0], actions[0], learners.rewards[0]))
    return log


def test_step_delay_holds_the_action_and_the_recorded_reward():
    delay = 2
    cfg = _config(step_delay=delay)
    rng = np.random.default_rng(6)
    d, inside, _ = _random_observations(rng, 40, 1, p_inf=0.0)
    nearby = np.zeros((40, 1), dtype=bool)
    nearby[20] = True  # one tick of avoidance
    learners = Learners(cfg, [0], seed=3)
    log = _run(learners, d, inside, nearby)
    r_true = reward(d[:, 0], inside[:, 0], cfg.reward, cfg.sensors)[0]
    decisions = [0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 33, 36, 39]  # 20 paused, 21 decides afresh
    for t, (changed, learning, action, recorded) in enumerate(log):
        if t in decisions:
            assert recorded == r_true[t]
            assert learning == (t not in (0, 21))  # nothing pending at the start and after the pause
            assert (changed >= 0) == learning
        elif t == 20:
            assert not learning and recorded == r_true[t] and action == log[19][2]
        else:
            last = max(x for x in decisions if x < t)
            assert not learning and changed == -1
            assert action == log[last][2] and recorded == log[last][3]  # held action, repeated reward
    draws = agent_rng(3, 0)
    draws.random(2 * len(decisions))
    assert learners.rngs[0].random() == draws.random()  # exactly two uniforms per decision tick


def test_far_away_search_picks_an_action_other_than_the_previous_one():
    ticks = 200
    d = np.full((ticks, 1, 4), np.inf)
    inside, nearby = np.zeros((ticks, 1), bool), np.zeros((ticks, 1), bool)
    q_init = np.zeros((N_STATES, N_ACTIONS))
    q_init[:, 2] = 1.0  # greedy would always go straight
    searching = Learners(_config(step_delay=0, epsilon=0.0), [0], seed=1, q_init=q_init)
    log = _run(searching, d, inside, nearby)
    actions = [a for _, _, a, _ in log]
    assert all(a != b for a, b in zip(actions, actions[1:]))
    assert set(actions) == {0, 1, 2}
    assert sum(learning for _, learning, _, _ in log) == ticks - 1  # Q-learning keeps running
    assert not np.array_equal(searching.q_local[0], q_init)
    # without the search (and alpha 0, so that the table keeps preferring straight) it goes straight
    greedy = Learners(_config(step_delay=0, epsilon=0.0, alpha=0.0, far_away_search=False), [0], seed=1,
                      q_init=q_init)
    assert {a for _, _, a, _ in _run(greedy, d, inside, nearby)} == {2}


def test_greedy_ties_are_broken_at_random_and_epsilon_follows_training():
    d = np.tile(np.array([0.3, np.inf, 0.3, np.inf]), (300, 1, 1))
    inside, nearby = np.ones((300, 1), bool), np.zeros((300, 1), bool)
    tied = Learners(_config(step_delay=0, alpha=0.0), [0], seed=2)  # alpha 0: the zero table stays tied
    assert {a for *_, a, _ in _run(tied, d, inside, nearby, training=False)} == {0, 1, 2}
    q_init = np.zeros((N_STATES, N_ACTIONS))
    q_init[:, 1] = 1.0
    for training, expect_only_left in ((False, True), (True, False)):  # eval_epsilon 0, epsilon 0.8
        learners = Learners(_config(step_delay=0, alpha=0.0), [0], seed=2, q_init=q_init)
        actions = [a for *_, a, _ in _run(learners, d, inside, nearby, training=training)]
        assert (set(actions) == {1}) == expect_only_left
    frozen = Learners(_config(step_delay=0), [0], seed=2, q_init=q_init)
    _run(frozen, d, inside, nearby, training=False)
    assert np.array_equal(frozen.q_local[0], q_init)  # evaluation does not update


@pytest.mark.parametrize("view", ["shared", "per agent", "independent"])
def test_the_learners_loop_is_the_specification_bit_for_bit_compiled_or_not(view):
    # the per-agent loop of core/learner.py, as Python (agent processes) and compiled (in process), against
    # the vectorised specification: states and rewards of core/state.py and core/reward.py, eq. 2 of
    # core/qrts.py on the pending transitions, and the epsilon-greedy draw written out
    cfg, n, ticks = _config(), 6, 600
    rng = np.random.default_rng(9)
    d, inside, nearby = _random_observations(rng, ticks, n, p_nearby=0.1)
    loops = [Learners(cfg, range(n), seed=4, compiled=compiled) for compiled in (False, True)]
    spec = {"q": np.zeros((n, N_STATES, N_ACTIONS)), "pending": np.full(n, -1), "action": np.zeros(n, np.int64),
            "hold": np.zeros(n, np.int64), "rewards": np.zeros(n), "actions": np.full(n, 2)}
    draws = [agent_rng(4, i) for i in range(n)]
    lr = cfg.learning
    for t in range(ticks):
        training = t % 100 < 90
        swarm = {"shared": swarm_aggregate(spec["q"]), "per agent": rng.normal(size=(n, N_STATES, N_ACTIONS)),
                 "independent": None}[view]
        # the specification, vectorised
        states = encode_state(sensor_states(d[t], cfg.sensors), inside[t])
        r, _ = reward(d[t], inside[t], cfg.reward, cfg.sensors)
        hold = np.where(nearby[t], 0, spec["hold"])
        holding = hold > 0
        hold -= holding
        deciding = ~(nearby[t] | holding)
        learn = deciding & (spec["pending"] >= 0) & training
        view_now = spec["q"] if view == "independent" else swarm
        if learn.any():
            qrts_update(spec["q"], view_now, spec["pending"][learn], spec["action"][learn], r[learn], states[learn],
                        lr.alpha, lr.gamma, lr.beta, agents=np.flatnonzero(learn))
        spec["pending"][~holding] = -1
        spec["rewards"] = np.where(holding, spec["rewards"], r)
        for k in np.flatnonzero(deciding):
            u = draws[k].random(2)
            q = qrts_blend(spec["q"][k, states[k]], view_now[states[k]] if view_now.ndim == 2 else view_now[k, states[k]], lr.beta)
            best = np.flatnonzero(q == q.max()) if u[0] >= (lr.epsilon if training else lr.eval_epsilon) else np.arange(3)
            chosen = best[min(int(u[1] * len(best)), len(best) - 1)]
            if not np.isfinite(d[t, k]).any():
                chosen = (spec["actions"][k] + 1 + min(int(u[1] * 2), 1)) % 3
            spec["actions"][k], spec["pending"][k], spec["action"][k], hold[k] = chosen, states[k], chosen, lr.step_delay
        spec["hold"] = hold
        for learners in loops:
            own = learners.q_local if view == "independent" else swarm
            changed = learners.observe(d[t], inside[t], nearby[t], own, training)
            assert np.array_equal(changed, np.where(learn, changed, -1)) and np.array_equal(changed >= 0, learn)
            assert np.array_equal(learners.states, states) and learners.rewards.tobytes() == spec["rewards"].tobytes()
            assert np.array_equal(learners.decide(own, training), spec["actions"])
            assert learners.q_local.tobytes() == spec["q"].tobytes(), t
    assert np.count_nonzero(spec["q"]) > 100


@pytest.mark.parametrize("whole_table", [False, True])
def test_member_tables_grow_past_their_capacity(whole_table):
    """Members past the starting capacity join through set_rows / set_table (issue 22: index 8 out of bounds)."""
    rng = np.random.default_rng(3)
    n = 4 * MEMBER_CAPACITY + 1
    given_tables = rng.normal(size=(n, N_STATES, N_ACTIONS))
    swarm = MemberTables()
    for i in range(n):
        if whole_table:
            swarm.set_table(f"a{i}", given_tables[i])
        else:
            swarm.set_rows(f"a{i}", np.arange(N_STATES), given_tables[i])
    swarm.refresh()
    assert swarm.ids == [f"a{i}" for i in range(n)]
    np.testing.assert_array_equal(swarm.members(), given_tables)
    np.testing.assert_array_equal(swarm.view, swarm_aggregate(given_tables))
