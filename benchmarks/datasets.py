"""Real data end to end, and the validation protocol for settings fitted on one run.

For each robot K: calibrate on MRCLAM dataset 6 against its Vicon truth (``zslam calibrate``),
then
- dataset 6 (in-sample): the filter's aligned ATE beside iSAM2's causal estimate on the same
  inputs (benchmarks/anchors.py, gtsam from the ``bench`` extra), the smoother, the standard
  EKF and the right-invariant EKF, localisation on the true map, and the filter with the
  nominal values instead;
- datasets 1, 4 and 9 (no robot truth), with the dataset-6 calibration: the filter's, the
  right-invariant EKF's and the smoother's map error against the landmark truth (rigid
  alignment), NIS per dof, rejections,
  the filter-vs-smoother and iSAM2-causal-vs-smoother trajectory differences.
Then Victoria Park. One JSON line per run and a summary line with the targets counted.

Usage: python -m benchmarks.datasets --json [--robots 1 2] [--validation 1 4 9] [--datasets DIR]
"""

import argparse
import json
import pathlib
import tempfile
import time

import numpy as np
from threadpoolctl import threadpool_limits

from benchmarks.anchors import batch_lm, isam2_causal, without_outliers
from nodes.estimator import filter_config
from schemas import FilterStats, Keys, LandmarkLayout, MapEstimate, PoseEstimate, decode
from schemas.errors import ZslamError
from schemas.scenario import parse_scenario
from slamcore import EkfSlam, Observation
from slamcore.smoother import keyframe_nodes
from zslam.evaluate import Evaluation, align_se2, map_score, rmse, truth_at
from zslam.importers import fit_calibration, import_mrclam, import_victoria_park, read_mrclam, write_import
from zslam.logread import read_log
from zslam.replay import ReplayInputs, estimator_logic, feed, replay_in_process
from zslam.smooth import SmoothingProblem, smooth_log

ROOT = pathlib.Path(__file__).resolve().parents[1]
NO_REANCHOR = {"reanchor_on_repair": False}  # the import's filter without re-anchoring, beside it on every run


def run(res, tmp: pathlib.Path, name: str) -> tuple[dict, pathlib.Path]:
    src, est = tmp / f"{name}.mcap", tmp / f"{name}.est.mcap"
    write_import(res, src, Keys("zslam"), name, "benchmarks/datasets.py")
    t0 = time.perf_counter()
    out = replay_in_process(ReplayInputs(src), est)
    return {"events": out["events"], "replay_s": round(time.perf_counter() - t0, 2),
            "filter_landmarks_remapped": out["landmarks_remapped"], "filter_relocalised": out["relocalised"]}, est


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


def other_method(tmp: pathlib.Path, name: str, estimator: dict, prefix: str) -> dict:
    """The same log through the estimator with other ``estimator`` settings (``method = ekf``:
    the standard EKF, Jacobians at the current estimates; ``riekf``: the right-invariant EKF;
    ``reanchor_on_repair = false``: the import's filter not re-anchored on the causal solve):
    aligned ATE and NEES where there is truth, else the map against the landmark truth and NIS;
    keys start with ``prefix``."""
    inputs = ReplayInputs(tmp / f"{name}.mcap", estimator=estimator)
    est = tmp / f"{name}.{prefix.rstrip('_')}.mcap"
    replay_in_process(inputs, est)
    evaluation = Evaluation(est, require_truth=False)
    rep = evaluation.report()
    if not evaluation.has_truth:
        return without_truth(rep, prefix)
    return {f"{prefix}ate_aligned_rmse_m": round(rep["ate_aligned_rmse_m"], 4),
            f"{prefix}nees_mean": round(rep["nees_mean"], 2),
            f"{prefix}landmark_aligned_rmse_m": round(rep["landmark_aligned_rmse_m"], 4)}


def known_map_localisation(res) -> dict:
    """The same data and filter, but starting from the true map (localisation only), straight
    through slamcore: what the odometry and camera allow once mapping errors are out of the way.
    Also how much of the run the robot spends more than 5 s from its last landmark sighting."""
    sc = parse_scenario(res.scenario_toml)
    e = sc.estimator
    cfg = filter_config(e)
    layout = next(m for k, m in res.messages if k.endswith("truth/landmarks"))
    ids = [lm.id for lm in layout.landmarks]
    r = cfg.robot_states  # the pose, and a turn-rate bias (about 0) if the config estimates one
    n = r + 2 * len(ids)
    mean = np.r_[sc.robot.initial_pose, np.zeros(r - 3), np.array([(lm.x, lm.y) for lm in layout.landmarks]).ravel()]
    cov = np.eye(n) * 1e-6
    cov[:3, :3] = np.diag(np.square(e.initial_pose_std))
    if e.turn_bias_std is not None:
        cov[3, 3] = e.turn_bias_std ** 2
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


def causal_anchor(log: pathlib.Path, truth: np.ndarray | None) -> tuple[dict, np.ndarray]:
    """iSAM2's causal estimate on the log's inputs (benchmarks/anchors.py): its CPU time, its
    aligned ATE where there is truth, and its positions at the filter's pose stamps."""
    inputs = ReplayInputs(log)
    steps = list(feed(estimator_logic(inputs), inputs, inputs.events, None))
    problem = SmoothingProblem(inputs, [kd for *_, released in steps for kd in released])
    t0 = time.process_time()
    poses = isam2_causal(problem)
    out = {"isam2_causal_cpu_s": round(time.process_time() - t0, 2)}
    stamps = np.array([p.stamp_ns for p in problem.filter_poses], dtype=float)
    xy = poses[np.array(problem.node_of_pose), :2]
    last = np.r_[stamps[1:] != stamps[:-1], True]  # the last estimate at a stamp, as zslam eval takes it
    stamps, xy = stamps[last], xy[last]
    if truth is not None:
        inside = (stamps >= truth[0, 0]) & (stamps <= truth[-1, 0])
        gt = truth_at(stamps[inside], truth)[:, :2]
        R, t = align_se2(xy[inside], gt)
        out["isam2_causal_ate_aligned_rmse_m"] = round(rmse(xy[inside] @ R.T + t - gt), 4)
    return out, xy


def smoother_against_gtsam(log: pathlib.Path, truth: np.ndarray | None) -> dict:
    """``zslam smooth``'s solution beside GTSAM's Levenberg-Marquardt on the smoother's own
    keyframe problem (benchmarks/anchors.py, with Marquardt's damping so that it converges on
    every run), both from the filter's estimates: on the sightings
    the smoother kept (plain least squares: the smoother's final objective, so the two answers
    should agree), and on all of them under a Huber kernel (k = 1.345). Scored at the keyframes
    (aligned ATE where there is truth) and by the map against the landmark truth.

    The plain LM runs with GTSAM's BetweenFactorPose2 (``gtsam_lm``: its odometry residual is the
    SE(2) logarithm, the smoother's is in the start pose's frame, equal to first order); GTSAM's
    objective at both answers says which is the lower on it. Where the smoother is not within 1%
    of that (:func:`within_1pct`), it runs again with the smoother's residual as CustomFactors
    (``gtsam_lm_same_residual``: the smoother's objective exactly, so only the solvers differ;
    minutes on a full robot, a Python callback per factor)."""
    inputs = ReplayInputs(log)
    steps = list(feed(estimator_logic(inputs), inputs, inputs.events, None))
    problem = SmoothingProblem(inputs, [kd for *_, released in steps for kd in released])
    t0 = time.process_time()
    ours = problem.solve()
    out = {"smoother_cpu_s": round(time.process_time() - t0, 2)}
    layout = next(decode(LandmarkLayout, data) for suffix, _, _, data in inputs.truth if suffix == "truth/landmarks")
    true_lms = {lm.id: (lm.x, lm.y) for lm in layout.landmarks}
    inliers = without_outliers(problem, ours.outliers)
    stamps = np.array([p.stamp_ns for p in problem.filter_poses], dtype=float)
    stamp_of_node = dict(zip(problem.node_of_pose, stamps))  # the last filter estimate at each node
    raw = {}  # unrounded ATEs
    ours_lms = dict(zip(ours.landmark_ids, map(tuple, ours.landmarks)))
    ours_map = map_score(ours_lms, true_lms)["map_aligned_rmse_m"]
    out["smoother_map_aligned_rmse_m"] = round(ours_map, 4)
    keys = keyframe_nodes(len(problem.init_poses), problem.sightings.node)  # the smoother's, outliers' nodes too

    def lm(label: str, prob, huber: bool, same_residual: bool = False) -> None:
        t0 = time.process_time()
        kfs, poses, lms, iterations, errors = batch_lm(prob, problem.init_poses, problem.mapped, huber,
                                                       diagonal_damping=True, frame_residual=same_residual,
                                                       keyframes=keys,
                                                       also_at=None if huber else (ours.poses, ours_lms))
        out[f"{label}_cpu_s"] = round(time.process_time() - t0, 2)
        out[f"{label}_iterations"] = iterations
        if not huber:  # the smoother's final objective: which of the two minima is the lower
            out[f"{label}_objective"] = round(errors["final"], 3)
            out[f"smoother_on_{label}_objective"] = round(errors["also_at"], 3)
        map_rmse = map_score(lms, true_lms)["map_aligned_rmse_m"]
        out[f"{label}_map_aligned_rmse_m"] = round(map_rmse, 4)
        if truth is not None:
            t = np.array([stamp_of_node.get(k, -1.0) for k in kfs])  # node 0, the prior, has no stamp
            inside = (t >= truth[0, 0]) & (t <= truth[-1, 0])
            for name, xy in ((label, poses[:, :2]), (f"smoother_at_{label}_keyframes", ours.poses[kfs, :2])):
                gt = truth_at(t[inside], truth)[:, :2]
                R, tr = align_se2(xy[inside], gt)
                ate = rmse(xy[inside] @ R.T + tr - gt)
                out[f"{name}_ate_aligned_rmse_m"] = round(ate, 4)
                raw[name] = ate
        if not huber:
            out[f"smoother_vs_{label}_map_relative_difference"] = round(ours_map / map_rmse - 1.0, 4)
            if truth is not None:
                out[f"smoother_vs_{label}_ate_relative_difference"] = round(
                    raw[f"smoother_at_{label}_keyframes"] / raw[label] - 1.0, 4)

    lm("gtsam_lm", inliers, False)
    lm("gtsam_lm_huber", problem, True)
    if not within_1pct(out, "gtsam_lm"):  # GTSAM again on the smoother's residual (slow: a Python callback per factor)
        lm("gtsam_lm_same_residual", inliers, False, same_residual=True)
    return out


def within_1pct(r: dict, label: str) -> bool:
    """The smoother's map and ATE (where there is truth) within 1% of GTSAM LM's (``label``), and
    its answer within 1% of GTSAM's objective there, or lower."""
    return (abs(r[f"smoother_vs_{label}_map_relative_difference"]) <= 0.01
            and abs(r.get(f"smoother_vs_{label}_ate_relative_difference", 0.0)) <= 0.01
            and r[f"smoother_on_{label}_objective"] <= r[f"{label}_objective"] * 1.01)


def trajectory_difference(a: Evaluation, b_xy: np.ndarray) -> float:
    """RMSE [m] between two estimates of one run at the same stamps, after the best rigid
    alignment: both start in the same gauge, but a smoother may rotate the whole solution
    against a weak prior (the rotation costs it little where the first poses see nothing)."""
    R, t = align_se2(a.est[:, :2], b_xy)
    return round(rmse(a.est[:, :2] @ R.T + t - b_xy), 4)


def without_truth(rep: dict, prefix: str) -> dict:
    keep = ("map_aligned_rmse_m", "map_max_error_m", "map_labels_at_another_landmark",
            "map_aligned_rmse_without_those_labels_m", "nis_per_dof_mean", "nis_within_95_percent",
            "sightings_rejected", "rejected_fraction")
    return {f"{prefix}{k}": round(rep[k], 4) if isinstance(rep[k], float) else rep[k] for k in keep if k in rep}


def validation_run(base: pathlib.Path, tmp: pathlib.Path, dataset: int, robot: int, cal) -> dict:
    """One robot of a run without Vicon, imported with the dataset-6 calibration: filter, smoother
    and iSAM2-causal, scored by the map against the landmark truth and by NIS."""
    name = f"mrclam{dataset}_robot{robot}"
    res = import_mrclam(base / "utias_mrclam" / f"MRCLAM_Dataset{dataset}", robot, calibration=cal)
    timing, est = run(res, tmp, name)
    smooth = smoothed(tmp, name)
    filt = Evaluation(est, require_truth=False)
    sm = Evaluation(tmp / f"{name}.smoothed.mcap", require_truth=False)
    anchor, anchor_xy = causal_anchor(tmp / f"{name}.mcap", None)
    gtsam_lm = smoother_against_gtsam(tmp / f"{name}.mcap", None)
    frep, srep = filt.report(), sm.report()
    return {"dataset": f"MRCLAM{dataset}", "robot": robot, "calibration": f"MRCLAM6 robot {robot}", **timing,
            **without_truth(frep, "filter_"), **without_truth(srep, "smoother_"),
            **other_method(tmp, name, {"method": "riekf"}, "riekf_"),
            **other_method(tmp, name, NO_REANCHOR, "no_reanchor_"),
            "smoother_iterations": smooth["smooth_iterations"],
            "filter_vs_smoother_aligned_rmse_m": trajectory_difference(filt, sm.est[:, :2]),
            "isam2_causal_vs_smoother_aligned_rmse_m": trajectory_difference(sm, anchor_xy),
            "isam2_causal_cpu_s": anchor["isam2_causal_cpu_s"], **gtsam_lm,
            "filter_map_errors_m": frep.get("map_errors_m", {}),
            "smoother_map_errors_m": srep.get("map_errors_m", {})}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON lines (default)")
    ap.add_argument("--datasets", default=str(ROOT.parent / "shared" / "datasets"))
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--validation", type=int, nargs="*", default=[1, 4, 9],
                    help="MRCLAM runs without Vicon to apply the dataset-6 calibration to")
    ap.add_argument("--no-victoria-park", action="store_true")
    args = ap.parse_args()
    base = pathlib.Path(args.datasets)
    ds6 = base / "utias_mrclam" / "MRCLAM_Dataset6"
    threadpool_limits(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for robot in args.robots:
            cal = fit_calibration(read_mrclam(ds6, robot))
            res = import_mrclam(ds6, robot, calibration=cal)  # in-sample: fitted on this run's truth
            name = f"mrclam6_robot{robot}"
            timing, est = run(res, tmp, name)
            rep = Evaluation(est).report()
            known = known_map_localisation(res)
            standard = other_method(tmp, name, {"method": "ekf"}, "standard_ekf_")
            invariant = other_method(tmp, name, {"method": "riekf"}, "riekf_")
            unanchored = other_method(tmp, name, NO_REANCHOR, "no_reanchor_")
            smooth = smoothed(tmp, name)
            truth = np.array([(m.stamp_ns, m.x, m.y, m.theta) for k, m in res.messages
                              if k.endswith("truth/pose")], dtype=float)
            anchor, _ = causal_anchor(tmp / f"{name}.mcap", truth)
            anchor.update(smoother_against_gtsam(tmp / f"{name}.mcap", truth))
            nominal_res = import_mrclam(ds6, robot)
            _, nominal_est = run(nominal_res, tmp, f"{name}_nominal")
            nominal = Evaluation(nominal_est).report()
            row = {"dataset": "MRCLAM6", "robot": robot, "calibration": "in-sample", **timing,
                   **{k: round(v, 4) if isinstance(v, float) else v for k, v in rep.items()}, **known,
                   **standard, **invariant, **unanchored, **smooth, **anchor,
                   "filter_over_isam2_causal": round(rep["ate_aligned_rmse_m"]
                                                     / anchor["isam2_causal_ate_aligned_rmse_m"], 3),
                   "riekf_over_isam2_causal": round(invariant["riekf_ate_aligned_rmse_m"]
                                                    / anchor["isam2_causal_ate_aligned_rmse_m"], 3),
                   "no_reanchor_over_isam2_causal": round(unanchored["no_reanchor_ate_aligned_rmse_m"]
                                                          / anchor["isam2_causal_ate_aligned_rmse_m"], 3),
                   "nominal_ate_aligned_rmse_m": round(nominal["ate_aligned_rmse_m"], 4),
                   "nominal_nees_mean": round(nominal["nees_mean"], 2),
                   "nominal_map_aligned_rmse_m": round(nominal.get("map_aligned_rmse_m", float("nan")), 4)}
            rows.append(row)
            print(json.dumps(row), flush=True)
            for dataset in args.validation:
                row = validation_run(base, tmp, dataset, robot, cal)
                rows.append(row)
                print(json.dumps(row), flush=True)
        print(json.dumps(summary(rows)), flush=True)
        if args.no_victoria_park:
            return
        res = import_victoria_park(base / "victoria_park_gtsam" / "victoria_park.txt")
        timing, est = run(res, tmp, "victoria_park")
        smooth = smoothed(tmp, "victoria_park")
        filtered, smoothed_log = read_log(est), read_log(tmp / "victoria_park.smoothed.mcap")
        print(json.dumps({"dataset": "VictoriaPark", **timing, **smooth, **map_plausibility(filtered),
                          **{f"smoothed_{k}": v for k, v in map_plausibility(smoothed_log).items()},
                          "smoothed_path_from_filtered_max_m": round(float(np.max(np.linalg.norm(
                              path(filtered) - path(smoothed_log), axis=1))), 2)}))


def summary(rows: list[dict]) -> dict:
    """Means per run and the issue's targets checked robot by robot."""
    out: dict = {"summary": True}
    six = [r for r in rows if r["dataset"] == "MRCLAM6"]
    if six:
        for k in ("ate_aligned_rmse_m", "isam2_causal_ate_aligned_rmse_m", "smoothed_ate_aligned_rmse_m",
                  "standard_ekf_ate_aligned_rmse_m", "nominal_ate_aligned_rmse_m"):
            out[f"MRCLAM6_mean_{k}"] = round(float(np.mean([r[k] for r in six])), 4)
        out["MRCLAM6_robots_within_1.1x_isam2_causal"] = sum(r["filter_over_isam2_causal"] <= 1.1 for r in six)
        out["MRCLAM6_mean_riekf_ate_aligned_rmse_m"] = round(float(np.mean([r["riekf_ate_aligned_rmse_m"]
                                                                           for r in six])), 4)
        out["MRCLAM6_robots_riekf_within_1.1x_isam2_causal"] = sum(r["riekf_over_isam2_causal"] <= 1.1 for r in six)
        out["MRCLAM6_robots_no_reanchor_within_1.1x_isam2_causal"] = sum(r["no_reanchor_over_isam2_causal"] <= 1.1
                                                                         for r in six)
    # the smoother against GTSAM's LM: ATE (where there is truth) and map within 1%, with GTSAM's
    # BetweenFactorPose2; and where not, with the smoother's own odometry residual (its objective exactly)
    out["runs_smoother_within_1pct_of_gtsam_lm"] = sum(
        abs(r["smoother_vs_gtsam_lm_map_relative_difference"]) <= 0.01
        and abs(r.get("smoother_vs_gtsam_lm_ate_relative_difference", 0.0)) <= 0.01 for r in rows)
    # on that GTSAM objective: the smoother's answer within 1% of GTSAM's, or lower
    out["runs_smoother_objective_within_1pct_of_gtsam_lm_or_lower"] = sum(
        r["smoother_on_gtsam_lm_objective"] <= r["gtsam_lm_objective"] * 1.01 for r in rows)
    rerun = ["gtsam_lm_same_residual_objective" in r for r in rows]
    out["runs_gtsam_lm_rerun_with_the_smoothers_residual"] = sum(rerun)
    out["runs_smoother_within_1pct_of_gtsam_lm_on_the_smoothers_objective"] = sum(
        within_1pct(r, "gtsam_lm_same_residual" if again else "gtsam_lm") for r, again in zip(rows, rerun))
    out["runs_compared_with_gtsam_lm"] = len(rows)
    for ds in sorted({r["dataset"] for r in rows} - {"MRCLAM6"}):
        sel = [r for r in rows if r["dataset"] == ds]
        out[f"{ds}_mean_filter_map_aligned_rmse_m"] = round(float(np.mean([r["filter_map_aligned_rmse_m"]
                                                                              for r in sel])), 4)
        out[f"{ds}_mean_smoother_map_aligned_rmse_m"] = round(float(np.mean([r["smoother_map_aligned_rmse_m"]
                                                                                for r in sel])), 4)
        out[f"{ds}_robots_filter_map_at_most_0.20m"] = sum(r["filter_map_aligned_rmse_m"] <= 0.20 for r in sel)
        # the same where the truth file itself has labels exchanged (dataset 1: 11 and 17), which
        # every estimator puts at each other's surveyed position: scored without those labels
        swapped = [r for r in sel if "filter_map_aligned_rmse_without_those_labels_m" in r]
        if swapped:
            out[f"{ds}_filter_labels_at_another_landmark"] = sorted(
                {int(i) for r in swapped for i in r["filter_map_labels_at_another_landmark"]})
            out[f"{ds}_robots_filter_map_at_most_0.20m_without_those_labels"] = sum(
                r.get("filter_map_aligned_rmse_without_those_labels_m", r["filter_map_aligned_rmse_m"]) <= 0.20
                for r in sel)
        out[f"{ds}_robots_filter_nis_per_dof_in_0.5_2"] = sum(0.5 <= r["filter_nis_per_dof_mean"] <= 2 for r in sel)
        out[f"{ds}_robots_riekf_map_at_most_0.20m_without_exchanged_labels"] = sum(
            r.get("riekf_map_aligned_rmse_without_those_labels_m", r["riekf_map_aligned_rmse_m"]) <= 0.20 for r in sel)
        out[f"{ds}_robots_riekf_nis_per_dof_in_0.5_2"] = sum(0.5 <= r["riekf_nis_per_dof_mean"] <= 2 for r in sel)
        out[f"{ds}_robots_no_reanchor_map_at_most_0.20m_without_exchanged_labels"] = sum(
            r.get("no_reanchor_map_aligned_rmse_without_those_labels_m", r["no_reanchor_map_aligned_rmse_m"]) <= 0.20
            for r in sel)
        out[f"{ds}_robots_no_reanchor_nis_per_dof_in_0.5_2"] = sum(0.5 <= r["no_reanchor_nis_per_dof_mean"] <= 2
                                                                   for r in sel)
    return out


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
