"""A dense EKF-SLAM written in the seed's style (full n x n matrices every step), for comparison.

The functions follow ``Chapter11_Lesson1.py`` from the seed lesson line for line, generalised only
where the seed hard-codes its demo (control noise mapped through the control Jacobian, new
landmarks appended, several observations stacked).
"""

import numpy as np


def wrap_angle(a):
    """The seed's wrap, moved to (-pi, pi] as the project requires."""
    w = (a + np.pi) % (2.0 * np.pi) - np.pi
    return np.pi if w == -np.pi else w


def motion_model(x, u):
    px, py, th = x
    v, w, dt = u
    if abs(w) < 1e-12:
        px2 = px + v * dt * np.cos(th)
        py2 = py + v * dt * np.sin(th)
        th2 = th
    else:
        px2 = px + (v / w) * (np.sin(th + w * dt) - np.sin(th))
        py2 = py - (v / w) * (np.cos(th + w * dt) - np.cos(th))
        th2 = th + w * dt
    return np.array([px2, py2, wrap_angle(th2)], dtype=float)


def jacobian_motion_wrt_state(x, u):
    px, py, th = x
    v, w, dt = u
    Fx = np.eye(3, dtype=float)
    if abs(w) < 1e-12:
        Fx[0, 2] = -v * dt * np.sin(th)
        Fx[1, 2] = v * dt * np.cos(th)
    else:
        th2 = th + w * dt
        Fx[0, 2] = (v / w) * (np.cos(th2) - np.cos(th))
        Fx[1, 2] = (v / w) * (np.sin(th2) - np.sin(th))
    return Fx


def jacobian_motion_wrt_control(x, u, eps=1e-6):
    """Control Jacobian by central differences of the seed's motion model (dense reference only)."""
    J = np.zeros((3, 2))
    for j in range(2):
        du = np.zeros(3)
        du[j] = eps
        d = motion_model(x, u + du) - motion_model(x, u - du)
        d[2] = wrap_angle(d[2])
        J[:, j] = d / (2 * eps)
    return J


def measurement_model_pose_landmark(x, mi):
    px, py, th = x
    mx, my = mi
    dx = mx - px
    dy = my - py
    r = np.sqrt(dx * dx + dy * dy)
    b = np.arctan2(dy, dx) - th
    return np.array([r, wrap_angle(b)], dtype=float)


def jacobian_measurement_wrt_pose_and_landmark(x, mi):
    px, py, th = x
    mx, my = mi
    dx = mx - px
    dy = my - py
    q = dx * dx + dy * dy
    r = np.sqrt(q)
    if q < 1e-12:
        q = 1e-12
        r = np.sqrt(q)
    Hx = np.array([[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]], dtype=float)
    Hm = np.array([[dx / r, dy / r], [-dy / q, dx / q]], dtype=float)
    return Hx, Hm


def ekf_slam_predict(y, P, u, Q_pose):
    n = y.size
    x = y[:3].copy()
    m = y[3:].copy()
    Fx = jacobian_motion_wrt_state(x, u)
    x_pred = motion_model(x, u)
    F = np.eye(n, dtype=float)
    F[:3, :3] = Fx
    Q = np.zeros((n, n), dtype=float)
    Q[:3, :3] = Q_pose
    y_pred = np.concatenate([x_pred, m])
    P_pred = F @ P @ F.T + Q
    return y_pred, P_pred


def ekf_slam_update_landmark(y, P, z, landmark_id, R_meas):
    """The seed's single-landmark update (Joseph form), ``landmark_id`` being the slot index."""
    n = y.size
    x = y[:3]
    idx = 3 + 2 * landmark_id
    mi = y[idx : idx + 2]
    z_hat = measurement_model_pose_landmark(x, mi)
    innov = np.array([z[0] - z_hat[0], wrap_angle(z[1] - z_hat[1])], dtype=float)
    Hx, Hm = jacobian_measurement_wrt_pose_and_landmark(x, mi)
    H = np.zeros((2, n), dtype=float)
    H[:, :3] = Hx
    H[:, idx : idx + 2] = Hm
    S = H @ P @ H.T + R_meas
    K = P @ H.T @ np.linalg.inv(S)
    y_upd = y + K @ innov
    y_upd[2] = wrap_angle(y_upd[2])
    eye = np.eye(n, dtype=float)
    P_upd = (eye - K @ H) @ P @ (eye - K @ H).T + K @ R_meas @ K.T
    return y_upd, P_upd


def stacked_update(y, P, zs, slots, R_meas):
    """Dense stacked update of several observations (slot indices), linearised at ``y``."""
    n = y.size
    k = len(slots)
    H = np.zeros((2 * k, n))
    nu = np.zeros(2 * k)
    for i, (z, s) in enumerate(zip(zs, slots)):
        idx = 3 + 2 * s
        zh = measurement_model_pose_landmark(y[:3], y[idx : idx + 2])
        Hx, Hm = jacobian_measurement_wrt_pose_and_landmark(y[:3], y[idx : idx + 2])
        H[2 * i : 2 * i + 2, :3] = Hx
        H[2 * i : 2 * i + 2, idx : idx + 2] = Hm
        nu[2 * i] = z[0] - zh[0]
        nu[2 * i + 1] = wrap_angle(z[1] - zh[1])
    R = np.kron(np.eye(k), R_meas)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    y2 = y + K @ nu
    y2[2] = wrap_angle(y2[2])
    P2 = (np.eye(n) - K @ H) @ P
    return y2, 0.5 * (P2 + P2.T), nu, S, H


def add_landmark(y, P, z, R_meas):
    """Dense augmentation with the inverse observation model (full n x n rebuild)."""
    x, yy, th = y[:3]
    r, b = z
    a = th + b
    m = np.array([x + r * np.cos(a), yy + r * np.sin(a)])
    Gx = np.array([[1, 0, -r * np.sin(a)], [0, 1, r * np.cos(a)]])
    Gz = np.array([[np.cos(a), -r * np.sin(a)], [np.sin(a), r * np.cos(a)]])
    n = y.size
    J = np.zeros((n + 2, n))
    J[:n, :n] = np.eye(n)
    J[n:, :3] = Gx
    P2 = J @ P @ J.T
    P2[n:, n:] += Gz @ R_meas @ Gz.T
    return np.concatenate([y, m]), P2
