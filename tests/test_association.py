"""Unknown data association: JCBB vs nearest neighbour, revisits, clutter, map management."""

import math

import numpy as np

from schemas import Keys
from slamcore import EkfSlam, FilterConfig, observe
from slamcore.association import IGNORED, NEW, jcbb, nearest_neighbour, predict_all
from slamcore.mapping import ManagedMap, MapPolicy
from tests.helpers import record_run, small_scenario
from zslam.evaluate import Evaluation

R_VAR, B_VAR = 0.1**2, 0.02**2


def two_landmarks_uncertain_heading():
    mean = np.array([0.0, 0.0, 0.0, 5.0, 1.0, 5.0, -1.0])
    cov = np.eye(7) * 1e-4
    cov[2, 2] = 0.05**2
    return EkfSlam.from_prior(FilterConfig(), mean, cov, [10, 20])


def test_jcbb_rejects_a_jointly_incompatible_pairing_that_individual_gating_accepts():
    ekf = two_landmarks_uncertain_heading()
    za, zb = observe(ekf.pose, [5.0, 1.0]), observe(ekf.pose, [5.0, -1.0])
    # each bearing alone says the heading is off by 0.08 rad, but in opposite directions
    z = np.array([[za[0], za[1] + 0.08], [zb[0], zb[1] - 0.08]])
    pred = predict_all(ekf, R_VAR, B_VAR)
    assert nearest_neighbour(pred, z, 0.999, 0.9999999) == [10, 20]
    labels = jcbb(pred, z, 0.999, 0.9999999, R_VAR, B_VAR)
    # only one of the two pairings survives the joint test; the other observation stays unmatched
    # (ignored: it is too close to a landmark to found a new one)
    assert labels in ([10, IGNORED], [IGNORED, 20])


def test_nn_and_jcbb_agree_on_an_easy_scan():
    rng = np.random.default_rng(3)
    lms = rng.uniform(-8, 8, (12, 2))
    mean = np.concatenate([[0.0, 0.0, 0.3], lms.ravel()])
    ekf = EkfSlam.from_prior(FilterConfig(), mean, np.eye(mean.size) * 1e-4, range(100, 112))
    visible = [j for j in range(12) if np.hypot(*lms[j]) < 7]
    z = np.array([observe(ekf.pose, lms[j]) + rng.normal(0, [0.02, 0.005]) for j in visible])
    z = np.vstack([z, [[3.0, 2.5]]])  # plus one detection far from every landmark
    pred = predict_all(ekf, R_VAR, B_VAR)
    nn = nearest_neighbour(pred, z, 0.999, 0.9999999)
    jc = jcbb(pred, z, 0.999, 0.9999999, R_VAR, B_VAR)
    assert nn == jc == [100 + j for j in visible] + [NEW]


def simulate(scenario, tmp_path, name):
    _, outputs = record_run(tmp_path / f"{name}.mcap", scenario, Keys("a"))
    return Evaluation(tmp_path / f"{name}.mcap").report(), outputs


def test_a_revisited_landmark_is_matched_not_duplicated_after_a_long_loop(tmp_path):
    scenario = small_scenario(duration=60.0)  # four laps of the 14 s loop
    scenario.sensor.unknown_ids = True
    scenario.estimator.association = "jcbb"
    rep, _ = simulate(scenario, tmp_path, "loop")
    assert rep["duplicated_landmarks"] == 0 and rep["spurious_landmarks"] == 0
    assert rep["association_precision"] >= 0.99 and rep["association_recall"] >= 0.99
    known = small_scenario(duration=60.0)
    rep_known, _ = simulate(known, tmp_path, "known")
    assert rep["landmarks_mapped"] == rep_known["landmarks_mapped"]
    assert rep["ate_rmse_m"] < 1.5 * rep_known["ate_rmse_m"] + 0.02


def test_clutter_only_scans_do_not_create_permanent_landmarks():
    rng = np.random.default_rng(8)
    ekf = EkfSlam(FilterConfig(v_std=0.02, omega_std=0.01))
    # the clutter scenario's policy: 4 sightings before 3 predicted misses, within 10 scans
    policy = MapPolicy(association="jcbb", promote_after=4, delete_after=3, min_range=0.05, max_range=6.0, fov=math.pi)
    mapped = ManagedMap(ekf, policy)
    for _ in range(300):
        ekf.predict(0.5, 0.2, 0.1)
        n = rng.poisson(1.5)
        z = np.stack([rng.uniform(0.5, 6.0, n), rng.uniform(-math.pi / 2, math.pi / 2, n)], axis=1)
        mapped.update(z, math.sqrt(R_VAR), math.sqrt(B_VAR))
    assert mapped.landmark_ids == []
    assert mapped.deleted > 100 and len(ekf.landmark_ids) < 10


def test_map_management_promotes_real_landmarks_and_removes_state_cleanly():
    ekf = EkfSlam(FilterConfig())
    mapped = ManagedMap(ekf, MapPolicy(association="nn", promote_after=3, min_range=0.05, max_range=6.0, fov=math.pi))
    z = np.array([observe(ekf.pose, [3.0, 1.0]), observe(ekf.pose, [4.0, -2.0])])
    for _ in range(3):
        _, assoc, ignored = mapped.update(z, math.sqrt(R_VAR), math.sqrt(B_VAR))
    assert assoc == [0, 1] and ignored == 0 and mapped.landmark_ids == [0, 1]
    ekf.remove_landmark(0)
    m, c = ekf.landmark(1)
    np.testing.assert_allclose(m, [4.0, -2.0], atol=0.05)
    assert np.linalg.eigvalsh(ekf.cov).min() > 0 and ekf.n == 5


def test_a_provisional_landmark_sighted_too_close_to_fuse_is_seen_not_missed():
    """A return at 8 cm with 10 cm of range noise founds a landmark whose place relative to the
    robot spreads further than it is away: the next return of it is left unfused
    (FilterConfig.max_spread_to_range), but it was seen, so it is no miss that deletes it."""
    ekf = EkfSlam(FilterConfig(max_spread_to_range=1.0))
    mapped = ManagedMap(ekf, MapPolicy(association="nn", promote_after=3, delete_after=1, min_range=0.05,
                                       max_range=6.0, fov=math.pi))
    z = np.array([[0.08, 0.0]])
    mapped.update(z, 0.1, 0.02)
    res, assoc, _ = mapped.update(z, 0.1, 0.02)
    assert res.too_close == [0] and assoc == [0] and ekf.landmark_ids == [0] and mapped.deleted == 0


def test_jcbb_pairs_the_closer_of_two_returns_in_one_gate_whatever_their_order():
    """Two returns inside one landmark's gate, at squared distances about 8.8 and 0: both orders
    pair the exact return (lower joint NIS among hypotheses with as many pairings)."""
    mean = np.array([0.0, 0.0, 0.0, 5.0, 0.0])
    cov = np.eye(5) * 1e-6
    ekf = EkfSlam.from_prior(FilterConfig(), mean, cov, [7])
    pred = predict_all(ekf, R_VAR, B_VAR)
    exact = observe(ekf.pose, [5.0, 0.0])
    off = exact + np.array([0.0, math.sqrt(8.82 * float(pred.S[0][1, 1]))])
    d2 = [float(v) for v in (off - exact) @ np.linalg.inv(pred.S[0]) @ (off - exact)[:, None]]
    assert 8.0 < d2[0] < 9.21  # inside the 0.99 gate, far from the exact one
    assert jcbb(pred, np.array([off, exact]), 0.99, 0.9999999, R_VAR, B_VAR)[1] == 7
    assert jcbb(pred, np.array([exact, off]), 0.99, 0.9999999, R_VAR, B_VAR)[0] == 7
