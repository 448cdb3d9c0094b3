"""EKF-SLAM engine: agreement with the seed, stacked updates, symmetry, gauge and consistency."""

import copy
import math
import tracemalloc

import numpy as np
import pytest

from nodes.estimator import filter_config
from schemas.scenario import Estimator
from slamcore import EkfSlam, FilterConfig, Observation, motion, observe
from slamcore.angles import wrap_angle
from slamcore.consistency import WORLDS, chi2_bounds, chi2_quantile, nees, pose_error
from slamcore.ekf import _constrain_observability, _Workspace
from tests import seed_reference as seed
from tests.helpers import consistency_runs

SEED_Q_POSE = np.diag([0.02**2, 0.02**2, np.deg2rad(1.0) ** 2])
SEED_R = np.diag([0.10**2, np.deg2rad(2.0) ** 2])
SEED_CONFIG = FilterConfig(
    v_std=0.0,
    omega_std=0.0,
    pose_noise_std=(0.02, 0.02, float(np.deg2rad(1.0))),
    range_std=0.10,
    bearing_std=float(np.deg2rad(2.0)),
    gate_prob=None,
)


def seed_demo_prior():
    y = np.zeros(9)
    y[3:] = [3.0, 1.0, 7.0, 0.0, 1.0, -2.0]
    P = np.eye(9) * 1e-3
    for i in range(3):
        P[3 + 2 * i : 5 + 2 * i, 3 + 2 * i : 5 + 2 * i] = np.eye(2) * 4.0
    return y, P


def seed_demo_runs(joseph):
    """Run the seed's demo (seed 7) through the dense reference and through the engine together."""
    np.random.seed(7)
    landmarks = np.array([[4.0, 2.0], [8.0, -1.0], [2.0, -3.0]])
    x_true = np.zeros(3)
    y, P = seed_demo_prior()
    ekf = EkfSlam.from_prior(
        FilterConfig(**{**SEED_CONFIG.__dict__, "joseph": joseph}), y, P, landmark_ids=[10, 20, 30]
    )
    U = [np.array(u) for u in ([1.0, 0.10, 1.0], [1.0, 0.00, 1.0], [1.0, -0.10, 1.0], [1.0, 0.00, 1.0])]
    traj = []
    for u in U:
        x_true = seed.motion_model(x_true, u) + np.random.multivariate_normal(np.zeros(3), SEED_Q_POSE)
        x_true[2] = seed.wrap_angle(x_true[2])
        y, P = seed.ekf_slam_predict(y, P, u, SEED_Q_POSE)
        ekf.predict(*u)
        for i in range(3):
            z = seed.measurement_model_pose_landmark(x_true, landmarks[i])
            z = z + np.random.multivariate_normal(np.zeros(2), SEED_R)
            z[1] = seed.wrap_angle(z[1])
            y, P = seed.ekf_slam_update_landmark(y, P, z, i, SEED_R)
            ekf.update([Observation(z[0], z[1], (i + 1) * 10)])
        traj.append((y.copy(), P.copy(), ekf.mean.copy(), ekf.cov.copy()))
    return traj


@pytest.mark.parametrize("joseph", [False, True])
def test_engine_reproduces_seed_demo(joseph):
    traj = seed_demo_runs(joseph)
    for y, P, mean, cov in traj:
        np.testing.assert_allclose(mean, y, atol=1e-9, rtol=0)
        np.testing.assert_allclose(cov, P, atol=1e-9, rtol=0)
    # the seed's demo converges towards the true landmarks from its guessed prior
    final = traj[-1][2]
    assert np.linalg.norm(final[3:5] - [4.0, 2.0]) < 0.5


def random_filter(rng, n_landmarks, config=FilterConfig()):
    """A filter whose state holds ``n_landmarks`` around the robot with a random SPD covariance,
    and NaN in its buffer's upper triangle, which the filter keeps stale."""
    n = 3 + 2 * n_landmarks
    mean = np.concatenate([[0.3, -0.2, 0.4], rng.uniform(-8, 8, 2 * n_landmarks)])
    A = rng.normal(size=(n, n)) * 0.1
    cov = A @ A.T + np.eye(n) * 0.05
    ekf = EkfSlam.from_prior(config, mean, cov, landmark_ids=[100 + 7 * i for i in range(n_landmarks)])
    ekf._P.buf[np.triu_indices(ekf._P.capacity, 1)] = np.nan  # not the state's: nothing may read it
    return ekf


def reuse_memory_at_any_size(monkeypatch):
    """Every temporary that a large state keeps memory for kept at any size (as at 1000 landmarks)."""
    monkeypatch.setattr(_Workspace, "SMALL", 1)


# 70 landmarks: a state above SMALL_STATE, where the covariance's columns are read another way
@pytest.mark.parametrize("reuse", [False, True])
@pytest.mark.parametrize("n_landmarks", [5, 70])
def test_predicts_in_a_row_equal_the_seeds_dense_predicts_through_every_read_of_the_state(n_landmarks, reuse,
                                                                                         monkeypatch):
    """Predicts defer the robot-landmark covariance (the product of their Jacobians is applied
    once): after any number of them, every way of reading or changing the state sees the seed's
    dense F P F^T + Q, step by step."""
    if reuse:
        reuse_memory_at_any_size(monkeypatch)
    rng = np.random.default_rng(5)
    ekf = random_filter(rng, n_landmarks, SEED_CONFIG)
    y, P = ekf.mean.copy(), ekf.cov.copy()
    R = np.diag([SEED_CONFIG.range_std ** 2, SEED_CONFIG.bearing_std ** 2])

    def predicts(k):
        nonlocal y, P
        for _ in range(k):
            u = np.array([rng.uniform(0.2, 1.0), rng.uniform(-0.3, 0.3), 0.1])
            y, P = seed.ekf_slam_predict(y, P, u, SEED_Q_POSE)
            ekf.predict(*u)

    predicts(7)
    np.testing.assert_allclose(ekf.pose_cov, P[:3, :3], atol=1e-12, rtol=0)
    np.testing.assert_allclose(ekf.landmark(121)[1], P[9:11, 9:11], atol=1e-12, rtol=0)
    np.testing.assert_allclose(ekf.robot_columns(), P[:, :3], atol=1e-12, rtol=0)
    predicts(4)
    np.testing.assert_allclose(ekf.cov, P, atol=1e-12, rtol=0)
    predicts(3)  # then an update: the stacked update reads the robot's columns
    z = observe(y[:3], y[5:7]) + rng.normal(0, [0.1, 0.02])
    y, P = seed.ekf_slam_update_landmark(y, P, z, 1, R)
    ekf.update([Observation(z[0], z[1], 107)])
    np.testing.assert_allclose(ekf.mean, y, atol=1e-9, rtol=0)
    np.testing.assert_allclose(ekf.cov, P, atol=1e-9, rtol=0)
    predicts(5)  # then a new landmark, which takes its cross covariance from the robot's columns
    z = np.array([4.0, 0.3])
    ekf.update([Observation(z[0], z[1], 999)])
    y, P = seed.add_landmark(y, P, z, R)
    np.testing.assert_allclose(ekf.cov, P, atol=1e-9, rtol=0)
    predicts(2)  # then a removal, which moves the later rows down
    ekf.remove_landmark(100)
    keep = np.r_[0:3, 5:len(y)]
    np.testing.assert_allclose(ekf.cov, P[np.ix_(keep, keep)], atol=1e-9, rtol=0)


@pytest.mark.parametrize("reuse", [False, True])
@pytest.mark.parametrize("n_landmarks", [6, 70])
def test_stacked_update_equals_dense_stacked_and_one_by_one_at_same_linearisation(n_landmarks, reuse, monkeypatch):
    if reuse:
        reuse_memory_at_any_size(monkeypatch)
    rng = np.random.default_rng(11)
    ekf = random_filter(rng, n_landmarks, FilterConfig(gate_prob=None))
    y0, P0 = ekf.mean.copy(), ekf.cov.copy()
    R = np.diag([0.1**2, 0.02**2])
    slots = [0, 2, 3, 5] if n_landmarks < 10 else [0, 2, 31, 69]
    zs = [observe(y0[:3], y0[3 + 2 * s : 5 + 2 * s]) + rng.normal(0, [0.1, 0.02]) for s in slots]
    res = ekf.update([Observation(z[0], z[1], 100 + 7 * s) for z, s in zip(zs, slots)])

    y_ref, P_ref, nu_ref, S_ref, H = seed.stacked_update(y0, P0, zs, slots, R)
    np.testing.assert_allclose(ekf.mean, y_ref, atol=1e-9, rtol=0)
    np.testing.assert_allclose(ekf.cov, P_ref, atol=1e-9, rtol=0)
    np.testing.assert_allclose(res.innovation, nu_ref, atol=1e-12)
    np.testing.assert_allclose(res.S, S_ref, atol=1e-12)
    assert res.nis == pytest.approx(nu_ref @ np.linalg.solve(S_ref, nu_ref), rel=1e-10)

    # one observation at a time, each with the Jacobian and prediction frozen at the prior
    y, P = y0.copy(), P0.copy()
    for i in range(len(slots)):
        Hi = H[2 * i : 2 * i + 2]
        nui = nu_ref[2 * i : 2 * i + 2] - Hi @ (y - y0)
        S = Hi @ P @ Hi.T + R
        K = P @ Hi.T @ np.linalg.inv(S)
        y = y + K @ nui
        P = (np.eye(y.size) - K @ Hi) @ P
    np.testing.assert_allclose(ekf.mean, y, atol=1e-9, rtol=0)
    np.testing.assert_allclose(ekf.cov, P, atol=1e-9, rtol=0)


def test_a_large_map_step_keeps_memory_for_its_temporaries_and_gives_the_same_bits(monkeypatch):
    """At 500 landmarks a scan update's columns of P (23 x 1003) and its gain factor (1003 x 20)
    are over 128 KB: fresh arrays of that size are fresh pages, each faulted in. The filter keeps
    memory for them instead; the step is the seed's dense update, bit for bit what fresh arrays
    give, and traces no allocation of their size. A copy keeps none of that memory."""
    rng = np.random.default_rng(13)
    ekf = random_filter(rng, 500, FilterConfig(gate_prob=None))
    y0, P0 = ekf.mean.copy(), ekf.cov.copy()
    R = np.diag([0.1**2, 0.02**2])

    def scan(slots):
        zs = [observe(ekf.mean[:3], ekf.mean[3 + 2 * s : 5 + 2 * s]) + rng.normal(0, [0.1, 0.02]) for s in slots]
        return zs, [Observation(z[0], z[1], 100 + 7 * s) for z, s in zip(zs, slots)]

    slots = list(range(3, 500, 50))
    zs, obs = scan(slots)
    fresh = copy.deepcopy(ekf)
    assert all(w._buf.size == 0 for w in (fresh._read, fresh._gain))
    ekf.update(obs)
    with monkeypatch.context() as m:
        m.setattr(_Workspace, "SMALL", 10**12)
        fresh.update(obs)
    assert np.array_equal(ekf.mean, fresh.mean) and np.array_equal(ekf.cov, fresh.cov)
    y_ref, P_ref, *_ = seed.stacked_update(y0, P0, zs, slots, R)
    np.testing.assert_allclose(ekf.mean, y_ref, atol=1e-9, rtol=0)
    np.testing.assert_allclose(ekf.cov, P_ref, atol=1e-9, rtol=0)

    _, obs = scan(list(range(9, 500, 50)))
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        ekf.predict(0.5, 0.05, 0.1)
        ekf.update(obs)
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    assert peak < 20 * ekf.n * 8 / 2  # under half the gain factor's size


def test_joseph_and_standard_forms_agree():
    rng = np.random.default_rng(12)
    a = random_filter(rng, 5, FilterConfig(gate_prob=None))
    b = EkfSlam.from_prior(FilterConfig(gate_prob=None, joseph=True), a.mean.copy(), a.cov.copy(), a.landmark_ids)
    obs = [Observation(4.0, 0.2, 107), Observation(6.0, -1.0, 121)]
    a.update(obs)
    b.update(obs)
    np.testing.assert_allclose(a.mean, b.mean, atol=1e-12)
    np.testing.assert_allclose(a.cov, b.cov, atol=1e-12)


def test_new_landmark_matches_dense_augmentation_and_is_not_fused_twice():
    rng = np.random.default_rng(13)
    ekf = random_filter(rng, 3)
    y0, P0 = ekf.mean.copy(), ekf.cov.copy()
    z = (5.0, 0.3)
    res = ekf.update([Observation(*z, landmark_id=-42)])
    assert res.new_landmarks == [-42] and res.dof == 0
    y_ref, P_ref = seed.add_landmark(y0, P0, z, np.diag([0.1**2, 0.02**2]))
    np.testing.assert_allclose(ekf.mean, y_ref, atol=1e-12)
    np.testing.assert_allclose(ekf.cov, P_ref, atol=1e-12)
    assert ekf.landmark_ids[-1] == -42
    # a second observation of the new id in the same scan is fused after the landmark exists
    ekf2 = EkfSlam.from_prior(ekf.config, y0, P0, [100, 107, 114])
    res2 = ekf2.update([Observation(*z, landmark_id=5), Observation(5.05, 0.31, 5)])
    assert res2.new_landmarks == [5] and res2.accepted == [5] and res2.dof == 2


def test_growth_beyond_capacity_keeps_state():
    """A filter that outgrows its buffer five times ends exactly where one that never did ends."""
    grown, roomy = EkfSlam(FilterConfig(), capacity=1), EkfSlam(FilterConfig(), capacity=64)
    rng = np.random.default_rng(14)
    for k in range(40):
        obs = [Observation(rng.uniform(1, 5), rng.uniform(-1, 1), 1000 + k)]
        for ekf in (grown, roomy):
            ekf.predict(0.5, 0.1, 0.1)
            ekf.update(obs)
    assert grown.n == 3 + 80 and len(grown.landmark_ids) == 40
    assert np.array_equal(grown.mean, roomy.mean) and np.array_equal(grown.cov, roomy.cov)
    assert np.linalg.eigvalsh(grown.cov).min() > 0


class World:
    """A seeded simulation of a robot driving a loop among landmarks, known association."""

    def __init__(self, rng, n_landmarks=8, v_std=0.05, omega_std=0.02, range_std=0.1, bearing_std=0.02):
        self.rng = rng
        self.landmarks = rng.uniform(-6, 6, size=(n_landmarks, 2))
        self.pose = np.array([0.0, -3.0, 0.0])
        self.noise = (v_std, omega_std, range_std, bearing_std)

    def step(self, dt=0.2, max_range=7.0):
        v_std, omega_std, range_std, bearing_std = self.noise
        v, w = 1.0, 0.3
        self.pose = motion(self.pose, v, w, dt)
        odom = (v + self.rng.normal(0, v_std), w + self.rng.normal(0, omega_std), dt)
        obs = []
        for i, lm in enumerate(self.landmarks):
            z = observe(self.pose, lm)
            if z[0] < max_range:
                obs.append(Observation(z[0] + self.rng.normal(0, range_std),
                                       wrap_angle(z[1] + self.rng.normal(0, bearing_std)), i))
        return odom, obs


def test_covariance_stays_positive_definite_over_10k_steps():
    rng = np.random.default_rng(15)
    world = World(rng, n_landmarks=10)
    ekf = EkfSlam(FilterConfig(v_std=0.05, omega_std=0.02, initial_pose_std=(1e-3, 1e-3, 1e-3)))
    min_eig = math.inf
    for step in range(10_000):
        odom, obs = world.step()
        ekf.predict(*odom)
        ekf.update(obs[: rng.integers(0, len(obs) + 1)])
        if step % 500 == 0:
            min_eig = min(min_eig, np.linalg.eigvalsh(ekf.cov).min())
    assert min(min_eig, np.linalg.eigvalsh(ekf.cov).min()) > 0
    assert np.all(np.isfinite(ekf.mean))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # NumPy's, on the way to the refusal
@pytest.mark.parametrize("turn_bias_std", [None, 0.01])
@pytest.mark.parametrize("windows", [(), ((1.0, 0.5, 0.5), (10.0, 1.0, 1.0))])
@pytest.mark.parametrize("step", [(1e308, 0.1, 10.0), (0.5, 0.1, 0.1, math.inf), (0.5, 0.1, 0.1, None, math.nan)])
def test_a_predict_that_is_not_finite_is_refused_and_changes_nothing(turn_bias_std, windows, step):
    """A step whose pose or covariance would not be finite (a pose beyond the floats' range, an
    infinite or NaN control sigma) raises before anything changes, with or without the turn-rate
    bias state and the short-term odometry noise."""
    ekf = EkfSlam(FilterConfig(turn_bias_std=turn_bias_std, odometry_noise_windows=windows), (0.3, -0.2, 0.4))
    ekf.update([Observation(4.0, 0.3, 1), Observation(6.0, -0.8, 2)])
    ekf.predict(0.5, 0.1, 0.1)
    mean, cov = ekf.mean.copy(), ekf.cov
    with pytest.raises(np.linalg.LinAlgError, match="not finite"):
        ekf.predict(*step)
    np.testing.assert_array_equal(ekf.mean, mean)
    np.testing.assert_array_equal(ekf.cov, cov)
    ekf.predict(0.5, 0.1, 0.1)  # and the next step goes on from there
    assert np.all(np.isfinite(ekf.mean)) and np.all(np.isfinite(ekf.cov))


def test_gate_rejects_outliers_and_counts_them():
    rng = np.random.default_rng(16)
    ekf = random_filter(rng, 4, FilterConfig(gate_prob=0.99))
    good = observe(ekf.pose, ekf.mean[3:5])
    res = ekf.update([Observation(good[0], good[1], 100), Observation(40.0, 2.0, 107)])
    assert res.accepted == [100] and res.rejected == [107] and res.dof == 2
    # the same landmark seen twice in a scan, once as an outlier: only that observation is rejected
    good = observe(ekf.pose, ekf.mean[3:5])
    res = ekf.update([Observation(good[0], good[1], 100), Observation(good[0] + 30.0, good[1], 100)])
    assert res.accepted == [100] and res.rejected == [100] and res.dof == 2


def test_gauge_invariance_under_a_rigid_transform_of_the_world():
    alpha, t = 0.9, np.array([3.0, -7.0])
    R = np.array([[math.cos(alpha), -math.sin(alpha)], [math.sin(alpha), math.cos(alpha)]])
    cfg = FilterConfig(initial_pose_std=(0.01, 0.01, 0.001))
    start = np.array([0.0, -3.0, 0.0])
    start_t = np.concatenate([R @ start[:2] + t, [wrap_angle(start[2] + alpha)]])
    a, b = EkfSlam(cfg, start), EkfSlam(cfg, start_t)
    world = World(np.random.default_rng(17))
    for _ in range(60):
        odom, obs = world.step()  # controls and observations are relative: the same in both worlds
        for f in (a, b):
            f.predict(*odom)
            f.update(obs)
    n = a.n
    J = np.zeros((n, n))
    J[2, 2] = 1.0
    expect = a.mean.copy()
    for s in [0] + list(range(3, n, 2)):
        J[s : s + 2, s : s + 2] = R
        expect[s : s + 2] = R @ a.mean[s : s + 2] + t
    expect[2] = wrap_angle(a.mean[2] + alpha)
    np.testing.assert_allclose(b.mean, expect, atol=1e-9)
    np.testing.assert_allclose(b.cov, J @ a.cov @ J.T, atol=1e-9)


def test_monte_carlo_nees_and_nis_within_95_percent_bounds():
    runs, steps = 60, 25
    nees_all = np.zeros((runs, steps))
    nis_sum, nis_dof = np.zeros(steps), np.zeros(steps)
    for r in range(runs):
        rng = np.random.default_rng(1000 + r)
        world = World(rng)
        world.landmarks = np.random.default_rng(99).uniform(-6, 6, size=(8, 2))
        cfg = FilterConfig(v_std=0.05, omega_std=0.02, range_std=0.1, bearing_std=0.02, gate_prob=None)
        ekf = EkfSlam(cfg, world.pose)
        for k in range(steps):
            odom, obs = world.step()
            ekf.predict(*odom)
            res = ekf.update(obs)
            nees_all[r, k] = nees(pose_error(ekf.pose, world.pose), ekf.pose_cov)
            nis_sum[k] += res.nis
            nis_dof[k] += res.dof
    avg_nees = nees_all.mean(axis=0)
    lo, hi = chi2_bounds(3, runs)
    # each step's run-average is a chi-square(3 * runs) / runs sample: ~95% should fall inside
    inside = np.mean((avg_nees >= lo) & (avg_nees <= hi))
    assert inside >= 0.85, (avg_nees, lo, hi)
    # NIS: the sum over runs of chi-square variables with the summed dof
    from scipy.stats import chi2

    ok = [(chi2.ppf(0.025, d) <= s <= chi2.ppf(0.975, d)) for s, d in zip(nis_sum, nis_dof) if d > 0]
    assert np.mean(ok) >= 0.85, nis_sum / np.maximum(nis_dof, 1)
    # the whole horizon: a run's steps are correlated, but runs are independent, so the runs'
    # time-averaged NEES have a mean whose standard error is measured across runs
    per_run = nees_all.mean(axis=1)
    assert abs(per_run.mean() - 3.0) < 3.0 * per_run.std(ddof=1) / np.sqrt(runs), per_run.mean()


def test_per_observation_noise_overrides_the_scans():
    rng = np.random.default_rng(21)
    a = random_filter(rng, 3, FilterConfig(gate_prob=None))
    b = EkfSlam.from_prior(a.config, a.mean.copy(), a.cov.copy(), a.landmark_ids)
    c = EkfSlam.from_prior(a.config, a.mean.copy(), a.cov.copy(), a.landmark_ids)
    z = [observe(a.pose, a.mean[3 + 2 * i:5 + 2 * i]) + [0.05, 0.01] for i in range(2)]
    a.update([Observation(z[0][0], z[0][1], 100, range_std=0.3), Observation(z[1][0], z[1][1], 107, range_std=0.3)],
             range_std=0.1)
    b.update([Observation(z[0][0], z[0][1], 100), Observation(z[1][0], z[1][1], 107)], range_std=0.3)
    c.update([Observation(z[0][0], z[0][1], 100), Observation(z[1][0], z[1][1], 107)], range_std=0.1)
    np.testing.assert_allclose(a.cov, b.cov, atol=1e-15)
    assert not np.allclose(a.cov, c.cov)


# -- first-estimate Jacobians (FEJ-EKF) ------------------------------------------------------------
FEJ = FilterConfig(v_std=0.1, omega_std=0.05, range_std=0.1, bearing_std=0.02, gate_prob=None,
                   first_estimate_jacobians=True)


def numerical_jacobian(f, x, eps=1e-7):
    fx = f(x)
    J = np.zeros((len(fx), len(x)))
    for i in range(len(x)):
        d = np.zeros(len(x))
        d[i] = eps
        J[:, i] = (f(x + d) - f(x - d)) / (2 * eps)
    return J


def test_first_estimate_jacobians_linearise_at_the_predicted_pose_and_first_landmark_estimates():
    ekf = EkfSlam(FEJ, (0.0, 0.0, 0.1))
    ekf.predict(1.0, 0.2, 0.5)
    predicted_xy = ekf.pose[:2].copy()
    ekf.update([Observation(3.0, 0.4, 7)])
    first = ekf.landmark(7)[0].copy()
    # a second sighting in a scan of its own: the pose and the landmark move, the linearisation does not
    y0, P0 = ekf.mean.copy(), ekf.cov.copy()
    z = np.array([3.2, 0.35])
    ekf.update([Observation(*z, 7)])
    at = np.r_[predicted_xy, y0[2], first]
    H = numerical_jacobian(lambda s: observe(s[:3], s[3:5]), at)
    S = H @ P0 @ H.T + np.diag([0.1**2, 0.02**2])
    K = P0 @ H.T @ np.linalg.inv(S)
    nu = z - observe(y0[:3], y0[3:5])
    np.testing.assert_allclose(ekf.mean, y0 + K @ nu, atol=1e-9)
    np.testing.assert_allclose(ekf.cov, P0 - K @ S @ K.T, atol=1e-9)
    # the next predict's lever arm runs from the position predicted before the update
    y1, P1 = ekf.mean.copy(), ekf.cov.copy()
    ekf.predict(0.8, -0.3, 0.4)
    new = motion(y1[:3], 0.8, -0.3, 0.4)
    F = np.eye(5)
    F[0, 2], F[1, 2] = predicted_xy[1] - new[1], new[0] - predicted_xy[0]
    fu = numerical_jacobian(lambda u: motion(y1[:3], u[0], u[1], 0.4), np.array([0.8, -0.3]))
    Q = np.zeros((5, 5))
    Q[:3, :3] = fu @ np.diag([0.1**2, 0.05**2]) @ fu.T
    np.testing.assert_allclose(ekf.mean[:3], new, atol=1e-12)
    np.testing.assert_allclose(ekf.cov, F @ P1 @ F.T + Q, atol=1e-9)


@pytest.mark.parametrize("turn_bias_std", [None, 0.02])
@pytest.mark.parametrize("fej", [True, False])
def test_the_published_covariance_is_carried_from_the_first_estimates_to_the_current_ones(fej, turn_bias_std):
    """With first-estimate Jacobians the filter's covariance is its error's linearised at the
    landmarks' first estimates; a heading error of the whole map turns each landmark about the
    origin by its lever arm. What is published (the state, the map's covariances) is the error's at
    the current estimates: ``M P M^T``, ``M = I + d e_theta^T``, ``d_i = J (m_i - m_i first)``.
    Without first estimates nothing is carried. The filter itself keeps P."""
    cfg = FilterConfig(v_std=0.1, omega_std=0.05, gate_prob=None, first_estimate_jacobians=fej,
                       turn_bias_std=turn_bias_std)
    rng = np.random.default_rng(3)
    landmarks = {7: (3.0, 1.0), 8: (4.0, -2.0), 9: (1.0, 3.5)}
    ekf, truth, first = EkfSlam(cfg, (0.0, 0.0, 0.1)), np.array([0.0, 0.0, 0.1]), {}
    for _ in range(30):
        ekf.predict(0.3, 0.1, 0.2)
        truth = motion(truth, 0.3, 0.15, 0.2)
        result = ekf.update([Observation(*(observe(truth, np.array(xy)) + rng.normal(0, [0.1, 0.02])), lid)
                             for lid, xy in landmarks.items()])
        for lid in result.new_landmarks:
            first[lid] = ekf.landmark(lid)[0].copy()
    r = ekf.n - 2 * len(landmarks)
    P, mean = ekf.cov, ekf.mean
    d = np.zeros(ekf.n)
    for lid in ekf.landmark_ids:
        s = r + 2 * ekf.landmark_ids.index(lid)
        moved = mean[s:s + 2] - first[lid]
        assert np.hypot(*moved) > 0.01  # the landmarks have moved from their first estimates
        d[s], d[s + 1] = -moved[1], moved[0]
    M = np.eye(ekf.n)
    M[:, 2] += d if fej else 0.0
    expected = M @ P @ M.T
    keep = np.r_[0:3, r:ekf.n]
    published_mean, published = ekf.slam_state()
    np.testing.assert_array_equal(published_mean, mean[keep])
    np.testing.assert_allclose(published, expected[np.ix_(keep, keep)], rtol=0, atol=1e-14)
    blocks = [published[3 + 2 * i:5 + 2 * i, 3 + 2 * i:5 + 2 * i] for i in range(len(landmarks))]
    np.testing.assert_allclose(ekf.map_covariances(), [[b[0, 0], b[0, 1], b[1, 1]] for b in blocks], rtol=0, atol=1e-14)
    np.testing.assert_array_equal(ekf.cov, P)  # the filter's own is untouched
    if fej:
        assert np.abs(published - P[np.ix_(keep, keep)]).max() > 1e-6
    else:
        np.testing.assert_array_equal(published, P[np.ix_(keep, keep)])
        np.testing.assert_array_equal(ekf.map_covariances(), ekf.landmark_covariances())


def test_first_estimate_jacobians_equal_the_standard_ones_until_an_update_moves_the_estimate():
    a = EkfSlam(FEJ, (1.0, 2.0, 0.3))
    b = EkfSlam(FilterConfig(**{**FEJ.__dict__, "first_estimate_jacobians": False}), (1.0, 2.0, 0.3))
    for f in (a, b):
        for k in range(20):
            f.predict(0.5, 0.1 * math.sin(k), 0.1)
        f.update([Observation(2.0, 0.3, 1), Observation(4.0, -0.5, 2)])  # new landmarks only
    # the same lever arm, computed as a difference of positions instead of a chord: rounding apart
    np.testing.assert_allclose(a.mean, b.mean, rtol=0, atol=1e-14)
    np.testing.assert_allclose(a.cov, b.cov, rtol=0, atol=1e-15)


LINEARISATIONS = {
    "standard": {},
    "fej": {"first_estimate_jacobians": True},
    "oc": {"first_estimate_jacobians": True, "observability_constrained": True},
    "fej+oc": {"first_estimate_jacobians": True, "constrain_when_first_estimate_off": 0.05},
    "riekf": {"invariant": True},
}


def test_first_estimate_jacobians_gain_no_heading_information_without_a_prior_map():
    """With every landmark mapped from the robot, the global heading is unobservable: no
    sighting can make it more certain than its prior. FEJ's, the OC-EKF's, the hybrid's and the
    right-invariant EKF's heading variance never falls below the prior's; the standard EKF's does (spurious
    information, the root of its overconfidence)."""
    prior = (0.3, 0.3, 0.2)
    lowest = {}
    for name, linearisation in LINEARISATIONS.items():
        ratios = []
        for seed_ in range(4):
            world = World(np.random.default_rng(seed_), v_std=0.2, omega_std=0.1)
            cfg = FilterConfig(v_std=0.2, omega_std=0.1, gate_prob=None, initial_pose_std=prior, **linearisation)
            ekf = EkfSlam(cfg, world.pose)
            low = math.inf
            for _ in range(150):
                odom, obs = world.step()
                ekf.predict(*odom)
                ekf.update(obs)
                low = min(low, ekf.pose_cov[2, 2] / prior[2] ** 2)
            ratios.append(low)
        lowest[name] = min(ratios)
    for name in ("fej", "oc", "fej+oc", "riekf"):
        assert lowest[name] >= 1.0 - 1e-9, lowest
    assert lowest["standard"] < 0.1, lowest


def _seed_jacobian(at, oc):
    """The seed's stacked [H_x, H_m] of observations of the landmarks at columns ``oc`` of the
    state ``at`` (pose and landmarks)."""
    H = np.zeros((2 * len(oc), len(at)))
    for j, c in enumerate(oc):
        hx, hm = seed.jacobian_measurement_wrt_pose_and_landmark(at[:3], at[c:c + 2])
        H[2 * j:2 * j + 2, :3] = hx
        H[2 * j:2 * j + 2, c:c + 2] = hm
    return H


def test_the_observability_constrained_jacobian_is_the_nearest_that_keeps_the_gauge_unobservable():
    rng = np.random.default_rng(5)
    x = np.r_[rng.uniform(-3, 3, 2), 0.4, rng.uniform(-6, 6, 6)]  # robot and three landmarks
    first = x + np.r_[0, 0, 0, rng.normal(0, 0.5, 6)]  # the landmarks' first estimates, off
    robot_xy = x[:2] + rng.normal(0, 0.3, 2)  # where the propagation was linearised
    oc = np.array([3, 5, 7, 3])
    H = _seed_jacobian(x, oc)
    Hoc = H.copy()
    _constrain_observability(Hoc, oc, robot_xy, first[oc], first[oc + 1])
    N = np.zeros((len(x), 3))  # translations, and the rotation about the origin
    N[[0, 3, 5, 7], 0] = N[[1, 4, 6, 8], 1] = 1.0
    N[2, 2] = 1.0
    pts = np.r_[robot_xy, first[3:]].reshape(-1, 2)
    N[[0, 3, 5, 7], 2], N[[1, 4, 6, 8], 2] = -pts[:, 1], pts[:, 0]
    np.testing.assert_allclose(Hoc @ N, 0.0, atol=1e-12)
    assert np.abs(H @ N).max() > 0.1  # the current-estimate Jacobian violates it
    # a projection: applied again it changes nothing; the change is orthogonal to the result
    again = Hoc.copy()
    _constrain_observability(again, oc, robot_xy, first[oc], first[oc + 1])
    np.testing.assert_allclose(again, Hoc, atol=1e-12)
    np.testing.assert_allclose(np.sum((H - Hoc) * Hoc), 0.0, atol=1e-12)
    # at first estimates consistent with the robot's, FEJ's Jacobian already satisfies it: unchanged
    at = np.r_[robot_xy, x[2], first[3:]]
    Hfej = _seed_jacobian(at, oc)
    same = Hfej.copy()
    _constrain_observability(same, oc, robot_xy, first[oc], first[oc + 1])
    np.testing.assert_allclose(same, Hfej, atol=1e-12)


@pytest.mark.slow
def test_the_default_estimator_stays_consistent_with_landmarks_on_the_path():
    """Seeded Monte-Carlo runs past landmarks on the robot's path (slamcore.simulation.ring_world):
    the default estimator's time-averaged pose NEES and its published map's NEES lie in the 95%
    bands of their run means, the map's closer to its dof than the filter's own covariance (at the
    first estimates) puts it; plain FEJ, whose Jacobian at a landmark's poor first estimate is
    wrong when the robot passes within centimetres of it, is not consistent."""
    runs, steps = 8, 2000
    default = filter_config(Estimator(v_std=0.05, omega_std=0.02, range_std=0.1, bearing_std=0.02, gate_prob=None))
    plain = FilterConfig(**{**default.__dict__, "constrain_when_first_estimate_off": 0.0})
    out = consistency_runs(range(runs), steps, {"default": default, "fej": plain})
    lo, hi = chi2_bounds(3, runs)
    mean_nees = {name: np.mean([r[name]["nees"] for r in out], axis=0) for name in ("default", "fej")}
    assert lo <= mean_nees["default"].mean() <= hi, mean_nees["default"].mean()
    assert np.mean((mean_nees["default"] >= lo) & (mean_nees["default"] <= hi)) >= 0.9
    assert mean_nees["fej"].mean() > 3 * hi
    dof = out[0]["default"]["map_dof"]
    mlo, mhi = chi2_bounds(dof, runs)
    published = np.mean([r["default"]["map_nees"] for r in out])
    own = np.mean([r["default"]["map_nees_filter"] for r in out])
    assert mlo <= published <= mhi, (published, mlo, mhi)
    assert abs(published - dof) < abs(own - dof), (published, own)


@pytest.mark.slow
@pytest.mark.parametrize("world", ["sparse", "narrow-fov", "fast-turns", "long-range"])
def test_the_default_estimator_stays_consistent_in_worlds_unlike_the_ring(world):
    """Seeded runs in worlds the default was not chosen on (slamcore.consistency.WORLDS): six
    landmarks and long blind stretches, a 60-degree field of view, full circles at 1 rad/s either
    way, a 20 m sensor seeing all round. The time-averaged pose NEES, the share of steps in its
    band and the map NEES per dof (over the landmarks each run saw) lie in their 95% bands."""
    runs, steps = 10, 1500
    default = filter_config(Estimator(v_std=0.05, omega_std=0.02, range_std=0.1, bearing_std=0.02, gate_prob=None))
    out = [r["default"] for r in consistency_runs(range(runs), steps, {"default": default}, world=WORLDS[world])]
    lo, hi = chi2_bounds(3, runs)
    mean_nees = np.mean([r["nees"] for r in out], axis=0)
    assert lo <= mean_nees.mean() <= hi, mean_nees.mean()
    assert np.mean((mean_nees >= lo) & (mean_nees <= hi)) >= 0.9
    dof = sum(r["map_dof"] for r in out)
    mlo, mhi = chi2_bounds(1, dof)  # the runs' map NEES summed is chi-square on their summed dof
    published = sum(r["map_nees"] for r in out) / dof
    assert mlo <= published <= mhi, (published, mlo, mhi)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_robot_whose_heading_slips_is_relocalised_against_its_map_not_the_map_rebuilt_around_it(seed):
    """Midway round the ring the true heading slips by 1 rad, which no odometry reports (the
    dataset-9 robots turn faster than their calibration knows). The map is right and the robot is
    lost: the estimate should find the robot again in the map's frame, not move the map into the
    lost pose's frame by re-mapping each landmark whose sightings the gate then rejects (which
    turns this map 54 degrees and leaves the path metres off, as it did on dataset 9)."""
    from slamcore.consistency import lost_robot_run
    from zslam.evaluate import align_se2

    est = Estimator(v_std=0.05, omega_std=0.02, range_std=0.1, bearing_std=0.02)
    slip_at = 600
    out = lost_robot_run(seed, filter_config(est), est.remap_after_rejections, est.relocalise_window,
                         slip=1.0, slip_at=slip_at)  # the estimator's settings
    R, _ = align_se2(out["map"], out["true_map"])
    assert abs(math.degrees(math.atan2(R[1, 0], R[0, 0]))) < 5.0  # the map stays in its frame
    assert np.sqrt(np.mean(np.square(out["errors"][slip_at + 200:]))) < 0.3  # and the robot is found in it
    assert out["remapped"] == 0 and len(out["fixes"]) == 1
    (k, fix, truth), = out["fixes"]
    assert slip_at < k < slip_at + 20  # found within two seconds
    # where it is, within the fix's own covariance
    assert nees(pose_error(fix.pose, truth), fix.cov) < chi2_quantile(0.999, 3)


@pytest.mark.slow
def test_fej_and_the_right_invariant_ekf_stay_consistent_where_the_standard_ekf_grows_overconfident():
    runs, steps = 30, 200
    noise = dict(v_std=0.2, omega_std=0.1, range_std=0.1, bearing_std=0.02)
    lo, hi = chi2_bounds(3, runs)
    late = {}
    for name in ("standard", "fej", "riekf"):
        nees_sum = np.zeros(steps)
        for r in range(runs):
            world = World(np.random.default_rng(1000 + r), **noise)
            world.landmarks = np.random.default_rng(99).uniform(-6, 6, size=(8, 2))
            ekf = EkfSlam(FilterConfig(**noise, gate_prob=None, **LINEARISATIONS[name]), world.pose)
            for k in range(steps):
                odom, obs = world.step()
                ekf.predict(*odom)
                ekf.update(obs)
                nees_sum[k] += nees(pose_error(ekf.pose, world.pose), ekf.pose_cov)
        avg = nees_sum / runs
        late[name] = avg[3 * steps // 4:].mean()
        if name != "standard":
            assert np.mean((avg >= lo) & (avg <= hi)) >= 0.85, (name, avg)
            assert lo <= late[name] <= hi, late
    assert late["standard"] > hi, late


def test_first_estimates_follow_their_landmarks_through_growth_and_removal():
    rng = np.random.default_rng(23)
    base = random_filter(rng, 2, FEJ)
    mean, cov, ids = base.mean, base.cov, base.landmark_ids
    # the same state with an uncorrelated landmark 99 in the middle, removed again
    mean3 = np.r_[mean[:5], [4.0, -4.0], mean[5:]]
    cov3 = np.zeros((9, 9))
    keep = [0, 1, 2, 3, 4, 7, 8]
    cov3[np.ix_(keep, keep)] = cov
    cov3[5:7, 5:7] = np.eye(2)
    a = EkfSlam.from_prior(FEJ, mean, cov, ids)
    b = EkfSlam.from_prior(FEJ, mean3, cov3, [ids[0], 99, ids[1]])
    b.remove_landmark(99)
    for k in range(40):  # new landmarks beyond the capacity of the prior
        for f in (a, b):
            f.predict(0.5, 0.2, 0.1)
            z = [observe(f.pose, f.mean[3 + 2 * s: 5 + 2 * s]) + [0.05, -0.01] for s in range(2)]
            f.update([Observation(*z[0], ids[0]), Observation(*z[1], ids[1]), Observation(3.0, 0.1 * k, 500 + k)])
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.cov, b.cov)


@pytest.mark.parametrize("filt", ["ekf", "fastslam2"])
def test_rejected_sightings_are_named_by_landmark_and_by_their_index_in_the_scan(filt):
    from slamcore.fastslam import FastSlam2, ParticleConfig

    cfg = FilterConfig(gate_prob=0.99)
    f = EkfSlam(cfg) if filt == "ekf" else FastSlam2(cfg, ParticleConfig(20, 0))
    f.update([Observation(3.0, 0.2, 1), Observation(4.0, -0.5, 2)])
    res = f.update([Observation(5.0, 1.0, 3), Observation(3.0, 0.2, 1), Observation(4.0, 0.9, 2)])
    assert res.rejected == [2] and res.rejected_observations == [2]  # id 2, third in the scan
    assert res.accepted == [1] and res.new_landmarks == [3]


def _beside_landmark(max_spread_to_range, landmark=(0.01, 0.0)):
    """A robot at the origin with a landmark estimated at ``landmark``: robot and landmark each
    known to 2-3 cm, uncorrelated."""
    cfg = FilterConfig(gate_prob=None, max_spread_to_range=max_spread_to_range)
    mean = np.array([0.0, 0.0, 0.0, *landmark])
    cov = np.diag([0.02**2, 0.02**2, 1e-4, 0.03**2, 0.03**2])
    return EkfSlam.from_prior(cfg, mean, cov, [5])


def test_a_sighting_from_within_the_landmarks_spread_is_not_fused():
    """A landmark estimated 1 cm away whose position relative to the robot spreads 4 cm: the
    robot may be on its far side, so the sighting's bearing says nothing the linearised model
    could use. It is left unfused and listed; without the check the same sighting pins the
    landmark's position relative to the robot to a fraction of a millimetre across the line of
    sight, while its error there is over twenty times that."""
    ob = Observation(0.03, 0.52, 5)  # the landmark truly at (0.026, 0.015)
    guarded = _beside_landmark(1.0)
    mean, cov = guarded.slam_state()
    res = guarded.update([ob])
    assert res.too_close == [0] and res.accepted == [] and res.rejected == [] and guarded.too_close == 1
    np.testing.assert_array_equal(guarded.slam_state()[0], mean)
    np.testing.assert_array_equal(guarded.slam_state()[1], cov)

    fused = _beside_landmark(None)
    res = fused.update([ob])
    assert res.accepted == [5] and res.too_close == []
    mean, cov = fused.slam_state()
    relative_y = np.array([0.0, -1.0, 0.0, 0.0, 1.0])  # across the line of sight the filter predicted
    sd = math.sqrt(relative_y @ cov @ relative_y)
    error = relative_y @ mean - 0.015
    assert sd < 0.0005 and abs(error) > 20 * sd, (sd, error)


def test_sightings_from_outside_the_spread_are_fused_and_the_scan_indices_of_the_rest_kept():
    """The same uncertainty 1 m away is well inside the linearisation: fused as without the
    check; in a scan with both, the close one's index in the scan is what is listed."""
    far = _beside_landmark(1.0, (1.0, 0.0))
    plain = _beside_landmark(None, (1.0, 0.0))
    ob = Observation(1.02, 0.01, 5)
    assert far.update([ob]).accepted == [5] and plain.update([ob]).accepted == [5]
    np.testing.assert_allclose(far.slam_state()[0], plain.slam_state()[0], rtol=0, atol=1e-15)

    cfg = FilterConfig(gate_prob=None, max_spread_to_range=1.0)
    mean = np.array([0.0, 0.0, 0.0, 2.0, 0.0, 0.01, 0.0, 0.0, 2.0])
    cov = np.diag([0.02**2, 0.02**2, 1e-4, *[0.03**2] * 6])
    ekf = EkfSlam.from_prior(cfg, mean, cov, [1, 2, 3])
    res = ekf.update([Observation(2.0, 0.0, 1), Observation(0.02, 0.3, 2), Observation(2.0, math.pi / 2, 3),
                      Observation(3.0, -0.5, 4)])
    assert res.too_close == [1] and res.accepted == [1, 3] and res.new_landmarks == [4]


def test_a_landmark_known_relative_to_a_lost_robot_is_fused_however_lost_both_are():
    """Robot and landmark each 1.4 m uncertain but moving together (after a long blind drive, say):
    the landmark is known to 1.4 cm relative to the robot, so a sighting 0.5 m away is fused; the
    spread that counts is the relative one, not the sum of the two."""
    cfg = FilterConfig(gate_prob=None, max_spread_to_range=1.0)
    cov = np.zeros((5, 5))
    cov[np.ix_([0, 1, 3, 4], [0, 1, 3, 4])] = np.kron([[1.0, 1.0], [1.0, 1.0001]], np.eye(2))
    cov[2, 2] = 1e-4
    ekf = EkfSlam.from_prior(cfg, np.array([0.0, 0.0, 0.0, 0.5, 0.0]), cov, [5])
    res = ekf.update([Observation(0.51, 0.01, 5)])
    assert res.accepted == [5] and res.too_close == [] and ekf.too_close == 0


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_a_spread_to_range_limit_must_be_positive(bad):
    with pytest.raises(ValueError, match="max_spread_to_range"):
        EkfSlam(FilterConfig(max_spread_to_range=bad))


@pytest.mark.slow
def test_leaving_sightings_from_within_the_spread_unfused_keeps_a_map_driven_over_consistent():
    """Sixty landmarks in 10 x 10 m (two of them 2.3 cm apart in one of these worlds), odometry
    noise four times the ring's: the robot drives within a centimetre of landmarks. With
    sightings from within a landmark's spread left unfused (``max_spread_to_range = 1``) the
    default estimator's map NEES per dof over the runs lies in its 95% band; with every sighting
    fused (the default setting, 0) the same runs' map is overconfident, the close pair's relative
    position held to a millimetre while centimetres off."""
    runs, steps = 10, 1500
    noise = dict(v_std=0.2, omega_std=0.08, range_std=0.1, bearing_std=0.02, gate_prob=None)
    configs = {"unfused": filter_config(Estimator(**noise, max_spread_to_range=1.0)),
               "all": filter_config(Estimator(**noise))}
    out = consistency_runs(range(runs), steps, configs, world=WORLDS["dense"])
    dof = sum(r["unfused"]["map_dof"] for r in out)
    mlo, mhi = chi2_bounds(1, dof)
    per_dof = {name: sum(r[name]["map_nees"] for r in out) / dof for name in configs}
    assert mlo <= per_dof["unfused"] <= mhi, (per_dof, mlo, mhi)
    assert per_dof["all"] > 2 * mhi, per_dof
