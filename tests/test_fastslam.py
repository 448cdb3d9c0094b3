"""FastSLAM 2.0: the copy-on-write maps, the proposal and weights against a direct computation,
resampling, the exact noise-free limit, the EKF limit as particles grow, unknown association, and
the estimator's contracts (determinism, stats, method selection)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import multivariate_normal

from nodes.inprocess import generate_inputs, run_estimator
from schemas import Keys, MapEstimate, ParticleFilterStats, Pose2D, PoseEstimate, decode
from schemas.errors import ScenarioError
from schemas.scenario import with_estimator
from slamcore import EkfSlam, FilterConfig, Observation, observe
from slamcore.fastslam import FastSlam2, ParticleConfig, UnknownAssociation, _Prediction
from slamcore.forest import FANOUT, LandmarkForest
from slamcore.models import motion
from tests.helpers import small_scenario

KEYS = Keys("t")


# -- the copy-on-write maps -------------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["write", "remove", "resample"]),
                          st.lists(st.tuples(st.integers(0, 4), st.integers(0, 3 * FANOUT * FANOUT)),
                                   min_size=1, max_size=6),
                          st.lists(st.integers(0, 4), min_size=5, max_size=5)),
                max_size=40))
def test_forest_behaves_as_independent_maps_under_writes_removals_and_resampling(ops):
    """Against a model with one dict per particle: every read equals the model, through tree
    growth (slots past FANOUT^2), collections (a tiny pool) and resampling with shared subtrees."""
    forest = LandmarkForest(5, capacity=4)
    model = [{} for _ in range(5)]
    for n, (op, pairs, parents) in enumerate(ops):
        particle = np.array([p for p, _ in pairs])
        slot = np.array([s for _, s in pairs])
        if op == "write":
            mean = np.array([[n, i] for i in range(len(pairs))], dtype=float)
            cov = np.tile(np.eye(2) * (n + 1), (len(pairs), 1, 1))
            forest.write(particle, slot, mean, cov, np.full(len(pairs), n), np.arange(len(pairs)))
            for i, (p, s) in enumerate(pairs):
                model[p][s] = (mean[i], cov[i], n, i)
        elif op == "remove":
            forest.remove(particle, slot)
            for p, s in pairs:
                model[p].pop(s, None)
        else:
            forest.resample(np.array(parents))
            model = [dict(model[i]) for i in parents]
    slots = np.arange(forest.slots if ops else 1)
    rec = forest.find(np.broadcast_to(slots, (5, len(slots))))
    for p in range(5):
        for s in slots:
            if s in model[p]:
                mean, cov, seen, missed = model[p][s]
                r = rec[p, s]
                assert r >= 0
                assert np.array_equal(forest.mean[r], mean) and np.array_equal(forest.cov[r], cov)
                assert forest.seen[r] == seen and forest.missed[r] == missed
            else:
                assert rec[p, s] == -1


def test_resampling_shares_maps_and_an_update_copies_only_its_path():
    forest = LandmarkForest(100)
    n = FANOUT * FANOUT  # two levels
    pi, si = np.repeat(np.arange(100), n), np.tile(np.arange(n), 100)
    forest.write(pi, si, np.zeros((len(pi), 2)), np.zeros((len(pi), 2, 2)), np.ones(len(pi), int), 0 * pi)
    forest.collect()
    before = forest.stored
    forest.resample(np.zeros(100, dtype=int))  # every particle now holds particle 0's map
    forest.collect()
    nodes, records = forest.stored
    assert nodes == 1 + FANOUT and records == n  # one map left, shared by all
    assert before[1] == 100 * n
    forest.write(np.arange(100), np.full(100, 3), np.ones((100, 2)), np.zeros((100, 2, 2)), np.ones(100, int),
                 np.zeros(100, int))
    forest.collect()
    # each particle copied the root and one inner node and wrote one record; the old root, inner
    # node and record are no longer reached; the other 15 inner nodes and 255 records are shared
    assert forest.stored == (nodes - 2 + 100 * 2, records - 1 + 100)


# -- the filter's math ---------------------------------------------------------------------------------
CFG = FilterConfig(v_std=0.05, omega_std=0.02, range_std=0.1, bearing_std=0.02, gate_prob=None,
                   initial_pose_std=(0.05, 0.05, 0.02))


def _numerical_jacobians(pose, landmark, eps=1e-6):
    hx, hm = np.zeros((2, 3)), np.zeros((2, 2))
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        hx[:, i] = (observe(pose + d, landmark) - observe(pose - d, landmark)) / (2 * eps)
    for i in range(2):
        d = np.zeros(2)
        d[i] = eps
        hm[:, i] = (observe(pose, landmark + d) - observe(pose, landmark - d)) / (2 * eps)
    return hx, hm


def test_proposal_and_weights_equal_a_direct_computation():
    """Two particles with different poses and pose covariances, one mapped landmark: the proposal
    mean and covariance are the Gaussian product written out with numerical Jacobians, and the
    weight ratio is the ratio of the predictive densities N(z; h(x), H_x Sigma H_x^T + Q)."""
    f = FastSlam2(CFG, ParticleConfig(2, 0))
    f.update([Observation(4.0, 0.3, 7)])  # founds landmark 7 in both particles
    f.poses = np.array([[0.1, -0.05, 0.02], [-0.08, 0.04, -0.03]])
    f.pose_covs = np.array([np.diag([0.01, 0.02, 0.003]),
                            [[0.02, 0.005, 0.001], [0.005, 0.01, 0.0], [0.001, 0.0, 0.004]]])
    f.log_weights = np.log([0.5, 0.5])
    z = np.array([[4.1, 0.28]])
    r = np.array([np.diag([0.1 ** 2, 0.02 ** 2])])
    slots = np.zeros((2, 1), dtype=np.int64)
    pred = _Prediction(f, slots, z, r)
    mean_m, cov_m = pred.mean[:, 0], pred.cov[:, 0]
    poses, covs = f.poses.copy(), f.pose_covs.copy()
    (prop_mean, prop_cov), _ = f._propose(pred, np.ones((2, 1), dtype=bool))
    log_lik = []
    for p in range(2):
        hx, hm = _numerical_jacobians(poses[p], mean_m[p])
        q = hm @ cov_m[p] @ hm.T + r[0]
        nu = z[0] - observe(poses[p], mean_m[p])
        nu[1] = math.remainder(nu[1], 2 * math.pi)
        cov = np.linalg.inv(hx.T @ np.linalg.inv(q) @ hx + np.linalg.inv(covs[p]))
        mean = poses[p] + cov @ hx.T @ np.linalg.inv(q) @ nu
        np.testing.assert_allclose(prop_cov[p], cov, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(prop_mean[p], mean, rtol=1e-6, atol=1e-9)
        log_lik.append(multivariate_normal(np.zeros(2), hx @ covs[p] @ hx.T + q).logpdf(nu))
    w = np.exp(f.log_weights)
    assert w.sum() == pytest.approx(1.0)
    assert math.log(w[0] / w[1]) == pytest.approx(log_lik[0] - log_lik[1], rel=1e-6)


def test_one_noise_free_particle_follows_the_exact_arc_and_maps_exactly():
    cfg = FilterConfig(v_std=0.0, omega_std=0.0, range_std=0.1, bearing_std=0.02, initial_pose_std=(0.0, 0.0, 0.0))
    f = FastSlam2(cfg, ParticleConfig(1, 0), initial_pose=(1.0, 2.0, 0.3))
    landmarks = {1: np.array([4.0, 3.0]), 2: np.array([2.0, 6.0]), 3: np.array([-1.0, 4.0])}
    pose = np.array([1.0, 2.0, 0.3])
    for k in range(60):
        v, w = 1.0, 0.4 * math.sin(0.1 * k)
        f.predict(v, w, 0.1)
        pose = motion(pose, v, w, 0.1)
        f.update([Observation(*observe(pose, m), lid) for lid, m in landmarks.items()])
        np.testing.assert_allclose(f.pose, pose, atol=1e-9)
    ids, means, _ = f.landmarks()
    for lid, m in zip(ids, means):
        np.testing.assert_allclose(m, landmarks[lid], atol=1e-9)


def _mixture_error_against_the_ekf(particles: int, seed: int) -> tuple[float, float]:
    """Pose after a short, nearly linear run (small noise, landmarks far ahead): FastSLAM's mean
    and covariance against the EKF's, in the EKF's standard deviations and relative Frobenius."""
    ekf = EkfSlam(CFG)
    f = FastSlam2(CFG, ParticleConfig(particles, seed, resample_threshold=0.5))
    rng = np.random.default_rng(100 + seed)
    truth = np.zeros(3)
    landmarks = {1: np.array([6.0, 1.0]), 2: np.array([5.0, -2.0]), 3: np.array([7.0, 3.0])}
    for _ in range(4):
        for filt in (ekf, f):
            filt.predict(0.5, 0.01, 0.1)
        truth = motion(truth, 0.5, 0.01, 0.1)
        obs = [Observation(*(observe(truth, m) + rng.normal(0, [0.1, 0.02])), lid) for lid, m in landmarks.items()]
        ekf.update(obs)
        f.update(obs)
    d = f.pose - ekf.pose
    mean_err = float(np.sqrt(d @ np.linalg.solve(ekf.pose_cov, d)))
    cov_err = float(np.linalg.norm(f.pose_cov - ekf.pose_cov) / np.linalg.norm(ekf.pose_cov))
    return mean_err, cov_err


def test_mean_and_covariance_approach_the_ekf_as_particles_grow_in_a_nearly_linear_problem():
    few = np.mean([_mixture_error_against_the_ekf(20, s) for s in range(4)], axis=0)
    many = np.mean([_mixture_error_against_the_ekf(20000, s) for s in range(4)], axis=0)
    assert many[0] < 0.1 and many[1] < 0.1, many  # within 0.1 sigma of the EKF's mean, 10% of its covariance
    assert many[0] < few[0] / 3 and many[1] < few[1] / 2, (few, many)


def test_low_variance_resampling_keeps_weights_normalised_and_is_unbiased():
    w = np.array([0.5, 0.25, 0.125, 0.0625, 0.03125, 0.03125, 0.0, 0.0])
    f = FastSlam2(CFG, ParticleConfig(len(w), 0, resample_threshold=1.0))
    counts = []
    for _ in range(4000):
        f.log_weights = np.log(np.maximum(w, 1e-300))
        f.poses[:, 0] = np.arange(len(w))  # a particle's x names it
        parents = f._resample()
        assert parents is not None
        np.testing.assert_array_equal(f.poses[:, 0], parents)
        assert np.exp(f.log_weights).sum() == pytest.approx(1.0)
        c = np.bincount(parents, minlength=len(w))
        assert np.all(c >= np.floor(len(w) * w)) and np.all(c <= np.ceil(len(w) * w))  # low variance
        counts.append(c)
    expected = len(w) * w
    frac = expected - np.floor(expected)  # copies are floor or floor + 1: Bernoulli(frac) beyond the floor
    sigma = np.sqrt(frac * (1 - frac) / len(counts))
    assert np.all(np.abs(np.mean(counts, axis=0) - expected) <= 4 * sigma + 1e-12)  # unbiased: E = N w


def test_resampling_waits_for_the_effective_sample_size_to_fall():
    f = FastSlam2(CFG, ParticleConfig(10, 0, resample_threshold=0.5))
    f.log_weights = np.log(np.full(10, 0.1))
    assert f._resample() is None and f.resamples == 0
    f.log_weights = np.log(np.r_[0.91, np.full(9, 0.01)])
    assert f.ess < 5 and f._resample() is not None and f.resamples == 1 and f.resampled


def test_unknown_association_maps_each_landmark_once_and_drops_clutter():
    rng = np.random.default_rng(4)
    landmarks = np.array([[3.0, 1.0], [4.0, -2.0], [2.0, 3.0], [6.0, 0.5]])
    sensor = UnknownAssociation(min_range=0.05, max_range=6.0, fov=math.pi, promote_after=3, delete_after=3)
    f = FastSlam2(CFG, ParticleConfig(50, 1), unknown=sensor)
    truth = np.zeros(3)
    for k in range(80):
        f.predict(0.3, 0.05, 0.1)
        truth = motion(truth, 0.3, 0.05, 0.1)
        z = [observe(truth, m) + rng.normal(0, [0.1, 0.02]) for m in landmarks]
        if k % 10 == 0:  # a clutter return, never seen again
            z.append(np.array([rng.uniform(1, 5), rng.uniform(-1.5, 1.5)]))
        f.update_unknown(z, 0.1, 0.02)
    ids, means, _ = f.landmarks()
    assert len(ids) == len(landmarks)
    for m in landmarks:
        assert np.min(np.linalg.norm(means - m, axis=1)) < 0.3
    assert f.deleted > 0


# -- behind the estimator's contracts ---------------------------------------------------------------
def _fastslam_scenario(**estimator):
    scenario = small_scenario()
    return with_estimator(scenario, {"method": "fastslam2", **estimator})


def test_the_estimator_runs_fastslam2_deterministically_with_particle_stats():
    scenario = _fastslam_scenario(particles=50)
    inputs = generate_inputs(scenario, KEYS)
    logic, out = run_estimator(scenario, KEYS, inputs)
    _, again = run_estimator(scenario, KEYS, inputs)
    assert out == again
    other_seed = with_estimator(scenario, {})
    other_seed.estimator.seed = 1
    _, different = run_estimator(other_seed, KEYS, inputs)
    assert different != out  # the seed is the only source of randomness, and it is used
    stats = [decode(ParticleFilterStats, d) for k, d in out if k == KEYS.estimate_stats]
    assert all(s.particles == 50 and 0 < s.ess <= 50 for s in stats)
    assert stats[-1].resamples == sum(s.resampled for s in stats) > 0
    truth = [decode(Pose2D, d) for k, d in inputs if k == KEYS.truth_pose][-1]
    est = [decode(PoseEstimate, d) for k, d in out if k == KEYS.estimate_pose][-1]
    assert math.hypot(est.x - truth.x, est.y - truth.y) < 0.3
    final_map = [decode(MapEstimate, d) for k, d in out if k == KEYS.estimate_map][-1]
    assert len(final_map.landmarks) == len(logic.particles.landmark_ids) > 0
    assert logic.drops.total == 0 and logic.problems() == []


def test_method_and_particles_are_checked_like_the_scenario_file():
    scenario = small_scenario()
    with pytest.raises(ScenarioError, match="estimator.method must be"):
        with_estimator(scenario, {"method": "magic"})
    with pytest.raises(ScenarioError, match="estimator.particles"):
        with_estimator(scenario, {"method": "fastslam2", "particles": 0})
    with pytest.raises(ScenarioError, match="cannot override"):
        with_estimator(scenario, {"range_std": 1.0})
    assert with_estimator(scenario, {"method": "ekf"}).estimator.method == "ekf"
    assert scenario.estimator.method is None  # the original is untouched


def test_a_numerically_broken_map_is_rejected_and_spreads_no_nan():
    f = FastSlam2(FilterConfig(gate_prob=0.999), ParticleConfig(5, 0))
    f.update([Observation(4.0, 0.3, 7)])
    f.maps.cov[:] = np.nan  # every landmark record broken
    weights = f.log_weights.copy()
    res = f.update([Observation(4.0, 0.3, 7)])
    assert res.rejected == [7] and res.accepted == [] and res.dof == 0
    assert np.array_equal(f.log_weights, weights) and np.all(np.isfinite(f.poses))
    with pytest.raises(np.linalg.LinAlgError, match="not finite"):
        f._reweight(np.array([0.0, np.nan, 0.0, 0.0, 0.0]))
    assert np.array_equal(f.log_weights, weights)


def test_a_removed_landmark_is_founded_afresh_from_its_next_sighting():
    f = FastSlam2(CFG, ParticleConfig(20, 0))
    f.update([Observation(4.0, 0.3, 7), Observation(3.0, -0.2, 8)])
    f.remove_landmark(7)
    assert f.landmark_ids == [8] and [i for i, *_ in zip(*f.landmarks()[:1])] == [8]
    res = f.update([Observation(5.0, 0.3, 7)])  # 1 m further than its first sighting
    assert res.new_landmarks == [7] and res.rejected == [] and sorted(f.landmark_ids) == [7, 8]
    ids, means, _ = f.landmarks()
    expected = np.array([5.0 * math.cos(0.3), 5.0 * math.sin(0.3)])
    assert np.linalg.norm(means[ids.index(7)] - expected) < 0.2


@pytest.mark.parametrize("association", ["known", "nn"])
def test_the_state_snapshot_is_the_mixture_of_pose_and_published_map(association):
    scenario = _fastslam_scenario(particles=30)
    scenario.estimator.association = association
    if association != "known":
        scenario.sensor.unknown_ids = True
    inputs = generate_inputs(scenario, KEYS)
    logic, out = run_estimator(scenario, KEYS, inputs)
    snap = logic.snapshot()
    n = len(snap.landmark_ids)
    mean, cov = np.array(snap.mean), np.array(snap.covariance).reshape(3 + 2 * n, 3 + 2 * n)
    assert n > 0 and mean.shape == (3 + 2 * n,)
    np.testing.assert_allclose(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > -1e-12
    np.testing.assert_allclose(mean[:3], logic.particles.pose)
    if association == "known":
        np.testing.assert_allclose(cov[:3, :3], logic.particles.pose_cov, atol=1e-15)
    final = [decode(MapEstimate, d) for k, d in out if k == KEYS.estimate_map][-1]
    assert sorted(lm.id for lm in final.landmarks) == sorted(snap.landmark_ids)
