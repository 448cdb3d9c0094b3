"""The odometry's turn-rate bias as a filter state (FilterConfig.turn_bias_std): the engine
against a dense augmented EKF whose Jacobians are all numerical, seeded Monte-Carlo runs of a
robot that turns faster than its odometry says, and the estimator's outputs with the state."""

import math

import msgspec
import numpy as np
import pytest

from nodes.estimator import filter_config
from nodes.inprocess import generate_inputs, run_estimator
from schemas import Keys, MapEstimate, PoseEstimate, decode
from schemas.scenario import Estimator, parse_scenario
from slamcore import EkfSlam, FilterConfig, Observation, motion, observe
from slamcore.angles import wrap_angle
from slamcore.consistency import chi2_bounds, nees, pose_error
from slamcore.models import inverse_observation
from slamcore.simulation import Command, RobotSim, SensorModel, ring_world, simulate_scan
from tests.helpers import SMALL_SCENARIO

KEYS = Keys("tb")


def numeric_jacobian(f, x, eps=1e-6):
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        hi, lo = np.asarray(f(x + d)), np.asarray(f(x - d))
        diff = hi - lo
        cols.append(diff / (2 * eps))
    return np.stack(cols, axis=1)


class DenseBiasEkf:
    """The textbook dense EKF over ``[x, y, theta, b, m1x, m1y, ...]`` (robot turning at omega +
    b), every Jacobian by central differences: no code shared with the engine's linearisation."""

    def __init__(self, mean, cov, cfg: FilterConfig):
        self.x, self.P, self.cfg = np.array(mean, dtype=float), np.array(cov, dtype=float), cfg
        self.slots: dict[int, int] = {}

    def predict(self, v, w, dt):
        c = self.cfg

        def robot_after(r):
            return np.r_[motion(r[:3], v, w + r[3], dt), r[3]]

        r = self.x[:4].copy()
        F = np.eye(len(self.x))
        F[:4, :4] = numeric_jacobian(robot_after, r)
        Fu = numeric_jacobian(lambda u: motion(r[:3], u[0], u[1] + r[3], dt), [v, w])
        Q = np.zeros_like(self.P)
        Q[:3, :3] = Fu @ np.diag([c.v_std ** 2, c.omega_std ** 2]) @ Fu.T
        Q[3, 3] = c.turn_bias_walk ** 2 * dt
        self.x[:4] = robot_after(r)
        self.P = F @ self.P @ F.T + Q

    def update(self, obs):
        slots = [self.slots[o.landmark_id] for o in obs]

        def h(x):
            return np.concatenate([observe(x[:3], x[s:s + 2]) for s in slots])

        H = numeric_jacobian(h, self.x)
        nu = np.array([v for o in obs for v in (o.range, o.bearing)]) - h(self.x)
        nu[1::2] = [wrap_angle(b) for b in nu[1::2]]
        S = H @ self.P @ H.T + np.diag([self.cfg.range_std ** 2, self.cfg.bearing_std ** 2] * len(obs))
        K = self.P @ H.T @ np.linalg.inv(S)
        self.x = self.x + K @ nu
        self.x[2] = wrap_angle(self.x[2])
        self.P = self.P - K @ S @ K.T

    def add(self, ob):
        z = (ob.range, ob.bearing)
        m, _, _ = inverse_observation(self.x[:3], z)
        G = numeric_jacobian(lambda p: inverse_observation(p, z)[0], self.x[:3])
        Gz = numeric_jacobian(lambda zz: inverse_observation(self.x[:3], zz)[0], z)
        cross = G @ self.P[:3, :]
        block = G @ self.P[:3, :3] @ G.T + Gz @ np.diag([self.cfg.range_std ** 2, self.cfg.bearing_std ** 2]) @ Gz.T
        n = len(self.x)
        P = np.zeros((n + 2, n + 2))
        P[:n, :n], P[n:, :n], P[:n, n:], P[n:, n:] = self.P, cross, cross.T, block
        self.x, self.P = np.r_[self.x, m], P
        self.slots[ob.landmark_id] = n


def test_the_turn_bias_filter_equals_a_dense_augmented_ekf_with_numerical_jacobians():
    """Predicts in runs (the engine defers the robot-landmark block through them), updates of
    several landmarks, and a landmark mapped midway: mean and covariance equal the dense EKF's."""
    cfg = FilterConfig(v_std=0.05, omega_std=0.03, range_std=0.1, bearing_std=0.02, gate_prob=None,
                       turn_bias_std=0.05, turn_bias_walk=0.01)
    rng = np.random.default_rng(4)
    landmarks = np.array([[3.0, 1.0], [5.0, -2.0], [1.0, 4.0], [-2.0, 3.0], [6.0, 3.0]])
    mean = np.r_[0.1, -0.2, 0.3, 0.02, (landmarks[:4] + rng.normal(0, 0.2, (4, 2))).ravel()]
    A = rng.normal(0, 0.05, (12, 12))
    cov = A @ A.T + np.diag(np.r_[1e-2, 1e-2, 1e-3, 0.05 ** 2, np.full(8, 0.04)])
    ekf = EkfSlam.from_prior(cfg, mean, cov, [10, 11, 12, 13])
    dense = DenseBiasEkf(mean, cov, cfg)
    dense.slots = {10: 4, 11: 6, 12: 8, 13: 10}
    truth = np.array([0.0, 0.0, 0.3])
    for k in range(12):
        for _ in range(3):
            v, w = 0.8 + 0.1 * k, 0.3 - 0.05 * k
            ekf.predict(v, w, 0.1)
            dense.predict(v, w, 0.1)
            truth = motion(truth, v, w + 0.02, 0.1)
        ids = [10, 11, 12, 13] + ([14] if k >= 6 else [])
        obs = [Observation(*(observe(truth, landmarks[i - 10]) + rng.normal(0, [0.1, 0.02])), i) for i in ids]
        if k == 6:  # the new landmark: the engine maps it, the dense filter too
            ekf.update(obs)
            dense.update(obs[:4])
            dense.add(obs[4])
        else:
            ekf.update(obs)
            dense.update(obs)
        np.testing.assert_allclose(ekf.mean, dense.x, rtol=0, atol=1e-8)
        np.testing.assert_allclose(ekf.cov, dense.P, rtol=0, atol=1e-8)
    assert ekf.turn_bias == ekf.mean[3] and ekf.landmark_ids == [10, 11, 12, 13, 14]
    np.testing.assert_array_equal(ekf.landmark_means, ekf.mean[4:].reshape(-1, 2))
    slam_mean, slam_cov = ekf.slam_state()
    keep = [0, 1, 2, *range(4, ekf.n)]
    np.testing.assert_array_equal(slam_mean, ekf.mean[keep])
    np.testing.assert_array_equal(slam_cov, ekf.cov[np.ix_(keep, keep)])


def test_without_the_state_the_filter_is_the_one_it_was():
    """``turn_bias_std`` unset: no extra state, the same numbers as a filter that never knew of it."""
    cfg = FilterConfig(v_std=0.05, omega_std=0.03, gate_prob=None, first_estimate_jacobians=True)
    a, b = EkfSlam(cfg), EkfSlam(FilterConfig(**{**cfg.__dict__, "turn_bias_walk": 0.3}))
    for ekf in (a, b):
        for k in range(20):
            ekf.predict(1.0, 0.2, 0.1)
            ekf.update([Observation(3.0 - 0.05 * k, 0.4, 1), Observation(2.0, -0.5 + 0.01 * k, 2)])
    assert a.n == 7 and a.turn_bias == 0.0
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.cov, b.cov)


@pytest.mark.parametrize("std, walk", [(0.0, 0.0), (-0.1, 0.0), (math.nan, 0.0), (0.05, -1.0)])
def test_a_bad_turn_bias_setting_is_refused(std, walk):
    with pytest.raises(ValueError, match="turn_bias"):
        EkfSlam(FilterConfig(turn_bias_std=std, turn_bias_walk=walk))
    with pytest.raises(ValueError, match="turn_bias"):
        parse_scenario(SMALL_SCENARIO + f"[estimator]\nturn_bias_std = {std}\nturn_bias_walk = {walk}\n")


@pytest.mark.parametrize("setting", ["turn_bias_std = 0.02", "max_spread_to_range = 1.0"])
def test_fastslam2_runs_without_the_ekf_only_settings_and_says_so(caplog, setting):
    """A log imported with the turn-rate bias state (MRCLAM), or a scenario that leaves sightings
    from within a landmark's spread unfused, replays with ``--method fastslam2`` too: the
    particles run as they would without the setting, and the estimator says it is not used."""
    fastslam = SMALL_SCENARIO + '[estimator]\nmethod = "fastslam2"\nparticles = 20\n'
    with_it, without = parse_scenario(fastslam + setting + "\n"), parse_scenario(fastslam)
    inputs = generate_inputs(without, KEYS)
    with caplog.at_level("INFO"):
        _, out = run_estimator(with_it, KEYS, inputs)
    assert f"{setting.split()[0]} is not used by fastslam2" in caplog.text
    assert out == run_estimator(without, KEYS, inputs)[1]


def _bias_runs(bias: float, runs: int, steps: int):
    """Seeded ring runs (every 4th landmark on the path) whose robot turns ``bias`` rad/s faster
    than its odometry reports, through the default estimator's filter without and with the state:
    per filter the pose NEES per step and run, and the final bias estimates with their variances."""
    noise = Estimator(v_std=0.05, omega_std=0.02, range_std=0.1, bearing_std=0.02, gate_prob=None)
    configs = {"without": filter_config(noise),
               "with": filter_config(msgspec.structs.replace(noise, turn_bias_std=0.05))}
    out = {name: np.empty((runs, steps)) for name in configs}
    estimates = []
    for seed in range(runs):
        rng = np.random.default_rng(100 + seed)
        lms = ring_world(rng)
        robot = RobotSim((0.0, -5.0, 0.0), [Command(1e9, 1.0, 0.2)], False, 0.05, 0.02, rng)
        sensor = SensorModel(max_range=6.0, fov=math.pi, range_std=0.1, bearing_std=0.02)
        filters = {name: EkfSlam(cfg, (0.0, -5.0, 0.0)) for name, cfg in configs.items()}
        for k in range(steps):
            v, w = robot.step(k * 0.1, 0.1)
            obs = [Observation(r, b, lid) for r, b, lid, _ in simulate_scan(sensor, robot.pose, lms, range(20), rng)]
            for name, f in filters.items():
                f.predict(v, w - bias, 0.1)
                f.update(obs)
                out[name][seed, k] = nees(pose_error(f.pose, robot.pose), f.pose_cov)
        estimates.append((filters["with"].turn_bias, filters["with"].cov[3, 3]))
    return out, np.array(estimates)


@pytest.mark.slow
def test_a_robot_that_turns_faster_than_its_odometry_says_is_consistent_with_the_bias_state():
    """8 seeded runs, 0.03 rad/s of turn the odometry does not report: the default filter
    without the state is overconfident (pose NEES far above the band); with it, the run-mean
    pose NEES stays in the 95% band of the mean, as much of the time as the filter's own on
    runs without a bias (85-90% of steps on these seeds, measured over 20 runs); the bias is
    found to within 0.005 rad/s, inside its own uncertainty (on these runs it is a little
    conservative: its NEES averages 0.2)."""
    runs, steps, bias = 8, 1500, 0.03
    nees_of, est = _bias_runs(bias, runs, steps)
    lo, hi = chi2_bounds(3, runs)
    without, with_state = nees_of["without"].mean(axis=0), nees_of["with"].mean(axis=0)
    assert without.mean() > 3 * hi, without.mean()
    assert lo <= with_state.mean() <= hi, with_state.mean()
    assert np.mean((with_state >= lo) & (with_state <= hi)) >= 0.8
    _, bhi = chi2_bounds(1, runs)
    assert np.mean((est[:, 0] - bias) ** 2 / est[:, 1]) <= bhi
    assert np.all(np.abs(est[:, 0] - bias) < 0.005)


@pytest.mark.parametrize("association", ["known", "nn", "jcbb"])
def test_the_estimator_publishes_pose_and_map_and_answers_state_queries_without_the_bias(association):
    """The outputs keep their layout: the pose, the map, and the ``[x, y, theta, m...]`` state of
    ``estimate/state``, with known ids or associated ones; a replay with the state is deterministic."""
    scenario = parse_scenario(SMALL_SCENARIO + f'[estimator]\nturn_bias_std = 0.02\nassociation = "{association}"\n')
    scenario.sensor.unknown_ids = association != "known"
    inputs = generate_inputs(scenario, KEYS)
    logic, out = run_estimator(scenario, KEYS, inputs)
    _, again = run_estimator(scenario, KEYS, inputs)
    assert out == again
    assert logic.ekf.n == 4 + 2 * len(logic.ekf.landmark_ids)
    snap = logic.snapshot()
    n = len(snap.landmark_ids)
    assert n > 0 and len(snap.mean) == 3 + 2 * n and len(snap.covariance) == (3 + 2 * n) ** 2
    mean, cov = logic.ekf.slam_state()
    np.testing.assert_array_equal(snap.mean, mean)
    final = [decode(MapEstimate, d) for k, d in out if k == KEYS.estimate_map][-1]
    np.testing.assert_array_equal([[lm.x, lm.y] for lm in final.landmarks], logic.ekf.landmark_means)
    pose = [decode(PoseEstimate, d) for k, d in out if k == KEYS.estimate_pose][-1]
    assert [pose.x, pose.y, pose.theta] == logic.ekf.pose.tolist()
