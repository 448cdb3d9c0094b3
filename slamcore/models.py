"""Motion and measurement models of a planar robot, with their analytic Jacobians.

Pose ``[x, y, theta]`` in the world frame (metres, radians); control ``(v, omega, dt)`` in m/s,
rad/s and s, applied over ``(t - dt, t]``; a range-bearing observation ``(r, b)`` is in metres and
radians relative to the robot heading. Motion is the seed's unicycle with exact-arc integration,
written with ``sinc`` so the straight-line limit ``omega -> 0`` is continuous (the seed's
``(v/w)(sin(th + w dt) - sin th)`` cancels catastrophically near ``w = 0``).
"""

import math

import numpy as np

from slamcore.angles import wrap_angle


def _sinc(h: float) -> float:
    """sin(h) / h, accurate near 0."""
    if abs(h) < 1e-3:
        h2 = h * h
        return 1.0 - h2 / 6.0 + h2 * h2 / 120.0
    return math.sin(h) / h


def _sinc_prime(h: float) -> float:
    """d/dh of sin(h) / h, accurate near 0."""
    if abs(h) < 1e-2:
        h2 = h * h
        return h * (-1.0 / 3.0 + h2 / 30.0 - h2 * h2 / 840.0)
    return (math.cos(h) - math.sin(h) / h) / h


def motion(pose, v: float, omega: float, dt: float) -> np.ndarray:
    """Exact-arc unicycle step: the pose after driving (v, omega) for dt seconds."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    h = 0.5 * omega * dt
    chord = v * dt * _sinc(h)
    c = th + h
    return np.array([x + chord * math.cos(c), y + chord * math.sin(c), wrap_angle(th + omega * dt)])


def motion_jacobians(pose, v: float, omega: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`motion`: ``F_x`` (3x3, to the pose) and ``F_u`` (3x2, to (v, omega))."""
    th = float(pose[2])
    h = 0.5 * omega * dt
    s = _sinc(h)
    ds = _sinc_prime(h)
    c = th + h
    cc, sc = math.cos(c), math.sin(c)
    chord = v * dt * s
    fx = np.array([[1.0, 0.0, -chord * sc], [0.0, 1.0, chord * cc], [0.0, 0.0, 1.0]])
    half_dt = 0.5 * dt
    fu = np.array(
        [
            [dt * s * cc, v * dt * half_dt * (ds * cc - s * sc)],
            [dt * s * sc, v * dt * half_dt * (ds * sc + s * cc)],
            [0.0, dt],
        ]
    )
    return fx, fu


def process_noise(fu: np.ndarray, v_std: float, omega_std: float, pose_noise_std=None) -> np.ndarray:
    """Pose process covariance: control noise mapped through ``F_u``, plus optional additive noise.

    ``pose_noise_std`` is a per-step 1-sigma of (x, y, theta) added on the diagonal (the seed's
    ``Q_pose``), or None.
    """
    q = (fu * np.array([v_std * v_std, omega_std * omega_std])) @ fu.T
    if pose_noise_std is not None:
        q[np.diag_indices(3)] += np.square(pose_noise_std)
    return q


def observe(pose, landmark) -> np.ndarray:
    """Predicted range-bearing ``[r, b]`` of a landmark from a pose (bearing wrapped)."""
    dx = float(landmark[0]) - float(pose[0])
    dy = float(landmark[1]) - float(pose[1])
    return np.array([math.hypot(dx, dy), wrap_angle(math.atan2(dy, dx) - float(pose[2]))])


def observe_jacobians(pose, landmark) -> tuple[np.ndarray, np.ndarray]:
    """The seed's ``(H_x, H_m)``: Jacobians of :func:`observe` to the pose (2x3) and landmark (2x2)."""
    dx = float(landmark[0]) - float(pose[0])
    dy = float(landmark[1]) - float(pose[1])
    q = max(dx * dx + dy * dy, 1e-12)
    r = math.sqrt(q)
    hx = np.array([[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]])
    hm = np.array([[dx / r, dy / r], [-dy / q, dx / q]])
    return hx, hm


def inverse_observation(pose, z) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Landmark position from one observation ``z = (r, b)``, with ``G_x`` (2x3) and ``G_z`` (2x2)."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    r, b = float(z[0]), float(z[1])
    a = th + b
    ca, sa = math.cos(a), math.sin(a)
    m = np.array([x + r * ca, y + r * sa])
    gx = np.array([[1.0, 0.0, -r * sa], [0.0, 1.0, r * ca]])
    gz = np.array([[ca, -r * sa], [sa, r * ca]])
    return m, gx, gz
