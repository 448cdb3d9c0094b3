"""The right-invariant EKF (FilterConfig.invariant, method riekf): agreement with an independent
filter written in the invariant error coordinates, and consistency on seeded Monte-Carlo runs."""

import math

import numpy as np
import pytest

from nodes.estimator import filter_config
from schemas.scenario import Estimator
from slamcore import EkfSlam, FilterConfig, Observation, motion, observe
from slamcore.angles import wrap_angle
from slamcore.consistency import chi2_bounds
from slamcore.models import inverse_observation, motion_jacobians, process_noise, range_bearing_jacobian
from tests.helpers import consistency_runs

NOISE = dict(v_std=0.05, omega_std=0.02, range_std=0.1, bearing_std=0.02)


def lever_arms(x: np.ndarray) -> np.ndarray:
    """``T`` with standard error = T (invariant error): every position (robot, landmarks) moves
    by the heading error times its lever arm about the origin, ``(-y, x)``."""
    T = np.eye(len(x))
    T[0, 2], T[1, 2] = -x[1], x[0]
    T[3::2, 2], T[4::2, 2] = -x[4::2], x[3::2]
    return T


class InvariantReference:
    """EKF-SLAM written in the right-invariant error ``xi`` of the group of rigid motions of the
    robot and landmarks (dense, for tests): the error's propagation is the identity, with the
    odometry noise mapped into ``xi``; the observation's Jacobian has no heading column; a new
    landmark's error is the robot position's; the correction is the rigid motion exp(K nu)."""

    def __init__(self, pose, initial_std):
        self.x = np.array(pose, dtype=float)
        Ti = np.linalg.inv(lever_arms(self.x))
        self.P = Ti @ np.diag(np.square(initial_std)) @ Ti.T
        self.slot = {}

    def predict(self, v, w, dt):
        _, fu = motion_jacobians(self.x[:3], v, w, dt)
        q = process_noise(fu, NOISE["v_std"], NOISE["omega_std"])
        self.x[:3] = motion(self.x[:3], v, w, dt)
        G = np.linalg.inv(lever_arms(self.x))[:, :3]
        self.P = self.P + G @ q @ G.T

    def update(self, obs):
        R = np.diag([NOISE["range_std"] ** 2, NOISE["bearing_std"] ** 2])
        known = [o for o in obs if o.landmark_id in self.slot]
        if known:
            H = np.zeros((2 * len(known), len(self.x)))
            nu = []
            for j, o in enumerate(known):
                s = self.slot[o.landmark_id]
                J = range_bearing_jacobian((self.x[s:s + 2] - self.x[:2])[None])[0]
                H[2 * j:2 * j + 2, :2], H[2 * j:2 * j + 2, s:s + 2] = -J, J
                z = observe(self.x[:3], self.x[s:s + 2])
                nu += [o.range - z[0], wrap_angle(o.bearing - z[1])]
            S = H @ self.P @ H.T + np.kron(np.eye(len(known)), R)
            K = self.P @ H.T @ np.linalg.inv(S)
            c = K @ np.array(nu)
            self.P = self.P - K @ S @ K.T
            phi = c[2]
            rot = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
            V = np.array([[math.sin(phi), math.cos(phi) - 1.0], [1.0 - math.cos(phi), math.sin(phi)]]) / phi
            x = self.x.copy()
            for s in (0, *range(3, len(x), 2)):
                x[s:s + 2] = rot @ self.x[s:s + 2] + V @ c[s:s + 2]
            x[2] = wrap_angle(self.x[2] + phi)
            self.x = x
        for o in obs:
            if o.landmark_id in self.slot:
                continue
            m, _, gz = inverse_observation(self.x[:3], (o.range, o.bearing))
            n = len(self.x)
            P = np.zeros((n + 2, n + 2))
            P[:n, :n] = self.P
            P[n:, :n] = self.P[:2]
            P[:n, n:] = self.P[:, :2]
            P[n:, n:] = self.P[:2, :2] + gz @ R @ gz.T
            self.P, self.x = P, np.r_[self.x, m]
            self.slot[o.landmark_id] = n

    def standard(self):
        """Mean and covariance in the standard coordinates."""
        T = lever_arms(self.x)
        return self.x, T @ self.P @ T.T


def test_the_right_invariant_ekf_is_the_filter_written_in_the_invariant_error():
    """slamcore's right-invariant EKF (standard coordinates, O(1) predicts, the covariance carried
    to each corrected estimate) and the same filter written in the invariant error coordinates
    agree on mean and covariance through new landmarks, predicts and stacked updates."""
    rng = np.random.default_rng(3)
    landmarks = rng.uniform(-6, 6, size=(8, 2))
    pose = np.array([1.0, -3.0, 0.4])
    cfg = FilterConfig(**NOISE, gate_prob=None, invariant=True)
    ekf = EkfSlam(cfg, pose)
    standard = EkfSlam(FilterConfig(**NOISE, gate_prob=None), pose)
    ref = InvariantReference(pose, cfg.initial_pose_std)
    worst = standard_apart = 0.0
    for _ in range(150):
        pose = motion(pose, 1.0, 0.3, 0.2)
        v, w = 1.0 + rng.normal(0, NOISE["v_std"]), 0.3 + rng.normal(0, NOISE["omega_std"])
        obs = [Observation(z[0] + rng.normal(0, 0.1), wrap_angle(z[1] + rng.normal(0, 0.02)), i)
               for i, lm in enumerate(landmarks) if (z := observe(pose, lm))[0] < 7.0]
        for f in (ekf, standard, ref):
            f.predict(v, w, 0.2)
            f.update(obs)
        mean, cov = ref.standard()
        assert ekf.landmark_ids == sorted(ref.slot, key=ref.slot.get)
        np.testing.assert_allclose(ekf.mean, mean, atol=1e-9)
        worst = max(worst, np.abs(ekf.cov - cov).max() / np.abs(cov).max())
        standard_apart = max(standard_apart, np.abs(standard.cov - cov).max() / np.abs(cov).max())
    assert worst < 1e-9, worst
    assert standard_apart > 1e-3, standard_apart  # the standard EKF on the same data is another filter


def test_the_invariant_and_first_estimate_linearisations_do_not_mix():
    with pytest.raises(ValueError, match="invariant"):
        EkfSlam(FilterConfig(invariant=True, first_estimate_jacobians=True))


def test_method_riekf_selects_the_right_invariant_ekf():
    cfg = filter_config(Estimator(method="riekf"))
    assert cfg.invariant and not cfg.first_estimate_jacobians and not cfg.observability_constrained


@pytest.mark.slow
def test_the_right_invariant_ekf_keeps_pose_and_map_consistent_past_landmarks_on_the_path():
    """Seeded Monte-Carlo runs of slamcore.simulation.ring_world (landmarks on the path): the
    right-invariant EKF's time-averaged pose NEES and final joint map NEES lie in the 95% bands of
    their run means, and its map is less overconfident than FEJ with the OC-EKF's Jacobian near
    landmarks (the default) on the same runs."""
    runs, steps = 20, 2000
    default = filter_config(Estimator(**NOISE, gate_prob=None))
    riekf = filter_config(Estimator(**NOISE, gate_prob=None, method="riekf"))
    out = consistency_runs(range(100, 100 + runs), steps, {"riekf": riekf, "default": default})
    lo, hi = chi2_bounds(3, runs)
    pose_nees = np.mean([r["riekf"]["nees"] for r in out], axis=0)
    assert lo <= pose_nees.mean() <= hi, pose_nees.mean()
    assert np.mean((pose_nees >= lo) & (pose_nees <= hi)) >= 0.9
    dof = out[0]["riekf"]["map_dof"]
    mlo, mhi = chi2_bounds(dof, runs)
    map_nees = {name: np.mean([r[name]["map_nees"] for r in out]) for name in ("riekf", "default")}
    assert mlo <= map_nees["riekf"] <= mhi, map_nees
    assert map_nees["riekf"] < map_nees["default"], map_nees
