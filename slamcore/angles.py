"""Angle wrapping to the half-open interval (-pi, pi], in radians."""

import math

import numpy as np

_TWO_PI = 2.0 * math.pi


def wrap_angle(a: float) -> float:
    """Return ``a`` wrapped to (-pi, pi] (pi stays pi, -pi becomes pi); in-range angles unchanged."""
    if -math.pi < a <= math.pi:
        return a
    w = math.fmod(a + math.pi, _TWO_PI)
    if w <= 0.0:
        w += _TWO_PI
    return w - math.pi


def wrap_angles(a: np.ndarray) -> np.ndarray:
    """Vectorised :func:`wrap_angle` for an array of angles (the same numbers)."""
    a = np.asarray(a, dtype=float)
    if a.size <= 16:  # a scan's worth: a Python loop beats eight NumPy calls
        return np.array([wrap_angle(x) for x in a.ravel().tolist()]).reshape(a.shape)
    w = np.fmod(a + math.pi, _TWO_PI)
    w = np.where(w <= 0.0, w + _TWO_PI, w) - math.pi
    return np.where((a > -math.pi) & (a <= math.pi), a, w)


def interpolate_poses(t: np.ndarray, stamps: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Poses (k x 3) at times ``t`` from a trajectory (``stamps``, ``poses`` n x 3): linear in x, y
    and in the unwrapped heading, wrapped again; clamped to the ends outside the trajectory."""
    heading = np.unwrap(poses[:, 2])
    return np.stack([np.interp(t, stamps, poses[:, 0]), np.interp(t, stamps, poses[:, 1]),
                     wrap_angles(np.interp(t, stamps, heading))], axis=1)
