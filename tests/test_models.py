"""Motion and measurement models: the seed's worked problem, Jacobians, limits and wrapping."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slamcore import inverse_observation, motion, motion_jacobians, observe, observe_jacobians
from slamcore.angles import wrap_angle, wrap_angles
from tests import seed_reference as seed


def numeric_jacobian(f, x, eps=1e-6, angle_rows=()):
    x = np.asarray(x, dtype=float)
    cols = []
    for j in range(x.size):
        d = np.zeros_like(x)
        d[j] = eps
        diff = np.asarray(f(x + d)) - np.asarray(f(x - d))
        for r in angle_rows:
            diff[r] = wrap_angle(diff[r])
        cols.append(diff / (2 * eps))
    return np.stack(cols, axis=1)


def test_wrap_angle_is_half_open_minus_pi_to_pi():
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(0.0) == 0.0
    a = np.random.default_rng(1).uniform(-50, 50, 1000)
    w = wrap_angles(a)
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))
    assert all(wrap_angle(x) == y for x, y in zip(a, w))


def test_seed_problem_5_predicted_measurement_and_jacobian():
    pose = [1.0, 2.0, math.pi / 6]
    lm = [4.0, 3.0]
    z = observe(pose, lm)
    assert z[0] == pytest.approx(math.sqrt(10.0), abs=1e-15)
    assert z[1] == pytest.approx(math.atan2(1.0, 3.0) - math.pi / 6, abs=1e-15)
    hx, hm = observe_jacobians(pose, lm)
    r = math.sqrt(10.0)
    expected = np.array([[-3 / r, -1 / r, 0.0], [1 / 10, -3 / 10, -1.0]])
    np.testing.assert_allclose(hx, expected, atol=1e-15)
    np.testing.assert_allclose(hm, -expected[:, :2], atol=1e-15)


def test_motion_matches_seed_exact_arc_and_straight_line():
    rng = np.random.default_rng(2)
    for _ in range(200):
        pose = rng.uniform([-10, -10, -math.pi], [10, 10, math.pi])
        v, dt = rng.uniform(-2, 2), rng.uniform(0.01, 1.0)
        w = rng.choice([0.0, rng.uniform(-2, 2)])
        np.testing.assert_allclose(motion(pose, v, w, dt), seed.motion_model(pose, [v, w, dt]), atol=1e-12)
        np.testing.assert_allclose(
            motion_jacobians(pose, v, w, dt)[0], seed.jacobian_motion_wrt_state(pose, [v, w, dt]), atol=1e-12
        )


def test_motion_is_continuous_through_omega_zero():
    pose = [1.0, -2.0, 0.7]
    straight = motion(pose, 1.3, 0.0, 0.5)
    for w in [1e-14, 1e-12, 1e-11, 1e-9, -1e-12, -1e-9]:
        np.testing.assert_allclose(motion(pose, 1.3, w, 0.5), straight, atol=2 * abs(w) + 1e-15)
        np.testing.assert_allclose(motion_jacobians(pose, 1.3, w, 0.5)[1], motion_jacobians(pose, 1.3, 0.0, 0.5)[1],
                                   atol=1e-8)
    # the seed's closed form loses digits just above its 1e-12 switch; ours does not
    assert np.abs(motion(pose, 1.3, 2e-12, 0.5) - straight).max() < 1e-11


@pytest.mark.parametrize("w_scale", [0.0, 1e-7, 1e-3, 1.0, 3.0])
def test_motion_jacobians_match_central_differences(w_scale):
    rng = np.random.default_rng(3)
    for _ in range(50):
        pose = rng.uniform([-5, -5, -math.pi], [5, 5, math.pi])
        v, w, dt = rng.uniform(-2, 2), w_scale * rng.uniform(-1, 1), rng.uniform(0.05, 1.0)
        fx, fu = motion_jacobians(pose, v, w, dt)
        nfx = numeric_jacobian(lambda p: motion(p, v, w, dt), pose, angle_rows=(2,))
        nfu = numeric_jacobian(lambda u: motion(pose, u[0], u[1], dt), [v, w], angle_rows=(2,))
        np.testing.assert_allclose(fx, nfx, atol=1e-7)
        np.testing.assert_allclose(fu, nfu, atol=1e-7)


def test_observation_jacobians_match_central_differences():
    rng = np.random.default_rng(4)
    for _ in range(200):
        pose = rng.uniform([-5, -5, -math.pi], [5, 5, math.pi])
        lm = pose[:2] + rng.uniform(0.5, 8) * np.array([math.cos(a := rng.uniform(-3, 3)), math.sin(a)])
        hx, hm = observe_jacobians(pose, lm)
        np.testing.assert_allclose(hx, numeric_jacobian(lambda p: observe(p, lm), pose, angle_rows=(1,)), atol=1e-7)
        np.testing.assert_allclose(hm, numeric_jacobian(lambda m: observe(pose, m), lm, angle_rows=(1,)), atol=1e-7)


def test_inverse_observation_inverts_and_its_jacobians_match():
    rng = np.random.default_rng(5)
    for _ in range(200):
        pose = rng.uniform([-5, -5, -math.pi], [5, 5, math.pi])
        z = np.array([rng.uniform(0.5, 10), rng.uniform(-math.pi, math.pi)])
        m, gx, gz = inverse_observation(pose, z)
        zz = observe(pose, m)
        assert zz[0] == pytest.approx(z[0], abs=1e-9)
        assert wrap_angle(zz[1] - z[1]) == pytest.approx(0.0, abs=1e-9)
        np.testing.assert_allclose(gx, numeric_jacobian(lambda p: inverse_observation(p, z)[0], pose), atol=1e-6)
        np.testing.assert_allclose(gz, numeric_jacobian(lambda q: inverse_observation(pose, q)[0], z), atol=1e-6)


@settings(max_examples=500, deadline=None)
@given(st.floats(-1e6, 1e6, allow_nan=False))
def test_wrapping_any_angle_lands_in_range_a_whole_number_of_turns_away(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    turns = (a - w) / (2 * math.pi)
    assert abs(turns - round(turns)) < 1e-9 * max(1.0, abs(a))
    if -math.pi < a <= math.pi:
        assert w == a  # in-range angles are left exact
    assert wrap_angles(np.full(20, a))[0] == w == wrap_angles(np.array([a]))[0]  # both array paths agree


def _all_pairs_placement(rng, count, area, min_separation, max_tries=100_000):
    """The rule random_landmarks keeps, checked against every point placed so far."""
    points, tries = [], 0
    while len(points) < count:
        tries += 1
        if tries > max_tries:
            return None
        p = (float(rng.uniform(area[0], area[2])), float(rng.uniform(area[1], area[3])))
        if all(math.hypot(p[0] - q[0], p[1] - q[1]) >= min_separation for q in points):
            points.append(p)
    return np.array(points).reshape(count, 2)


@pytest.mark.parametrize("seed", range(12))
def test_landmark_placement_checks_only_nearby_cells_and_draws_the_same_world_as_all_pairs(seed):
    from slamcore.simulation import random_landmarks

    pick = np.random.default_rng(100 + seed)
    count, sep = int(pick.integers(1, 400)), float(pick.choice([0.0, 0.07, 0.5, 1.0, 1.9]))
    area = (-10.0, -5.0, 10.0, 15.0)
    expected = _all_pairs_placement(np.random.default_rng(seed), count, area, sep, max_tries=3000)
    try:
        got = random_landmarks(np.random.default_rng(seed), count, area, sep, max_tries=3000)
    except ValueError:
        got = None
    assert (got is None) == (expected is None)
    if got is not None:
        np.testing.assert_array_equal(got, expected)


def test_the_largest_random_world_a_scenario_allows_is_placed():
    """100,000 landmarks took the all-pairs check hours (a launch that never started); a
    separation of 1e-300 in an area 1e300 from the origin would overflow a grid of that size."""
    from scipy.spatial import cKDTree

    from schemas.scenario import MAX_RANDOM_LANDMARKS
    from slamcore.simulation import random_landmarks

    pts = random_landmarks(np.random.default_rng(0), MAX_RANDOM_LANDMARKS, (0.0, 0.0, 1000.0, 1000.0), 0.0)
    assert pts.shape == (MAX_RANDOM_LANDMARKS, 2)
    spaced = random_landmarks(np.random.default_rng(1), 20_000, (0.0, 0.0, 1000.0, 1000.0), 1.0)
    dist, _ = cKDTree(spaced).query(spaced, k=2)
    assert dist[:, 1].min() >= 1.0  # each point's nearest other point
    assert random_landmarks(np.random.default_rng(2), 5, (1e300, 0.0, 1.0000001e300, 1.0), 1e-300).shape == (5, 2)
