"""The benchmarks' GTSAM anchor (the ``bench`` extra; skipped without gtsam): with the smoother's
odometry residual it solves the smoother's objective, so both end at one answer."""

import types

import numpy as np
import pytest

from slamcore.simulation import sightings_of, simulated_run
from slamcore.smoother import smooth

V_STD, W_STD, R_STD, B_STD = 0.1, 0.08, 0.05, 0.01


def _problem():
    """A run with a scan every 20 controls and loose odometry: keyframe factors with large
    residuals, where the two odometry residual conventions part."""
    rng = np.random.default_rng(3)
    controls, rows, truth, lms = simulated_run(rng, 600, 0.1, V_STD, W_STD, R_STD, B_STD, scan_every=20)
    sightings = sightings_of(rows, R_STD, B_STD)
    prior = ((0.0, 0.0, 0.0), (1e-3, 1e-3, 1e-3))
    init = truth + rng.normal(0, [0.1, 0.1, 0.03], truth.shape)
    init_map = {i: tuple(lms[i] + 0.1) for i in sorted(set(sightings.landmark_id.tolist()))}
    problem = types.SimpleNamespace(controls=controls, sightings=sightings, initial_pose=prior[0],
                                    cfg=types.SimpleNamespace(pose_noise_std=None, initial_pose_std=prior[1]))
    ours = smooth(*prior, controls, sightings, init, init_map, gate_prob=None, relative_decrease=1e-12)
    return problem, init, init_map, ours


def test_gtsam_on_the_smoothers_residual_ends_at_the_smoothers_answer():
    pytest.importorskip("gtsam")
    from benchmarks.anchors import batch_lm

    problem, init, init_map, ours = _problem()
    ours_lms = dict(zip(ours.landmark_ids, map(tuple, ours.landmarks)))
    kfs, poses, lms, _, errors = batch_lm(problem, init, init_map, huber=False, diagonal_damping=True,
                                          frame_residual=True, also_at=(ours.poses, ours_lms))
    assert errors["also_at"] == pytest.approx(errors["final"], rel=1e-6)
    np.testing.assert_allclose(poses[:, :2], ours.poses[kfs, :2], atol=1e-4)
    np.testing.assert_allclose([lms[i] for i in ours.landmark_ids], ours.landmarks, atol=1e-4)
    # with GTSAM's own BetweenFactorPose2 (the SE(2) logarithm) the minimum is another one
    kfs, poses_log, _, _, errors_log = batch_lm(problem, init, init_map, huber=False, diagonal_damping=True,
                                                also_at=(ours.poses, ours_lms))
    assert errors_log["also_at"] > errors_log["final"] * (1 + 1e-6)
    assert np.abs(poses_log[:, :2] - ours.poses[kfs, :2]).max() > 1e-3
