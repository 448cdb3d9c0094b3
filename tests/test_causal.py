"""The filter re-anchored on a causal batch solve (slamcore.causal, EkfSlam.reanchor): what the
filter takes, that the solve sees the filter's own inputs (on a nearly linear run it hands the
filter back its own estimate), and that on a seeded lost robot it leaves a better map."""

import math

import numpy as np
import pytest

from slamcore import EkfSlam, FilterConfig, Observation, observe
from slamcore.causal import CausalSolve
from slamcore.consistency import lost_robot_run
from slamcore.simulation import simulated_run
from zslam.evaluate import map_score


def _filter_with_landmarks(turn_bias_std=None):
    cfg = FilterConfig(v_std=0.05, omega_std=0.02, range_std=0.1, bearing_std=0.02, turn_bias_std=turn_bias_std)
    ekf = EkfSlam(cfg)
    marks = {7: (2.0, 1.0), 3: (1.0, -2.0), 9: (-1.5, 2.5)}
    for _ in range(3):
        ekf.predict(0.5, 0.1, 0.1)
        ekf.update([Observation(*observe(ekf.pose, m).tolist(), lid) for lid, m in marks.items()])
    return ekf


def test_reanchor_takes_the_pose_the_map_and_their_joint_covariance():
    """The pose, the given landmarks (in any order) and their joint covariance become the
    filter's; a landmark not given and the turn-rate bias keep their mean and variance,
    uncorrelated; the next predict starts from there."""
    ekf = _filter_with_landmarks(turn_bias_std=0.01)
    bias, bias_var, kept_mean, kept_cov = ekf.turn_bias, ekf.cov[3, 3], *ekf.landmark(9)
    rng = np.random.default_rng(0)
    ids = [3, 7]  # not the slot order
    a = rng.normal(size=(7, 7))
    joint = a @ a.T + 7 * np.eye(7)
    pose, lms = np.array([0.4, -0.2, 0.3]), np.array([[1.1, -2.1], [2.05, 0.9]])
    ekf.reanchor(pose, ids, lms, joint)
    np.testing.assert_allclose(ekf.pose, pose)
    np.testing.assert_allclose(ekf.pose_cov, joint[:3, :3])
    rows = {lid: ekf.landmark_ids.index(lid) for lid in ids}
    cov = ekf.cov
    for j, lid in enumerate(ids):
        mean, lm_cov = ekf.landmark(lid)
        np.testing.assert_allclose(mean, lms[j])
        np.testing.assert_allclose(lm_cov, joint[3 + 2 * j:5 + 2 * j, 3 + 2 * j:5 + 2 * j])
        s = 4 + 2 * rows[lid]  # after the 4-state robot block
        np.testing.assert_allclose(cov[:3, s:s + 2], joint[:3, 3 + 2 * j:5 + 2 * j])
    s3, s7 = 4 + 2 * rows[3], 4 + 2 * rows[7]
    np.testing.assert_allclose(cov[s3:s3 + 2, s7:s7 + 2], joint[3:5, 5:7])
    assert ekf.turn_bias == bias and cov[3, 3] == bias_var
    assert not cov[3, :3].any() and not cov[3, 4:].any()
    s9 = 4 + 2 * ekf.landmark_ids.index(9)
    np.testing.assert_allclose(ekf.landmark(9)[0], kept_mean)
    np.testing.assert_allclose(np.diag(ekf.landmark(9)[1]), np.diag(kept_cov))
    assert not np.delete(cov[s9:s9 + 2], [s9, s9 + 1], axis=1).any()
    ekf.predict(1.0, 0.0, 0.1)
    assert ekf.pose[0] == pytest.approx(0.4 + 0.1 * math.cos(0.3))


@pytest.mark.parametrize("bad", ["pose", "size", "nan"])
def test_reanchor_refuses_what_is_not_a_finite_pose_map_and_covariance(bad):
    ekf = _filter_with_landmarks()
    mean, cov = ekf.pose.copy(), ekf.cov
    pose, lms, joint = np.zeros(3), np.zeros((2, 2)), np.eye(7)
    if bad == "pose":
        pose = np.zeros(2)
    elif bad == "size":
        joint = np.eye(6)
    else:
        joint[4, 4] = math.nan
    with pytest.raises(ValueError):
        ekf.reanchor(pose, [3, 7], lms, joint)
    np.testing.assert_array_equal(ekf.pose, mean)
    np.testing.assert_array_equal(ekf.cov, cov)


def _fed_run(seed: int, steps: int, v_std=0.05, w_std=0.02, r_std=0.1, b_std=0.02, pose_noise_std=None):
    """A seeded run fed to a filter and a causal solve side by side, node by node (what the
    estimator does): the filter, the solve, and a function that feeds the next ``k`` steps."""
    controls, rows, _, _ = simulated_run(np.random.default_rng(seed), steps, 0.1, v_std, w_std, r_std, b_std)
    cfg = FilterConfig(v_std=v_std, omega_std=w_std, range_std=r_std, bearing_std=b_std,
                       pose_noise_std=pose_noise_std)
    ekf = EkfSlam(cfg)
    solve = CausalSolve((0.0, 0.0, 0.0), cfg.initial_pose_std, pose_noise_std, cfg.gate_prob)
    by_node, done = {}, [0]
    for node, lid, r, b in rows:
        by_node.setdefault(node, []).append(Observation(r, b, int(lid)))

    def feed(k: int) -> None:
        for i in range(done[0], done[0] + k):
            ekf.predict(controls.v[i], controls.omega[i], controls.dt[i])
            solve.odometry(controls.v[i], controls.omega[i], controls.dt[i], v_std, w_std, ekf.pose)
            if i + 1 in by_node:
                res = ekf.update(by_node[i + 1])
                solve.scan(by_node[i + 1], r_std ** 2, b_std ** 2, res.accepted + res.new_landmarks)
        done[0] += k

    return ekf, solve, feed


def test_a_nearly_linear_run_is_handed_back_its_own_estimate():
    """The solve is fed the filter's own controls, sightings and noise, node by node: on a nearly
    linear problem its answer is the filter's posterior, so re-anchoring changes the pose and
    the map by a few hundredths of a sigma and the covariance by under 1%."""
    ekf, solve, feed = _fed_run(5, 120, 1e-3, 1e-3, 1e-3, 1e-4, pose_noise_std=(2e-3, 2e-3, 1e-3))
    feed(120)
    before_pose, before_cov = ekf.pose.copy(), ekf.cov
    before = {lid: ekf.landmark(lid) for lid in ekf.landmark_ids}
    res = solve.solve_into(ekf)
    assert res is not None and res.converged and not res.outliers.any()

    def apart(a, b, cov):
        d = a - b
        return math.sqrt(d @ np.linalg.solve(cov, d))

    assert apart(ekf.pose, before_pose, before_cov[:3, :3]) < 0.02
    for lid, (mean, cov) in before.items():
        assert apart(ekf.landmark(lid)[0], mean, cov) < 0.02
    np.testing.assert_allclose(ekf.cov, before_cov, rtol=0.01, atol=1e-3 * np.abs(before_cov).max())


def test_each_solve_starts_from_the_last_one():
    """A solve starts from the previous solve's poses (the filter's only for the steps since):
    solved again at once, it takes fewer iterations to the same answer (from the filter's poses it
    would take as many as the first); solved after more steps, it ends where a solve from the
    filter's poses does."""
    ekf, solve, feed = _fed_run(3, 400)
    feed(300)
    first = solve.solve_into(ekf)
    again = solve.solve_into(ekf)
    assert first.converged and again.converged
    assert again.iterations < first.iterations
    np.testing.assert_allclose(again.poses, first.poses, atol=1e-6)
    np.testing.assert_allclose(again.landmarks, first.landmarks, atol=1e-6)
    feed(100)
    later = solve.solve_into(ekf)
    cold_ekf, cold, cold_feed = _fed_run(3, 400)
    cold_feed(400)
    reference = cold.solve_into(cold_ekf)  # one solve from the filter's own poses
    assert later.converged and reference.converged
    np.testing.assert_allclose(later.landmarks, reference.landmarks, atol=1e-4)
    np.testing.assert_allclose(later.poses[-1], reference.poses[-1], atol=1e-4)


def _lost_robot(seed: int, reanchor: bool) -> float:
    """A seeded slipping ring whose odometry under-reports its turns by 30% from step 600, through
    the estimator's map upkeep, re-anchored on the causal solve after each repair or not: the
    final map's aligned RMSE."""
    cfg = FilterConfig(v_std=0.05, omega_std=0.02, range_std=0.1, bearing_std=0.02, first_estimate_jacobians=True)
    out = lost_robot_run(seed, cfg, 3, 40, reanchor=reanchor, slip=0.0, turn_scale=0.7, steps=1100)
    return map_score(dict(enumerate(map(tuple, out["map"].tolist()))),
                     dict(enumerate(map(tuple, out["true_map"].tolist()))))["map_aligned_rmse_m"]


def test_a_lost_robot_re_anchored_after_each_repair_ends_with_a_better_map():
    """Seeded lost robots (not the benchmark's seeds): re-anchored on the causal solve after each
    re-map or fix, the final maps are better than the filter's alone in the median, and none is
    much worse."""
    plain = np.array([_lost_robot(seed, False) for seed in range(40, 46)])
    anchored = np.array([_lost_robot(seed, True) for seed in range(40, 46)])
    assert np.median(anchored) < np.median(plain), (plain, anchored)
    assert np.all(anchored <= plain + 0.05), (plain, anchored)
