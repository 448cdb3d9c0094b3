"""Real data end to end: import, in-process replay, smoothing and evaluation of every MRCLAM
dataset-6 robot and of Victoria Park. One JSON line per run; each MRCLAM robot also with the
standard EKF (no FEJ) and with the true map (localisation only), for comparison.

Usage: python benchmarks/datasets.py --json [--datasets ../shared/datasets]
"""

import argparse
import json
import pathlib
import tempfile
import time

import numpy as np
from threadpoolctl import threadpool_limits

from nodes.estimator import filter_config
from schemas import FilterStats, Keys, MapEstimate, PoseEstimate, decode
from schemas.errors import ZslamError
from schemas.scenario import parse_scenario
from slamcore import EkfSlam, Observation
from zslam.evaluate import Evaluation, align_se2
from zslam.importers import import_mrclam, import_victoria_park, write_import
from zslam.logread import read_log
from zslam.replay import ReplayInputs, replay_in_process
from zslam.smooth import smooth_log

ROOT = pathlib.Path(__file__).resolve().parents[1]


def run(res, tmp: pathlib.Path, name: str) -> tuple[dict, pathlib.Path]:
    src, est = tmp / f"{name}.mcap", tmp / f"{name}.est.mcap"
    write_import(res, src, Keys("zslam"), name, "benchmarks/datasets.py")
    t0 = time.perf_counter()
    out = replay_in_process(ReplayInputs(src), est)
    return {"events": out["events"], "replay_s": round(time.perf_counter() - t0, 2)}, est


def smoothed(tmp: pathlib.Path, name: str) -> dict:
    """The same log through ``zslam smooth`` (the whole run re-estimated at once), scored."""
    out = tmp / f"{name}.smoothed.mcap"
    summary = smooth_log(ReplayInputs(tmp / f"{name}.mcap"), out)
    fields = {"smooth_s": summary["seconds"], "smooth_iterations": summary["iterations"],
              "smooth_outliers": summary["outliers"], "smooth_sightings": summary["sightings"]}
    try:
        rep = Evaluation(out).report()
    except ZslamError:  # no ground truth (Victoria Park)
        return fields
    return {**fields, "smoothed_ate_aligned_rmse_m": round(rep["ate_aligned_rmse_m"], 4),
            "smoothed_improvement_over_dead_reckoning": round(rep["improvement_over_dead_reckoning"], 2),
            "smoothed_nees_mean": round(rep["nees_mean"], 2),
            "smoothed_landmark_aligned_rmse_m": round(rep["landmark_aligned_rmse_m"], 4)}


def standard_ekf(tmp: pathlib.Path, name: str) -> dict:
    """The same log through the standard EKF (Jacobians at the current estimates, not FEJ)."""
    inputs = ReplayInputs(tmp / f"{name}.mcap", estimator={"method": "ekf"})
    est = tmp / f"{name}.standard.mcap"
    replay_in_process(inputs, est)
    rep = Evaluation(est).report()
    return {"standard_ekf_ate_aligned_rmse_m": round(rep["ate_aligned_rmse_m"], 4),
            "standard_ekf_nees_mean": round(rep["nees_mean"], 2),
            "standard_ekf_landmark_aligned_rmse_m": round(rep["landmark_aligned_rmse_m"], 4)}


def known_map_localisation(res) -> dict:
    """The same data and filter, but starting from the true map (localisation only), straight
    through slamcore: what the odometry and camera allow once mapping errors are out of the way.
    Also how much of the run the robot spends more than 5 s from its last landmark sighting."""
    sc = parse_scenario(res.scenario_toml)
    e = sc.estimator
    cfg = filter_config(e)
    layout = next(m for k, m in res.messages if k.endswith("truth/landmarks"))
    ids = [lm.id for lm in layout.landmarks]
    n = 3 + 2 * len(ids)
    mean = np.r_[sc.robot.initial_pose, np.array([(lm.x, lm.y) for lm in layout.landmarks]).ravel()]
    cov = np.eye(n) * 1e-6
    cov[:3, :3] = np.diag(np.square(e.initial_pose_std))
    ekf = EkfSlam.from_prior(cfg, mean, cov, ids)
    inputs = sorted(((m.stamp_ns, k.endswith("scan"), m) for k, m in res.messages if k.endswith(("/odom", "/scan"))),
                    key=lambda x: x[:2])
    truth = np.array([(m.stamp_ns, m.x, m.y) for k, m in res.messages if k.endswith("truth/pose")], dtype=float)
    est, scan_t = [], []
    for t, is_scan, m in inputs:
        if is_scan:
            ekf.update([Observation(o.range, o.bearing, o.landmark_id, o.range_std, o.bearing_std)
                        for o in m.observations], m.range_std, m.bearing_std)
            scan_t.append(t)
        else:
            ekf.predict(m.v, m.omega, m.dt, m.v_std, m.omega_std)
        if truth[0, 0] <= t <= truth[-1, 0]:
            est.append((t, *ekf.pose[:2]))
    est = np.array(est, dtype=float)
    gt = np.stack([np.interp(est[:, 0], truth[:, 0], truth[:, 1]), np.interp(est[:, 0], truth[:, 0], truth[:, 2])], 1)
    R, t = align_se2(est[:, 1:], gt)
    scan_t = np.array(scan_t, dtype=float)
    last = np.searchsorted(scan_t, est[:, 0], side="right") - 1
    since = np.where(last >= 0, est[:, 0] - scan_t[np.maximum(last, 0)], np.inf) / 1e9
    aligned_rmse = float(np.sqrt(np.mean(np.sum((est[:, 1:] @ R.T + t - gt) ** 2, 1))))
    return {"known_map_ate_aligned_rmse_m": round(aligned_rmse, 4),
            "time_over_5s_from_a_sighting": round(float(np.mean(since > 5.0)), 3)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON lines (default)")
    ap.add_argument("--datasets", default=str(ROOT.parent / "shared" / "datasets"))
    args = ap.parse_args()
    base = pathlib.Path(args.datasets)
    threadpool_limits(1)
    ates, known_ates, standard_ates, smoothed_ates = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for robot in range(1, 6):
            res = import_mrclam(base / "utias_mrclam" / "MRCLAM_Dataset6", robot)
            timing, est = run(res, tmp, f"mrclam6_robot{robot}")
            rep = Evaluation(est).report()
            ates.append(rep["ate_aligned_rmse_m"])
            known = known_map_localisation(res)
            known_ates.append(known["known_map_ate_aligned_rmse_m"])
            standard = standard_ekf(tmp, f"mrclam6_robot{robot}")
            standard_ates.append(standard["standard_ekf_ate_aligned_rmse_m"])
            smooth = smoothed(tmp, f"mrclam6_robot{robot}")
            smoothed_ates.append(smooth["smoothed_ate_aligned_rmse_m"])
            print(json.dumps({"dataset": "MRCLAM6", "robot": robot, **timing,
                              **{k: round(v, 4) if isinstance(v, float) else v for k, v in rep.items()}, **known,
                              **standard, **smooth,
                              "calibration": {k: v for k, v in res.counts.items() if k.startswith("calibrated")}}),
                  flush=True)
        print(json.dumps({"dataset": "MRCLAM6", "mean_ate_aligned_rmse_m": round(float(np.mean(ates)), 4),
                          "mean_known_map_ate_aligned_rmse_m": round(float(np.mean(known_ates)), 4),
                          "mean_standard_ekf_ate_aligned_rmse_m": round(float(np.mean(standard_ates)), 4),
                          "mean_smoothed_ate_aligned_rmse_m": round(float(np.mean(smoothed_ates)), 4)}))
        res = import_victoria_park(base / "victoria_park_gtsam" / "victoria_park.txt")
        timing, est = run(res, tmp, "victoria_park")
        smooth = smoothed(tmp, "victoria_park")
        filtered, smoothed_log = read_log(est), read_log(tmp / "victoria_park.smoothed.mcap")
        print(json.dumps({"dataset": "VictoriaPark", **timing, **smooth, **map_plausibility(filtered),
                          **{f"smoothed_{k}": v for k, v in map_plausibility(smoothed_log).items()},
                          "smoothed_path_from_filtered_max_m": round(float(np.max(np.linalg.norm(
                              path(filtered) - path(smoothed_log), axis=1))), 2)}))


def path(contents) -> np.ndarray:
    """The estimated positions of a read log."""
    return np.array([(p.x, p.y) for p in (decode(PoseEstimate, d) for t, _, _, d in contents.messages
                                          if t.endswith("estimate/pose"))])


def map_plausibility(contents) -> dict:
    """Without ground truth: the sightings used, the map's size, the path's extent and closure, and
    how far the landmarks lie from the path (a tree the laser saw is within its 30-50 m range)."""
    stats = [decode(FilterStats, d) for t, _, _, d in contents.messages if t.endswith("estimate/stats")]
    final_map = [decode(MapEstimate, d) for t, _, _, d in contents.messages if t.endswith("estimate/map")][-1]
    poses = path(contents)
    lm = np.array([(m.x, m.y) for m in final_map.landmarks])
    near = np.min(np.linalg.norm(lm[:, None, :] - poses[None, ::10, :], axis=2), axis=1)
    return {"landmarks": len(final_map.landmarks),
            "sightings_accepted": sum(s.accepted for s in stats),
            "sightings_rejected": sum(s.rejected for s in stats),
            "extent_m": np.round(np.ptp(poses, axis=0), 1).tolist(),
            "start_to_end_m": round(float(np.linalg.norm(poses[-1] - poses[0])), 2),
            "landmark_to_path_median_m": round(float(np.median(near)), 2),
            "landmark_to_path_max_m": round(float(near.max()), 2)}


if __name__ == "__main__":
    main()
