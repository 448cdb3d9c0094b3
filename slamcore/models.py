"""Motion and measurement models of a planar robot, with their analytic Jacobians.

Pose ``[x, y, theta]`` in the world frame (metres, radians); control ``(v, omega, dt)`` in m/s,
rad/s and s, applied over ``(t - dt, t]``; a range-bearing observation ``(r, b)`` is in metres and
radians relative to the robot heading. Motion is the seed's unicycle with exact-arc integration,
written with ``sinc`` so the straight-line limit ``omega -> 0`` is continuous (the seed's
``(v/w)(sin(th + w dt) - sin th)`` cancels catastrophically near ``w = 0``).
"""

import functools
import math

import numpy as np

from slamcore.angles import wrap_angle

_SINC_SERIES_BELOW = 1e-3  # |h| under which sin(h)/h is taken from its series
_SINC_PRIME_SERIES_BELOW = 1e-2


def _sinc_series(h2):
    return 1.0 - h2 / 6.0 + h2 * h2 / 120.0


def _sinc_prime_series(h, h2):
    return h * (-1.0 / 3.0 + h2 / 30.0 - h2 * h2 / 840.0)


def sinc(h):
    """sin(h) / h, accurate near 0; ``h`` a float (fast path) or an array."""
    if isinstance(h, float):
        return _sinc_series(h * h) if abs(h) < _SINC_SERIES_BELOW else math.sin(h) / h
    h = np.asarray(h, dtype=float)
    small = np.abs(h) < _SINC_SERIES_BELOW
    return np.where(small, _sinc_series(h * h), np.sin(h) / np.where(small, 1.0, h))


def sinc_prime(h):
    """d/dh of sin(h) / h, accurate near 0; ``h`` a float (fast path) or an array."""
    if isinstance(h, float):
        if abs(h) < _SINC_PRIME_SERIES_BELOW:
            return _sinc_prime_series(h, h * h)
        return (math.cos(h) - math.sin(h) / h) / h
    h = np.asarray(h, dtype=float)
    small = np.abs(h) < _SINC_PRIME_SERIES_BELOW
    safe = np.where(small, 1.0, h)
    return np.where(small, _sinc_prime_series(h, h * h), (np.cos(h) - np.sin(h) / safe) / safe)


def _trig(x):
    """cos and sin for a float (math: fast) or an array (NumPy)."""
    return (math.cos, math.sin) if isinstance(x, float) else (np.cos, np.sin)


def _matrix(rows) -> np.ndarray:
    """A matrix from rows of floats, or a stack (N, r, c) from rows of floats and length-N arrays."""
    if all(isinstance(v, float | int) for row in rows for v in row):
        return np.array(rows, dtype=float)
    n = next(len(v) for row in rows for v in row if not isinstance(v, float | int))
    out = np.empty((n, len(rows), len(rows[0])))
    for i, row in enumerate(rows):
        for j, v in enumerate(row):
            out[:, i, j] = v
    return out


def arc(v, omega, dt):
    """The exact arc of one unicycle step, the model's core: half the turn ``h = omega dt / 2``
    and the chord ``v dt sinc(h)`` (the step runs along the chord at heading ``theta + h``).
    Floats or arrays."""
    h = 0.5 * omega * dt
    return h, v * dt * sinc(h)


def motion(pose, v: float, omega: float, dt: float) -> np.ndarray:
    """Exact-arc unicycle step: the pose after driving (v, omega) for dt seconds."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    h, chord = arc(v, omega, dt)
    c = th + h
    return np.array([x + chord * math.cos(c), y + chord * math.sin(c), wrap_angle(th + omega * dt)])


def motion_increment(v, omega, dt):
    """The step of :func:`motion` in the frame of the pose it starts from: (dx, dy, dtheta), for
    floats or arrays of controls."""
    h, chord = arc(v, omega, dt)
    cos, sin = _trig(h)
    return chord * cos(h), chord * sin(h), omega * dt


def motion_jacobian_entries(theta, v, omega, dt):
    """The entries of :func:`motion_jacobians` that are not constant: ``F_x = [[1, 0, a], [0, 1,
    b], [0, 0, 1]]`` and ``F_u = [[u00, u01], [u10, u11], [0, dt]]``; returns (a, b, u00, u01, u10,
    u11) for floats or arrays. The one copy of the motion Jacobians."""
    h, chord = arc(v, omega, dt)
    s = sinc(h)
    ds = sinc_prime(h)
    c = theta + h
    cos, sin = _trig(c)
    cc, sc = cos(c), sin(c)
    k = v * dt * (0.5 * dt)
    return -chord * sc, chord * cc, dt * s * cc, k * (ds * cc - s * sc), dt * s * sc, k * (ds * sc + s * cc)


def motion_jacobians(pose, v, omega, dt) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`motion`: ``F_x`` (3x3, to the pose) and ``F_u`` (3x2, to (v, omega)).
    With arrays (poses N x 3, controls of length N) they are stacks (N, 3, 3) and (N, 3, 2)."""
    th = pose[..., 2] if isinstance(pose, np.ndarray) and pose.ndim == 2 else float(pose[2])
    a, b, u00, u01, u10, u11 = motion_jacobian_entries(th, v, omega, dt)
    fx = _matrix([[1.0, 0.0, a], [0.0, 1.0, b], [0.0, 0.0, 1.0]])
    zero = 0.0 if isinstance(dt, float | int) else np.zeros_like(dt)
    fu = _matrix([[u00, u01], [u10, u11], [zero, dt]])
    return fx, fu


def propagate_pose_covariance(p, a: float, b: float, u, dt: float, v_var: float, omega_var: float,
                              pose_var=None) -> list[list[float]]:
    """``F_x P F_x^T + F_u diag(v_var, omega_var) F_u^T (+ diag(pose_var))`` for one step, written
    out for the Jacobians' sparsity (:func:`motion_jacobian_entries`: ``a``, ``b``, ``u`` = (u00,
    u01, u10, u11)) on floats: ``p`` is the 3x3 pose covariance as nested lists (only its lower
    triangle is read). Returns the symmetric result as nested lists: a scalar step costs a tenth
    of the NumPy matrix products at this size."""
    p00, p10, p11 = p[0][0], p[1][0], p[1][1]
    p20, p21, p22 = p[2][0], p[2][1], p[2][2]
    u00, u01, u10, u11 = u
    q02 = u01 * dt * omega_var
    q12 = u11 * dt * omega_var
    c02 = p20 + a * p22 + q02
    c12 = p21 + b * p22 + q12
    c00 = p00 + 2.0 * a * p20 + a * a * p22 + u00 * u00 * v_var + u01 * u01 * omega_var
    c11 = p11 + 2.0 * b * p21 + b * b * p22 + u10 * u10 * v_var + u11 * u11 * omega_var
    c01 = p10 + a * p21 + b * p20 + a * b * p22 + u00 * u10 * v_var + u01 * u11 * omega_var
    c22 = p22 + dt * dt * omega_var
    if pose_var is not None:
        c00, c11, c22 = c00 + pose_var[0], c11 + pose_var[1], c22 + pose_var[2]
    return [[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]


def short_window_noise(windows, since: float) -> tuple[float, float]:
    """Factors (v, omega) on a step's odometry variances ``since`` seconds after the last
    sighting, for odometry whose error is correlated in time. ``windows``: (window s, v ratio,
    omega ratio) by increasing window, each ratio the sigma fitted over that window length over
    the step's own sigma (the conservative, longest window's: ratios at most 1). Between two
    windows the fitted variance is interpolated as a power of the time, ``s2(t) = r0^2
    (t / w0)^beta``, and the factor is ``d(t s2(t))/dt = s2(t) (1 + beta)``, so the noise summed
    over ``since`` seconds is what was fitted over that window; before the first window it is the
    first ratio squared, after the last 1. Where the sigma grows faster than with the square root
    of the time the factor exceeds 1 towards the last window: the steps must add more than the
    white model to reach its variance there. Never below the smallest ratio squared."""
    try:
        v_curve, omega_curve = _variance_curves(windows)
    except TypeError:  # windows as lists (unhashable): the same windows as tuples
        v_curve, omega_curve = _variance_curves(tuple(map(tuple, windows)))
    return _variance_factor(v_curve, since), _variance_factor(omega_curve, since)


@functools.lru_cache(maxsize=64)
def _variance_curves(windows) -> tuple:
    """Per ratio (v, omega) of :func:`short_window_noise`'s windows: the first knot, the floor and
    each segment between two windows with its exponent beta (computed once per windows)."""
    curves = []
    for c in (1, 2):
        knots = [(w[0], w[c]) for w in windows]
        segments = tuple((w0, r0, w1, 2.0 * math.log(r1 / r0) / math.log(w1 / w0))
                         for (w0, r0), (w1, r1) in zip(knots, knots[1:]))
        curves.append((knots[0], min(r * r for _, r in knots), segments))
    return tuple(curves)


def _variance_factor(curve, t: float) -> float:
    (first_window, first_ratio), floor, segments = curve
    if t <= first_window:
        return first_ratio ** 2
    for w0, r0, w1, beta in segments:
        if t <= w1:
            return max(floor, r0 * r0 * (t / w0) ** beta * (1.0 + beta))
    return 1.0


def check_noise_windows(windows) -> None:
    """Raise ValueError unless ``windows`` is (window s, v ratio, omega ratio) triples with
    windows positive and increasing and ratios in (0, 1]."""
    last = 0.0
    for w in windows:
        if len(w) != 3 or not all(isinstance(x, int | float) and math.isfinite(x) for x in w):
            raise ValueError("odometry_noise_windows: each entry is [window_s, v_ratio, omega_ratio]")
        if w[0] <= last:
            raise ValueError("odometry_noise_windows: windows must be positive and increasing")
        if not (0.0 < w[1] <= 1.0 and 0.0 < w[2] <= 1.0):
            raise ValueError("odometry_noise_windows: ratios must be in (0, 1]")
        last = w[0]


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


def range_bearing_entries(dx, dy):
    """For the offset (dx, dy) = landmark - robot position (floats, or arrays): the predicted
    range and the Jacobian of [range, bearing] to the landmark position, ``[[j00, j01], [j10,
    j11]]``; returns (range, j00, j01, j10, j11). The Jacobian to the robot position is the
    negative of this; to the heading it is ``[0, -1]``. The one copy of the observation model's
    Jacobian: every filter, the association and the smoother build theirs from it."""
    if isinstance(dx, float):
        q = max(dx * dx + dy * dy, 1e-12)
        r = math.sqrt(q)
        return r, dx / r, dy / r, -dy / q, dx / q
    q = np.maximum(dx * dx + dy * dy, 1e-12)
    r = np.sqrt(q)
    return r, dx / r, dy / r, -dy / q, dx / q


def range_bearing_jacobian(d: np.ndarray) -> np.ndarray:
    """Jacobians (k, 2, 2) of ``[range, bearing]`` to the landmark position, for k offsets ``d``
    (k, 2) = landmark - robot position (:func:`range_bearing_entries`, stacked)."""
    d = np.asarray(d, dtype=float)
    _, j00, j01, j10, j11 = range_bearing_entries(d[:, 0], d[:, 1])
    hm = np.empty((len(d), 2, 2))
    hm[:, 0, 0], hm[:, 0, 1], hm[:, 1, 0], hm[:, 1, 1] = j00, j01, j10, j11
    return hm


def observe_jacobians(pose, landmark) -> tuple[np.ndarray, np.ndarray]:
    """The seed's ``(H_x, H_m)``: Jacobians of :func:`observe` to the pose (2x3) and landmark (2x2)."""
    d = np.array([[float(landmark[0]) - float(pose[0]), float(landmark[1]) - float(pose[1])]])
    hm = range_bearing_jacobian(d)[0]
    hx = np.zeros((2, 3))
    hx[:, :2] = -hm
    hx[1, 2] = -1.0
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


def compose_odometry(v, omega, dt, v_std, omega_std, pose_noise_std=None) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive controls (arrays) composed into one relative pose (dx, dy, dtheta) in the frame
    of the pose they start from, with its covariance propagated exactly as the filter does step by
    step (``F P F^T + F_u Q F_u^T``): what a keyframe factor between two scans carries."""
    pose, cov = np.zeros(3), np.zeros((3, 3))
    for k in range(len(v)):
        fx, fu = motion_jacobians(pose, float(v[k]), float(omega[k]), float(dt[k]))
        cov = fx @ cov @ fx.T + process_noise(fu, float(v_std[k]), float(omega_std[k]), pose_noise_std)
        pose = motion(pose, float(v[k]), float(omega[k]), float(dt[k]))
    return pose, cov


def compose_poses(a, b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``a (+) b``: the pose ``b``, given in the frame of ``a``, in the frame ``a`` is given in; with
    the Jacobians to ``a`` and to ``b`` (3x3 each). Headings not wrapped. ``b`` may be a stack
    (k, 3) of poses: the result and the Jacobians to ``a`` are then stacks too, the Jacobian to
    ``b`` (a rotation) is the same for all."""
    c, s = math.cos(float(a[2])), math.sin(float(a[2]))
    b = np.asarray(b, dtype=float)
    bx, by = b[..., 0], b[..., 1]
    pose = np.stack([a[0] + c * bx - s * by, a[1] + s * bx + c * by, a[2] + b[..., 2]], axis=-1)
    ja = np.zeros(b.shape[:-1] + (3, 3))
    ja[..., 0, 0] = ja[..., 1, 1] = ja[..., 2, 2] = 1.0
    ja[..., 0, 2] = -s * bx - c * by
    ja[..., 1, 2] = c * bx - s * by
    jb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return pose, ja, jb


def invert_pose(p) -> tuple[np.ndarray, np.ndarray]:
    """``p^-1`` (the frame ``p`` is given in, seen from ``p``) and its Jacobian to ``p``."""
    c, s = math.cos(float(p[2])), math.sin(float(p[2]))
    x, y = float(p[0]), float(p[1])
    u, v = -c * x - s * y, s * x - c * y
    return np.array([u, v, -float(p[2])]), np.array([[-c, -s, v], [s, -c, -u], [0.0, 0.0, -1.0]])
