"""Our vectorised controllers and transformations give rps's numbers (to 1e-12) on random inputs."""

import numpy as np
import pytest
from rps.utilities import controllers as rps_controllers
from rps.utilities import transformations as rps_transformations

from qrts_swarm.core import controllers as ours

N = 37


@pytest.fixture
def rng():
    return np.random.default_rng(2024)


def random_poses(rng, n=N):
    return np.vstack((rng.uniform(-1.6, 1.6, n), rng.uniform(-1.0, 1.0, n), rng.uniform(-np.pi, np.pi, n)))


def assert_same_and_inputs_kept(ours_fn, rps_fn, *inputs):
    kept = [a.copy() for a in inputs]
    expected = rps_fn(*[a.copy() for a in inputs])
    got = ours_fn(*inputs)
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
    for a, b in zip(inputs, kept):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("kwargs", [{}, dict(x_velocity_gain=2.0, y_velocity_gain=0.5, velocity_magnitude_limit=0.1)])
def test_si_position_controller(rng, kwargs):
    xi = rng.uniform(-1, 1, (2, N))
    goals = xi + rng.normal(0, 0.2, (2, N))  # some within the clip, some beyond
    assert_same_and_inputs_kept(ours.create_si_position_controller(**kwargs),
                                rps_controllers.create_si_position_controller(**kwargs), xi, goals)


@pytest.mark.parametrize("kwargs", [{}, dict(linear_velocity_gain=0.7, angular_velocity_limit=2.0)])
def test_si_to_uni_dynamics(rng, kwargs):
    dxi = rng.normal(0, 0.15, (2, N))
    assert_same_and_inputs_kept(ours.create_si_to_uni_dynamics(**kwargs),
                                rps_transformations.create_si_to_uni_dynamics(**kwargs), dxi, random_poses(rng))


@pytest.mark.parametrize("kwargs", [{}, dict(projection_distance=0.08, angular_velocity_limit=1.5)])
def test_si_to_uni_mapping(rng, kwargs):
    ours_dyn, ours_states = ours.create_si_to_uni_mapping(**kwargs)
    rps_dyn, rps_states = rps_transformations.create_si_to_uni_mapping(**kwargs)
    poses = random_poses(rng)
    dxi = rng.normal(0, 0.2, (2, N))  # large enough that some |w| hit the clip
    assert_same_and_inputs_kept(ours_dyn, rps_dyn, dxi, poses)
    assert_same_and_inputs_kept(ours_states, rps_states, poses)


def test_si_to_uni_mapping_clips_angular_velocity(rng):
    si_to_uni, _ = ours.create_si_to_uni_mapping()
    dxu = si_to_uni(rng.normal(0, 0.2, (2, N)), random_poses(rng))
    assert np.any(np.abs(dxu[1]) == np.pi) and np.all(np.abs(dxu[1]) <= np.pi)


@pytest.mark.parametrize("projection_distance", [0.05, 0.1])
def test_uni_to_si_dynamics(rng, projection_distance):
    dxu = np.vstack((rng.uniform(-0.2, 0.2, N), rng.uniform(-3, 3, N)))
    assert_same_and_inputs_kept(ours.create_uni_to_si_dynamics(projection_distance),
                                rps_transformations.create_uni_to_si_dynamics(projection_distance), dxu,
                                random_poses(rng))


def test_uni_to_si_and_back_is_the_identity(rng):
    # below the angular clip the two maps of the near-identity diffeomorphism invert each other
    si_to_uni, _ = ours.create_si_to_uni_mapping()
    uni_to_si = ours.create_uni_to_si_dynamics()
    poses = random_poses(rng)
    dxu = np.vstack((rng.uniform(-0.2, 0.2, N), rng.uniform(-3, 3, N)))
    np.testing.assert_allclose(si_to_uni(uni_to_si(dxu, poses), poses), dxu, atol=1e-12)


@pytest.mark.parametrize("kwargs", [{}, dict(linear_velocity_gain=0.5, angular_velocity_gain=1.5)])
def test_clf_unicycle_position_controller(rng, kwargs):
    poses = random_poses(rng)
    goals = rng.uniform(-1, 1, (2, N))
    assert_same_and_inputs_kept(ours.create_clf_unicycle_position_controller(**kwargs),
                                rps_controllers.create_clf_unicycle_position_controller(**kwargs), poses, goals)


def test_limit_magnitude_scales_only_long_columns(rng):
    vectors = rng.normal(0, 0.2, (2, N))
    limited = ours.limit_magnitude(vectors, 0.15)
    norms = np.linalg.norm(vectors, axis=0)
    long = norms > 0.15
    assert np.any(long) and np.any(~long)
    np.testing.assert_allclose(np.linalg.norm(limited[:, long], axis=0), 0.15, atol=1e-15)
    assert np.array_equal(limited[:, ~long], vectors[:, ~long])
    np.testing.assert_allclose(limited[:, long] * norms[long] / 0.15, vectors[:, long], atol=1e-15)


def test_bad_factory_arguments_raise():
    with pytest.raises(ValueError):
        ours.create_si_position_controller(x_velocity_gain=0)
    with pytest.raises(ValueError):
        ours.create_si_to_uni_mapping(projection_distance=0)
