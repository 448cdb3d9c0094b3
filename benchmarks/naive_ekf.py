"""Two anchors for ``zslam replay``: a plain textbook numpy EKF-SLAM loop over a log's inputs (the
baseline a user would write in an afternoon) and the largest numerical difference between the
estimates of two logs (a speed change may differ from the old estimates only by rounding).

The loop is dense and per event, as in the seed's lesson: a predict is ``F P F^T + Q`` over the
whole state, each known sighting a Joseph-form update with a 2 x n Jacobian, a new landmark a
dense augmentation. Its inputs are decoded before the clock starts, and nothing is written:
it is the estimator's arithmetic alone.

Usage: python -m benchmarks.naive_ekf LOG [--against OTHER.mcap]
"""

import argparse
import json
import math
import time

import msgspec
import numpy as np

from schemas import Odometry, RangeBearingScan
from zslam.logread import read_log


def decoded_inputs(path) -> tuple[list, dict]:
    """The log's odom and scan messages in log order, decoded, and its estimator settings."""
    from zslam.logread import scenario_of

    contents = read_log(path)
    scenario, _ = scenario_of(contents)
    out = []
    for topic, _, _, data in contents.messages:
        if topic.endswith("/odom"):
            out.append(msgspec.json.decode(data, type=Odometry))
        elif topic.endswith("/scan"):
            out.append(msgspec.json.decode(data, type=RangeBearingScan))
    return out, scenario


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def naive_loop(inputs, est, initial_pose=(0.0, 0.0, 0.0)) -> tuple[float, np.ndarray]:
    """Run the textbook loop over decoded ``inputs``; returns (seconds, final mean)."""
    y = np.array(initial_pose, dtype=float)
    P = np.diag(np.square(est.initial_pose_std))
    slot: dict[int, int] = {}
    t0 = time.perf_counter()
    for msg in inputs:
        n = y.size
        if isinstance(msg, Odometry):
            v, w, dt = msg.v, msg.omega, msg.dt
            sv = est.v_std if msg.v_std is None else msg.v_std
            sw = est.omega_std if msg.omega_std is None else msg.omega_std
            th = y[2]
            F = np.eye(n)
            F[0, 2] = -v * dt * math.sin(th)
            F[1, 2] = v * dt * math.cos(th)
            G = np.zeros((n, 2))
            G[0, 0], G[1, 0], G[2, 1] = dt * math.cos(th), dt * math.sin(th), dt
            y = y.copy()
            y[0] += v * dt * math.cos(th)
            y[1] += v * dt * math.sin(th)
            y[2] = _wrap(th + w * dt)
            P = F @ P @ F.T + G @ np.diag([sv * sv, sw * sw]) @ G.T
            continue
        rs = est.range_std if msg.range_std is None else msg.range_std
        bs = est.bearing_std if msg.bearing_std is None else msg.bearing_std
        R = np.diag([rs * rs, bs * bs])
        for ob in msg.observations:
            n = y.size
            x, yy, th = y[:3]
            if ob.landmark_id not in slot:
                a = th + ob.bearing
                c, s = math.cos(a), math.sin(a)
                J = np.zeros((n + 2, n))
                J[:n, :n] = np.eye(n)
                J[n:, :3] = [[1, 0, -ob.range * s], [0, 1, ob.range * c]]
                Gz = np.array([[c, -ob.range * s], [s, ob.range * c]])
                P = J @ P @ J.T
                P[n:, n:] += Gz @ R @ Gz.T
                y = np.concatenate([y, [x + ob.range * c, yy + ob.range * s]])
                slot[ob.landmark_id] = n
                continue
            i = slot[ob.landmark_id]
            dx, dy = y[i] - x, y[i + 1] - yy
            q = dx * dx + dy * dy
            r = math.sqrt(q)
            H = np.zeros((2, n))
            H[:, :3] = [[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]]
            H[:, i:i + 2] = [[dx / r, dy / r], [-dy / q, dx / q]]
            nu = np.array([ob.range - r, _wrap(ob.bearing - _wrap(math.atan2(dy, dx) - th))])
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            y = y + K @ nu
            y[2] = _wrap(y[2])
            IKH = np.eye(n) - K @ H
            P = IKH @ P @ IKH.T + K @ R @ K.T
    return time.perf_counter() - t0, y


def largest_difference(path_a, path_b) -> dict:
    """The largest absolute difference of every number in the estimate messages of two logs,
    per channel, message by message in seq order (None where the message counts differ)."""
    from zslam.diff import _by_suffix

    a, b = _by_suffix(path_a), _by_suffix(path_b)
    out = {}
    for channel in a:
        if len(a[channel]) != len(b[channel]):
            out[channel] = None
            continue
        worst = 0.0
        for ma, mb in zip(a[channel], b[channel]):
            if ma[2] != mb[2]:
                worst = max(worst, _max_abs(json.loads(ma[2]), json.loads(mb[2])))
        out[channel] = worst
    return out


def _max_abs(x, y) -> float:
    if isinstance(x, dict):
        return max((_max_abs(x[k], y.get(k)) for k in x), default=0.0) if isinstance(y, dict) else math.inf
    if isinstance(x, list):
        if not isinstance(y, list) or len(x) != len(y):
            return math.inf
        return max((_max_abs(p, q) for p, q in zip(x, y)), default=0.0)
    if isinstance(x, (int, float)) and isinstance(y, (int, float)):
        return abs(float(x) - float(y))
    return 0.0 if x == y else math.inf


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--against", help="another log whose estimates to compare numerically")
    args = ap.parse_args()
    inputs, scenario = decoded_inputs(args.log)
    seconds, _ = naive_loop(inputs, scenario.estimator, scenario.robot.initial_pose)
    result = {"events": len(inputs), "naive_events_per_s": round(len(inputs) / seconds)}
    if args.against:
        result["largest_difference"] = largest_difference(args.log, args.against)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
