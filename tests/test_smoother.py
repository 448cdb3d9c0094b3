"""The batch smoother: its Jacobians, normal equations and marginals against independent numerical
versions, its minimum on noise-free data, its consistency and gain over the filter in a seeded
Monte Carlo, its outlier gate, and ``zslam smooth`` on a logged run."""

import math

import numpy as np
import pytest

from nodes.inprocess import generate_inputs
from nodes.mcapwriter import McapRecorder
from schemas import Keys, MapEstimate, PoseEstimate, decode
from slamcore import EkfSlam, FilterConfig, Observation, motion, motion_jacobians, observe, smoother
from slamcore.angles import wrap_angle
from slamcore.models import motion_increment, motion_jacobian_entries
from slamcore.simulation import LOOP_COMMANDS, command_at, sightings_of, simulated_run
from slamcore.smoother import (
    Controls,
    Problem,
    Sightings,
    _Chain,
    keyframe_odometry,
    marginal_covariances,
    odometry_information,
    smooth,
    solve_normal_equations,
    solve_step,
    step_covariance,
)
from tests.helpers import SMALL_SCENARIO, record_run
from zslam.evaluate import Evaluation
from zslam.logread import read_log
from zslam.replay import ReplayInputs
from zslam.smooth import smooth_log

V_STD, W_STD, R_STD, B_STD = 0.05, 0.03, 0.05, 0.01


def test_the_motion_model_on_arrays_agrees_with_it_on_floats():
    """The smoother runs slamcore.models' one motion model on arrays of controls: the stacked
    Jacobians, the body-frame increment and F_u at the start frame equal the scalar path's."""
    rng = np.random.default_rng(0)
    v = rng.uniform(-1, 2, 50)
    w = np.r_[rng.uniform(-2, 2, 45), [0.0, 1e-9, -1e-5, 1e-3, 5e-3]]
    dt = rng.uniform(1e-4, 0.5, 50)
    poses = rng.uniform(-3, 3, (50, 3))
    fx, fu = motion_jacobians(poses, v, w, dt)
    dx, dy, dth = motion_increment(v, w, dt)
    fu0 = motion_jacobian_entries(0.0, v, w, dt)[2:]  # F_u at the start frame, as step_covariance takes it
    for k in range(50):
        fx_k, fu_k = motion_jacobians(poses[k], v[k], w[k], dt[k])
        np.testing.assert_allclose(fx[k], fx_k, atol=1e-12)
        np.testing.assert_allclose(fu[k], fu_k, atol=1e-12)
        fu0_k = motion_jacobians((0.0, 0.0, 0.0), v[k], w[k], dt[k])[1]
        np.testing.assert_allclose([f[k] for f in fu0], fu0_k[:2].ravel(), atol=1e-12)
        np.testing.assert_allclose([dx[k], dy[k], dth[k]], motion((0.0, 0.0, 0.0), v[k], w[k], dt[k]), atol=1e-12)


def test_the_step_covariance_is_the_control_noise_through_f_u_and_its_information_its_inverse():
    """Each step's covariance is F_u diag(v_var, omega_var) F_u^T plus the floors and the pose
    noise, from the stacked Jacobians; the odometry information inverts it, also for a robot
    standing still, whose steps are only the micrometre floor tight (eigenvalues 1e12 apart)."""
    rng = np.random.default_rng(4)
    n = 40
    still = np.arange(n) % 4 == 0
    v, w = np.where(still, 0.0, rng.uniform(-1, 2, n)), np.where(still, 0.0, rng.uniform(-2, 2, n))
    v_std, w_std = np.where(still, 0.0, rng.uniform(0.01, 0.1, n)), np.where(still, 0.0, rng.uniform(0.01, 0.1, n))
    controls = Controls(v, w, rng.uniform(1e-3, 0.2, n), v_std, w_std)
    fu = motion_jacobians(np.zeros((n, 3)), v, w, controls.dt)[1]
    for noise in (None, (0.01, 0.02, 0.003)):
        q = step_covariance(controls, noise)
        info = odometry_information(controls, noise)
        for k in range(n):
            expect = fu[k] @ np.diag([v_std[k] ** 2, w_std[k] ** 2]) @ fu[k].T
            xy = (smoother.SLIP * v_std[k] * controls.dt[k]) ** 2 + smoother.MIN_STD ** 2
            expect += np.diag(np.array([xy, xy, smoother.MIN_STD ** 2]) + (np.square(noise) if noise else 0.0))
            np.testing.assert_allclose(q[k], expect, rtol=1e-12, atol=1e-30)
            # the inverse, in the matrix's own metric (relative to its smallest eigenvalue)
            np.testing.assert_allclose(info[k] @ q[k], np.eye(3), atol=1e-9)
            np.testing.assert_allclose(info[k], info[k].T, rtol=1e-12)


def _random_problem(rng, n_controls=6, n_landmarks=2):
    controls = Controls(rng.uniform(0.2, 1.0, n_controls), rng.uniform(-0.8, 0.8, n_controls),
                        rng.uniform(0.05, 0.3, n_controls), np.full(n_controls, V_STD), np.full(n_controls, W_STD))
    poses = [np.array([0.0, 0.0, 0.2])]
    for k in range(n_controls):
        poses.append(motion(poses[-1], controls.v[k], controls.omega[k], controls.dt[k]) + rng.normal(0, 0.02, 3))
    poses = np.array(poses)
    lms = rng.uniform(-1, 4, (n_landmarks, 2)) + [1.0, 0.0]
    rows = [(k, j, *observe(poses[k], lms[j]) + rng.normal(0, [0.05, 0.02]))
            for k in range(n_controls + 1) for j in range(n_landmarks) if rng.uniform() < 0.7]
    rows += [(0, j, *observe(poses[0], lms[j])) for j in range(n_landmarks)]  # every landmark seen
    s = np.array(rows)
    sightings = Sightings(s[:, 0].astype(int), 10 + s[:, 1].astype(int), s[:, 2], s[:, 3],
                          np.full(len(s), R_STD), np.full(len(s), B_STD))
    prob = Problem((0.0, 0.0, 0.2), (0.01, 0.01, 0.01), controls, sightings, [10 + j for j in range(n_landmarks)],
                    lms + 0.1)
    return prob, poses, lms


def _whitened_residuals(prob, w_odom, x, n):
    """Every residual, whitened, computed independently from slamcore.models."""
    poses, lms = x[:3 * n].reshape(n, 3), x[3 * n:].reshape(-1, 2)
    out = []
    e0 = poses[0] - prob.prior
    e0[2] = wrap_angle(e0[2])
    out.append(np.sqrt(prob.prior_w) * e0)
    u = prob.u
    for k in range(n - 1):
        f = motion(poses[k], u.v[k], u.omega[k], u.dt[k])
        c, s = math.cos(poses[k, 2]), math.sin(poses[k, 2])
        d = poses[k + 1, :2] - f[:2]
        e = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], wrap_angle(poses[k + 1, 2] - f[2])])
        out.append(np.linalg.cholesky(w_odom[k]).T @ e)
    for i in range(len(prob.lm)):
        z = observe(poses[prob.z.node[i]], lms[prob.lm[i]])
        e = np.array([z[0] - prob.z.range[i], wrap_angle(z[1] - prob.z.bearing[i])])
        out.append(np.sqrt(prob.rw[i]) * e)
    out.append(math.sqrt(prob.lm_prior_w) * (lms - prob.lm_prior).ravel())
    return np.concatenate(out)


def _dense(diag, upper, B, C):
    n = len(diag)
    A = np.zeros((3 * n, 3 * n))
    for k in range(n):
        A[3 * k:3 * k + 3, 3 * k:3 * k + 3] = diag[k]
    for k in range(n - 1):
        A[3 * k:3 * k + 3, 3 * k + 3:3 * k + 6] = upper[k]
        A[3 * k + 3:3 * k + 6, 3 * k:3 * k + 3] = upper[k].T
    B = B.toarray()
    return np.block([[A, B], [B.T, C]])


def test_normal_equations_match_numerical_jacobians_of_independent_residuals():
    rng = np.random.default_rng(1)
    prob, poses, lms = _random_problem(rng)
    w_odom = odometry_information(prob.u)
    n = len(poses)
    x = np.r_[poses.ravel(), lms.ravel()]
    r = _whitened_residuals(prob, w_odom, x, n)
    J = np.zeros((len(r), len(x)))
    for i in range(len(x)):
        h = np.zeros(len(x))
        h[i] = 1e-6
        J[:, i] = (_whitened_residuals(prob, w_odom, x + h, n) - _whitened_residuals(prob, w_odom, x - h, n)) / 2e-6
    diag, upper, bp, B, C, bl = prob.system(poses, lms, w_odom)
    H = _dense(diag, upper, B, C)
    scale = np.abs(J.T @ J).max()
    np.testing.assert_allclose(H, J.T @ J, atol=1e-6 * scale)
    np.testing.assert_allclose(np.r_[bp.ravel(), bl.ravel()], -J.T @ r, atol=1e-6 * np.abs(J.T @ r).max())
    assert prob.cost(poses, lms, w_odom) == pytest.approx(r @ r, rel=1e-12)


def test_step_and_marginal_covariances_equal_the_dense_solution(monkeypatch):
    rng = np.random.default_rng(2)
    prob, poses, lms = _random_problem(rng, n_controls=15, n_landmarks=3)
    w_odom = odometry_information(prob.u)
    diag, upper, bp, B, C, bl = prob.system(poses, lms, w_odom)
    dp, dl, (chol, Y, S) = solve_normal_equations(diag, upper, bp, B, C, bl)
    H = _dense(diag, upper, B, C)
    dense = np.linalg.solve(H, np.r_[bp.ravel(), bl.ravel()])
    np.testing.assert_allclose(np.r_[dp.ravel(), dl.ravel()], dense, rtol=1e-8, atol=1e-12)
    for sparse_above in (0, 64):  # the sparse LU and the Schur complement for the steps
        monkeypatch.setattr(smoother, "SPARSE_STEP_ABOVE", sparse_above)
        dp, dl = solve_step(diag, upper, bp, B, C, bl)
        np.testing.assert_allclose(np.r_[dp.ravel(), dl.ravel()], dense, rtol=1e-8, atol=1e-12)
    pose_covs, lm_covs = marginal_covariances(diag, upper, chol, Y, S)
    Hinv = np.linalg.inv(H)
    n = len(poses)
    for k in range(n):
        np.testing.assert_allclose(pose_covs[k], Hinv[3 * k:3 * k + 3, 3 * k:3 * k + 3], rtol=1e-7, atol=1e-14)
    for j in range(len(lm_covs)):
        i = 3 * n + 2 * j
        np.testing.assert_allclose(lm_covs[j], Hinv[i:i + 2, i:i + 2], rtol=1e-7, atol=1e-14)
    # the joint covariance of the last pose and the map, cross terms included
    end = [*range(3 * n - 3, 3 * n), *range(3 * n, len(H))]
    np.testing.assert_allclose(smoother._end_covariance(pose_covs[-1], Y, S), Hinv[np.ix_(end, end)], rtol=1e-7,
                               atol=1e-14)


def _simulate(rng, steps=300, dt=0.1):
    """A seeded run past 12 landmarks: controls, sightings (node, id, r, b), true poses, landmarks."""
    return simulated_run(rng, steps, dt, V_STD, W_STD, R_STD, B_STD)


def _filter(controls, rows, config=None):
    """The EKF (FEJ, this file's noise, unless ``config``) over the same data: its pose after
    every control, and the filter at the end."""
    ekf = EkfSlam(config or FilterConfig(v_std=V_STD, omega_std=W_STD, range_std=R_STD, bearing_std=B_STD,
                                         first_estimate_jacobians=True))
    poses, by_node = [ekf.pose.copy()], {}
    for node, lid, r, b in rows:
        by_node.setdefault(node, []).append(Observation(r, b, int(lid)))
    for k in range(len(controls.v)):
        ekf.predict(controls.v[k], controls.omega[k], controls.dt[k])
        if k + 1 in by_node:
            ekf.update(by_node[k + 1])
        poses.append(ekf.pose.copy())
    return np.array(poses), ekf


def _map(ekf) -> dict:
    return {lid: ekf.landmark(lid)[0] for lid in ekf.landmark_ids}


def _smooth(controls, rows, init_poses, init_map, **kw):
    return smooth((0.0, 0.0, 0.0), (1e-3, 1e-3, 1e-3), controls, sightings_of(rows, R_STD, B_STD), init_poses,
                  init_map, **kw)


def test_noise_free_data_is_solved_exactly_from_a_perturbed_start():
    rng = np.random.default_rng(3)
    controls, rows, truth, lms = _simulate(rng, steps=150)
    commanded = np.array([command_at(LOOP_COMMANDS, k * 0.1, True) for k in range(150)])
    exact = Controls(commanded[:, 0], commanded[:, 1], controls.dt, controls.v_std, controls.omega_std)
    exact_rows = [(node, lid, *observe(truth[node], lms[lid])) for node, lid, _, _ in rows]
    init = truth + rng.normal(0, [0.2, 0.2, 0.05], truth.shape)
    res = _smooth(exact, exact_rows, init, {lid: lms[lid] + 0.3 for lid in {r[1] for r in rows}})
    np.testing.assert_allclose(res.poses, truth, atol=1e-6)
    np.testing.assert_allclose(res.landmarks, lms[res.landmark_ids], atol=1e-6)
    assert res.cost < 1e-5 and not res.outliers.any()  # left: the kilometre-wide landmark priors
    assert res.converged
    cut_short = _smooth(exact, exact_rows, init, {lid: lms[lid] + 0.3 for lid in {r[1] for r in rows}},
                        max_iterations=1)
    assert not cut_short.converged and cut_short.cost > res.cost


@pytest.mark.slow
def test_monte_carlo_smoothed_poses_are_consistent_and_better_than_the_filter():
    runs, nees, ate_filter, ate_smooth = 100, [], [], []
    for seed in range(runs):
        rng = np.random.default_rng(100 + seed)
        controls, rows, truth, lms = _simulate(rng)
        fposes, ekf = _filter(controls, rows)
        res = _smooth(controls, rows, fposes, _map(ekf))
        err = res.poses - truth
        err[:, 2] = [wrap_angle(a) for a in err[:, 2]]
        nees.append(np.einsum("ni,ni->n", err, np.linalg.solve(res.pose_covs, err[:, :, None])[:, :, 0]))
        ate_smooth.append(np.sqrt(np.mean(np.sum(err[:, :2] ** 2, 1))))
        ate_filter.append(np.sqrt(np.mean(np.sum((fposes - truth)[:, :2] ** 2, 1))))
    # a run's errors are correlated along its trajectory, so its mean NEES varies a lot from run to
    # run; consistent means the mean over runs is 3 within its own standard error
    per_run = np.array([n.mean() for n in nees])
    se = per_run.std(ddof=1) / math.sqrt(runs)
    assert se < 0.4 and abs(per_run.mean() - 3.0) < 3 * se, (per_run.mean(), se)
    # the smoother uses every sighting for every pose, the filter only the earlier ones
    assert np.mean(ate_smooth) < 0.9 * np.mean(ate_filter)
    assert np.mean(np.array(ate_smooth) < np.array(ate_filter)) > 0.6


def test_a_gross_outlier_is_gated_out_and_changes_nothing():
    rng = np.random.default_rng(4)
    controls, rows, _, _ = _simulate(rng, steps=200)
    fposes, ekf = _filter(controls, rows)
    fmap = _map(ekf)
    bad = len(rows) // 2
    node, lid, r, b = rows[bad]
    with_outlier = rows[:bad] + [(node, lid, r + 1.5, b - 0.5)] + rows[bad:]
    # both solved to the optimum (a tight tolerance), which the outlier must not move
    res = _smooth(controls, with_outlier, fposes, fmap, relative_decrease=1e-10)
    clean = _smooth(controls, rows, fposes, fmap, relative_decrease=1e-10)
    assert np.flatnonzero(res.outliers).tolist() == [bad] and res.converged
    assert not clean.outliers.any()
    np.testing.assert_allclose(res.poses, clean.poses, atol=1e-4)


@pytest.mark.parametrize("association", ["known", "jcbb"])
def test_zslam_smooth_writes_one_smoothed_estimate_per_filter_estimate(tmp_path, association):
    keys = Keys("smooth")
    scenario_file = tmp_path / "loop.toml"
    extra = "" if association == "known" else '[sensor]\nunknown_ids = true\n[estimator]\nassociation = "jcbb"\n'
    scenario_file.write_text(SMALL_SCENARIO.replace("duration = 12.0", "duration = 45.0") + extra)
    from schemas.scenario import load_scenario

    scenario, text = load_scenario(scenario_file)
    log = tmp_path / "run.mcap"
    record_run(log, scenario, keys, {"scenario_toml": text})
    summaries = [smooth_log(ReplayInputs(log), tmp_path / f"s{i}.mcap") for i in range(2)]
    assert summaries[0]["poses"] > 400 and summaries[0]["landmarks"] == 15

    def estimates(path):
        c = read_log(path)
        return [d for t, _, _, d in c.messages if t == keys.estimate_pose]

    filtered = [decode(PoseEstimate, d) for d in estimates(log)]
    smoothed = [decode(PoseEstimate, d) for d in estimates(tmp_path / "s0.mcap")]
    assert [(p.stamp_ns, p.seq, p.input_seq) for p in smoothed] == [(p.stamp_ns, p.seq, p.input_seq) for p in filtered]
    assert estimates(tmp_path / "s0.mcap") == estimates(tmp_path / "s1.mcap")  # deterministic
    maps = [decode(MapEstimate, d) for t, _, _, d in read_log(tmp_path / "s0.mcap").messages
            if t == keys.estimate_map]
    assert len(maps) == 1 and len(maps[0].landmarks) == 15
    before, after = Evaluation(log).report(), Evaluation(tmp_path / "s0.mcap").report()
    assert after["ate_rmse_m"] < before["ate_rmse_m"]
    # not the map: the filter's final map uses every sighting too (on the 100 seeded runs of the
    # Monte-Carlo test above the smoother's map was the closer on 43), but the objective is lower,
    # and not by gating sightings out
    assert summaries[0]["cost"] < summaries[0]["initial_cost"]
    assert summaries[0]["outliers"] <= 0.01 * summaries[0]["sightings"], summaries[0]
    assert after["nees_within_95_percent"] > 0.8


def test_a_log_cut_short_is_smoothed_up_to_the_cut(tmp_path):
    keys = Keys("cut")
    scenario_file = tmp_path / "loop.toml"
    scenario_file.write_text(SMALL_SCENARIO.replace("duration = 12.0", "duration = 45.0"))
    from schemas.scenario import load_scenario

    scenario, text = load_scenario(scenario_file)
    log = tmp_path / "run.mcap"
    rec = McapRecorder(log, keys, {"scenario_toml": text})
    for k, d in generate_inputs(scenario, keys):
        rec.write(k, d)
        rec.flush()  # many small chunks, so the cut leaves most of them readable
    rec.finish()
    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    inputs = ReplayInputs(cut)
    assert not inputs.source_complete and 0 < len(inputs.events)
    odom = sum(1 for stream, _ in inputs.events if stream == "odom")
    summary = smooth_log(inputs, tmp_path / "s.mcap")
    smoothed = [decode(PoseEstimate, d) for t, _, _, d in read_log(tmp_path / "s.mcap").messages
                if t == keys.estimate_pose]
    assert len(smoothed) == len(inputs.events) and summary["poses"] == odom + 1


def test_the_last_pose_and_the_map_agree_with_the_filter_when_the_problem_is_nearly_linear():
    """At the end of a run the smoothed marginals and the EKF's posterior are the same Gaussian
    (exactly so for a linear problem): two independent derivations checked against each other."""
    rng = np.random.default_rng(5)
    v_std, w_std, r_std, b_std, q = 1e-3, 1e-3, 1e-3, 1e-4, (2e-3, 2e-3, 1e-3)
    controls, rows, _, _ = simulated_run(rng, 120, 0.1, v_std, w_std, r_std, b_std)
    poses, ekf = _filter(controls, rows, FilterConfig(v_std=v_std, omega_std=w_std, range_std=r_std,
                                                      bearing_std=b_std, pose_noise_std=q))
    sightings = sightings_of(rows, r_std, b_std)
    res = smooth((0.0, 0.0, 0.0), (1e-3, 1e-3, 1e-3), controls, sightings, poses, _map(ekf), pose_noise_std=q)
    assert res.converged and not res.outliers.any()

    def apart(a, b, cov):  # the two means, in sigmas of the filter's estimate
        d = a - b
        return math.sqrt(d @ np.linalg.solve(cov, d))

    assert apart(res.poses[-1], ekf.pose, ekf.pose_cov) < 0.02
    np.testing.assert_allclose(res.pose_covs[-1], ekf.pose_cov, rtol=0.01, atol=1e-3 * np.abs(ekf.pose_cov).max())
    for i, lid in enumerate(res.landmark_ids):
        mean, cov = ekf.landmark(lid)
        assert apart(res.landmarks[i], mean, cov) < 0.02
        np.testing.assert_allclose(res.landmark_covs[i], cov, rtol=0.01, atol=1e-3 * np.abs(cov).max())


def test_without_sightings_the_smoother_is_dead_reckoning_with_the_filters_covariance():
    rng = np.random.default_rng(6)
    q = (0.01, 0.01, 0.01)
    controls = Controls(rng.uniform(0.5, 1.0, 40), rng.uniform(-0.5, 0.5, 40), np.full(40, 0.1),
                        np.full(40, V_STD), np.full(40, W_STD))
    ekf = EkfSlam(FilterConfig(v_std=V_STD, omega_std=W_STD, pose_noise_std=q, initial_pose_std=(1e-3,) * 3))
    for k in range(40):
        ekf.predict(controls.v[k], controls.omega[k], 0.1)
    res = smooth((0.0, 0.0, 0.0), (1e-3,) * 3, controls, sightings_of([], R_STD, B_STD), np.zeros((41, 3)), {},
                 pose_noise_std=q)
    assert res.converged and len(res.landmark_ids) == 0
    np.testing.assert_allclose(res.poses[-1], ekf.pose, atol=1e-9)
    np.testing.assert_allclose(res.pose_covs[-1], ekf.pose_cov, rtol=0.01, atol=1e-3 * np.abs(ekf.pose_cov).max())


def test_sightings_from_the_first_pose_alone_place_the_landmark():
    none = np.zeros(0)
    z = observe((0.0, 0.0, 0.0), (3.0, 1.0))
    res = smooth((0.0, 0.0, 0.0), (1e-3,) * 3, Controls(none, none, none, none, none),
                 sightings_of([(0, 7, *z)], R_STD, B_STD), np.zeros((1, 3)), {7: (2.5, 1.5)})
    assert res.converged and res.landmark_ids == [7]
    np.testing.assert_allclose(res.landmarks[0], (3.0, 1.0), atol=1e-6)


def _chain_controls(rng, n):
    return Controls(rng.uniform(0.0, 1.0, n), rng.uniform(-1.0, 1.0, n), rng.uniform(0.01, 0.1, n),
                    np.full(n, V_STD), np.full(n, W_STD))


def _dense_chain(controls, a, b, pose_noise_std):
    """Step by step, as the filter propagates: the relative poses of nodes a+1..b in the frame of
    node a and the Jacobian of all of them to every step's noise (its own frame)."""
    q = step_covariance(controls, pose_noise_std)
    dx, dy, dth = motion_increment(controls.v, controls.omega, controls.dt)
    poses, p = [], np.zeros(3)
    for i in range(a, b):
        c, s = math.cos(p[2]), math.sin(p[2])
        p = p + [c * dx[i] - s * dy[i], s * dx[i] + c * dy[i], dth[i]]
        poses.append(p.copy())
    L = b - a
    J = np.zeros((3 * L, 3 * L))  # d node_(a+1+j) / d noise of step a+i
    for j in range(L):
        for i in range(j + 1):
            start = np.zeros(3) if i == 0 else poses[i - 1]
            c, s = math.cos(start[2]), math.sin(start[2])
            G = np.eye(3)
            G[:2, :2] = [[c, -s], [s, c]]
            G[0, 2], G[1, 2] = -(poses[j][1] - poses[i][1]), poses[j][0] - poses[i][0]
            J[3 * j:3 * j + 3, 3 * i:3 * i + 3] = G
    Q = np.zeros((3 * L, 3 * L))
    for i in range(L):
        Q[3 * i:3 * i + 3, 3 * i:3 * i + 3] = q[a + i]
    return np.array(poses), J @ Q @ J.T


def test_keyframe_odometry_is_the_step_by_step_propagation_and_the_bridge_its_conditional_mean():
    """Composed keyframe factors equal the relative pose and covariance propagated step by step
    (the filter's F P F^T + F_u Q F_u^T), and the poses between solved keyframes are the chain's
    conditional mean given both ends, computed densely."""
    rng = np.random.default_rng(3)
    controls = _chain_controls(rng, 40)
    keys = np.array([0, 7, 8, 20, 33, 40])
    noise = (0.01, 0.01, 0.001)
    increments, covs = keyframe_odometry(controls, keys, noise)
    key_poses = rng.normal(0, 1.0, (len(keys), 3))
    bridged = _Chain(controls, keys, noise).bridge(key_poses)
    np.testing.assert_allclose(bridged[keys], np.c_[key_poses[:, :2], [wrap_angle(t) for t in key_poses[:, 2]]],
                               atol=1e-12)
    for k, (a, b) in enumerate(zip(keys[:-1], keys[1:])):
        rel, cov = _dense_chain(controls, a, b, noise)
        np.testing.assert_allclose(increments[k], [*rel[-1, :2], wrap_angle(rel[-1, 2])], atol=1e-12)
        np.testing.assert_allclose(covs[k], cov[-3:, -3:], rtol=1e-10, atol=1e-15)
        # the conditional mean of the nodes between, given the end's relative pose
        pa, pb = key_poses[k], key_poses[k + 1]
        c, s = math.cos(pa[2]), math.sin(pa[2])
        d = pb[:2] - pa[:2]
        observed = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], pb[2] - pa[2]])
        miss = observed - rel[-1]
        miss[2] = wrap_angle(miss[2])
        mean = rel.ravel() + cov[:, -3:] @ np.linalg.solve(cov[-3:, -3:], miss)
        for j in range(b - a - 1):
            r = mean[3 * j:3 * j + 3]
            expect = [pa[0] + c * r[0] - s * r[1], pa[1] + s * r[0] + c * r[1], wrap_angle(pa[2] + r[2])]
            np.testing.assert_allclose(bridged[a + 1 + j], expect, atol=1e-10)


def test_keyframes_give_the_full_problems_answer():
    """Smoothing on keyframes, with the nodes between them bridged, agrees with the full problem
    (an odometry factor per control) to well under the noise: poses, map and marginals."""
    rng = np.random.default_rng(8)
    controls, rows, truth, lms = simulated_run(rng, 3000, 0.05, V_STD, W_STD, R_STD, B_STD, scan_every=10)
    sightings = sightings_of(rows, R_STD, B_STD)
    init = truth + rng.normal(0, [0.05, 0.05, 0.01], truth.shape)
    init_map = {i: lms[i] + 0.05 for i in range(len(lms))}
    full = smooth((0.0, 0.0, 0.0), (1e-3, 1e-3, 1e-3), controls, sightings, init, init_map, keyframes=False)
    fast = smooth((0.0, 0.0, 0.0), (1e-3, 1e-3, 1e-3), controls, sightings, init, init_map)
    assert full.converged and fast.converged
    d = np.hypot(*(fast.poses[:, :2] - full.poses[:, :2]).T)
    err_full = np.hypot(*(full.poses[:, :2] - truth[:, :2]).T)
    assert np.sqrt(np.mean(d ** 2)) < 0.05 * np.sqrt(np.mean(err_full ** 2))
    np.testing.assert_allclose(fast.landmarks, full.landmarks, atol=2e-3)
    scale = np.abs(full.pose_covs).max(axis=(1, 2))
    assert np.all(np.abs(fast.pose_covs - full.pose_covs).max(axis=(1, 2)) <= 1e-3 * scale)
    assert fast.cost == pytest.approx(full.cost, rel=1e-3)


def test_keyframe_marginals_equal_the_full_problems_at_the_same_poses():
    """With the chain linearised at the poses of every node (as the full problem's odometry
    factors are), the keyframe problem's marginals, carried to the nodes between by the bridge,
    are the dense inverse of the full problem's information matrix there: every pose block, the
    landmark blocks, and the keyframe problem's blocks of consecutive keys. Along the odometry's
    own dead reckoning too, where the chain is linearised by default."""
    rng = np.random.default_rng(5)
    n = 40
    controls = _chain_controls(rng, n)
    keys = np.array([0, 7, 8, 20, 33, 40])  # sightings only from these: the nodes between are chain only
    reckoned = [np.zeros(3)]
    for k in range(n):
        reckoned.append(motion(reckoned[-1], controls.v[k], controls.omega[k], controls.dt[k]))
    reckoned = np.array(reckoned)
    lms = rng.uniform(-3.0, 3.0, (3, 2))
    rows = []
    for node in keys[1:]:
        for j, m in enumerate(lms):
            r, b = observe(reckoned[node], m)
            rows.append((node, j, r + rng.normal(0, R_STD), b + rng.normal(0, B_STD)))
    node, lid, rng_, brg = (np.array(c) for c in zip(*rows))
    stds = np.full(len(node), R_STD), np.full(len(node), B_STD)
    prior = ((0.0, 0.0, 0.0), (1e-3, 1e-3, 1e-3))
    full = Problem(*prior, controls, Sightings(node, lid, rng_, brg, *stds), [0, 1, 2], lms)
    key_sightings = Sightings(np.searchsorted(keys, node), lid, rng_, brg, *stds)
    bent = reckoned + rng.normal(0, [0.05, 0.05, 0.05], reckoned.shape)
    for poses, chain in ((bent, _Chain(controls, keys, at=bent)), (reckoned, _Chain(controls, keys))):
        d, u, _, B, C, _ = full.system(poses, lms, odometry_information(controls))
        full_inv = np.linalg.inv(_dense(d, u, B, C))
        increments, covs = chain.factors()
        kp = Problem(*prior, None, key_sightings, [0, 1, 2], lms, increments)
        d, u, bp, B, C, bl = kp.system(poses[keys], lms, np.linalg.inv(covs))
        *_, (chol, Y, S) = solve_normal_equations(d, u, bp, B, C, bl)
        key_covs, lm_covs, cross = marginal_covariances(d, u, chol, Y, S, cross=True)
        key_inv = np.linalg.inv(_dense(d, u, B, C))
        for k in range(len(keys) - 1):
            np.testing.assert_allclose(cross[k], key_inv[3 * k:3 * k + 3, 3 * k + 3:3 * k + 6], rtol=1e-7,
                                       atol=1e-14)
        node_covs = chain.marginals(poses[keys], key_covs, cross)
        for j in range(n + 1):
            block = full_inv[3 * j:3 * j + 3, 3 * j:3 * j + 3]
            np.testing.assert_allclose(node_covs[j], block, rtol=1e-6, atol=1e-9 * np.abs(block).max())
        for j in range(len(lms)):
            i = 3 * (n + 1) + 2 * j
            np.testing.assert_allclose(lm_covs[j], full_inv[i:i + 2, i:i + 2], rtol=1e-6)


def test_levenberg_marquardt_keeps_gauss_newtons_pace_on_stiff_odometry():
    """A robot that stands still has odometry factors a micrometre tight (MIN_STD). Damping that
    scales each diagonal entry must not hold back the steps that move such a stretch as a whole:
    from the same start, Levenberg-Marquardt reaches undamped Gauss-Newton's cost in as many
    iterations (one more to see that it has)."""
    rng = np.random.default_rng(11)
    n, dt = 300, 0.1
    v = np.where((np.arange(n) // 60) % 2 == 0, 0.4, 0.0)  # driving and standing still in turns
    omega = np.where(v > 0, 0.25, 0.0)
    still = v == 0  # a calibrated robot's noise while it stands still: none (the MIN_STD floor)
    controls = Controls(v, omega, np.full(n, dt), np.where(still, 0.0, V_STD), np.where(still, 0.0, W_STD))
    truth = [np.zeros(3)]
    for k in range(n):
        truth.append(motion(truth[-1], v[k], omega[k], dt))
    truth = np.array(truth)
    lms = np.array([[2.0, 1.0], [4.0, 3.0], [1.0, 4.0], [-1.0, 2.0], [3.0, -1.0]])
    rows = [(k, j, *(observe(truth[k], m) + rng.normal(0, [R_STD, B_STD])))
            for k in range(0, n + 1, 5) for j, m in enumerate(lms)]
    sightings = sightings_of(rows, R_STD, B_STD)
    init = truth + rng.normal(0, [0.1, 0.1, 0.05], truth.shape)
    init_map = {j: m + rng.normal(0, 0.2, 2) for j, m in enumerate(lms)}
    prior = ((0.0, 0.0, 0.0), (1e-3, 1e-3, 1e-3))
    res = smooth(*prior, controls, sightings, init, init_map, gate_prob=None, keyframes=False)
    assert res.converged
    prob = Problem(*prior, controls, sightings, list(range(len(lms))), np.array([init_map[j] for j in range(len(lms))]))
    w = odometry_information(controls)
    poses, marks = init.copy(), prob.lm_prior.copy()
    costs = [prob.cost(poses, marks, w)]
    while len(costs) < 30 and (len(costs) < 2 or costs[-2] - costs[-1] > 1e-6 * costs[-1]):
        dp, dl = solve_step(*prob.system(poses, marks, w))
        poses, marks = poses + dp, marks + dl
        poses[:, 2] = [wrap_angle(t) for t in poses[:, 2]]
        costs.append(prob.cost(poses, marks, w))
    assert res.cost == pytest.approx(costs[-1], rel=1e-6)
    assert res.iterations <= len(costs)  # Gauss-Newton's steps, and one to see the cost stop falling
