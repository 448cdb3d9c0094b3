"""The smoother against GTSAM on real runs, and its scaling with trajectory length.

Real runs (MRCLAM dataset 6, robots 1-5, with an in-sample calibration, and Victoria Park), each
from the filter's estimates, as ``zslam smooth`` does it: the CPU seconds of ``zslam smooth``'s
solve (keyframes, then the nodes between bridged, then the marginals of every node), of the
full problem (an odometry factor per control, converged to a 1e-8 relative decrease: the smoother
before keyframes),
and of GTSAM's Levenberg-Marquardt on the smoother's own keyframe problem and the sightings it kept
(benchmarks/anchors.py; the `bench` extra), all in this run (the two keyframe solvers' the best of
``REPEATS`` runs each); and how far the keyframe answer is from the full one (the
aligned ATE against Vicon where there is truth, and the largest position difference).

Scaling (``--scaling``): seconds per Levenberg-Marquardt iteration of the full problem against
trajectory length on a seeded simulated run; time ratios about the length ratios mean linear.

Usage: python -m benchmarks.smoother --json [--robots 1 2 3 4 5] [--no-victoria-park] [--scaling]
"""

import argparse
import json
import logging
import math
import pathlib
import tempfile
import time

import numpy as np
from threadpoolctl import threadpool_limits

from slamcore.simulation import sightings_of, simulated_run
from slamcore.smoother import smooth

ROOT = pathlib.Path(__file__).resolve().parents[1]

V_STD, W_STD, R_STD, B_STD, DT = 0.05, 0.03, 0.05, 0.01, 0.05
REPEATS = 3  # the keyframe solvers' times are the best of this many runs, ours and GTSAM's alike


def best_of(repeats: int, solve):
    """The least CPU time of ``repeats`` calls of ``solve()`` (the first also pays for the
    process's heap growing), and the last call's result."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.process_time()
        result = solve()
        best = min(best, time.process_time() - t0)
    return best, result


def real_run(log: pathlib.Path, truth: np.ndarray | None) -> dict:
    from benchmarks.anchors import batch_lm, without_outliers
    from zslam.evaluate import align_se2, rmse, truth_at
    from zslam.replay import ReplayInputs, estimator_logic, feed
    from zslam.smooth import SmoothingProblem

    inputs = ReplayInputs(log)
    steps = list(feed(estimator_logic(inputs), inputs, inputs.events, None))
    problem = SmoothingProblem(inputs, [kd for *_, released in steps for kd in released])
    out = {"poses": len(problem.init_poses), "sightings": len(problem.sightings.node)}
    solved = {}
    for label, keyframes, tolerance, repeats in (("smoother", True, 1e-6, REPEATS), ("full_problem", False, 1e-8, 1)):
        seconds, solved[label] = best_of(repeats, lambda k=keyframes, t=tolerance: problem.solve(
            keyframes=k, relative_decrease=t))
        out[f"{label}_cpu_s"] = round(seconds, 3)
        out[f"{label}_iterations"] = solved[label].iterations
    ours = solved["smoother"]
    inliers = without_outliers(problem, ours.outliers)
    seconds, (*_, gtsam_iterations, _) = best_of(REPEATS, lambda: batch_lm(inliers, problem.init_poses, problem.mapped,
                                                                        False))
    out["gtsam_keyframe_lm_cpu_s"] = round(seconds, 3)
    out["gtsam_keyframe_lm_iterations"] = gtsam_iterations
    out["smoother_over_gtsam_cpu"] = round(out["smoother_cpu_s"] / out["gtsam_keyframe_lm_cpu_s"], 2)
    a, b = ours.poses[:, :2], solved["full_problem"].poses[:, :2]
    gap = np.hypot(*(a - b).T)
    out["keyframe_vs_full_max_position_difference_m"] = round(float(gap.max()), 5)
    # bounds how far any trajectory error of the two can differ (the triangle inequality)
    out["keyframe_vs_full_rms_position_difference_m"] = round(float(np.sqrt(np.mean(gap ** 2))), 5)
    if truth is not None:
        stamps = np.array([p.stamp_ns for p in problem.filter_poses], dtype=float)
        nodes = np.array(problem.node_of_pose)
        inside = (stamps >= truth[0, 0]) & (stamps <= truth[-1, 0])
        gt = truth_at(stamps[inside], truth)[:, :2]
        for label, res in solved.items():
            xy = res.poses[nodes[inside], :2]
            R, t = align_se2(xy, gt)
            out[f"{label}_ate_aligned_rmse_m"] = round(rmse(xy @ R.T + t - gt), 5)
        out["keyframe_vs_full_ate_difference_m"] = round(
            abs(out["smoother_ate_aligned_rmse_m"] - out["full_problem_ate_aligned_rmse_m"]), 5)
    return out


def real_runs(datasets: pathlib.Path, robots, victoria_park: bool):
    from schemas import Keys
    from zslam.importers import import_mrclam, import_victoria_park, write_import

    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for robot in robots:
            res = import_mrclam(datasets / "utias_mrclam" / "MRCLAM_Dataset6", robot, self_calibrate=True)
            write_import(res, tmp / "run.mcap", Keys("zslam"), f"mrclam6-robot{robot}", "benchmarks/smoother.py")
            truth = np.array([(m.stamp_ns, m.x, m.y, m.theta) for k, m in res.messages if k.endswith("truth/pose")],
                             dtype=float)
            yield {"run": f"MRCLAM6 robot {robot}", **real_run(tmp / "run.mcap", truth)}
        if victoria_park:
            res = import_victoria_park(datasets / "victoria_park_gtsam" / "victoria_park.txt")
            write_import(res, tmp / "vp.mcap", Keys("zslam"), "victoria-park", "benchmarks/smoother.py")
            yield {"run": "Victoria Park", **real_run(tmp / "vp.mcap", None)}


def scaling(lengths):
    per_iteration = []
    for n in lengths:
        rng = np.random.default_rng(0)
        controls, rows, truth, lms = simulated_run(rng, n, DT, V_STD, W_STD, R_STD, B_STD, scan_every=10)
        init = truth + rng.normal(0, [0.05, 0.05, 0.01], truth.shape)  # a start near the solution
        init_map = {i: lms[i] + 0.05 for i in range(len(lms))}
        t0 = time.perf_counter()
        res = smooth((0.0, 0.0, 0.0), (1e-3, 1e-3, 1e-3), controls, sightings_of(rows, R_STD, B_STD), init, init_map,
                     keyframes=False)
        seconds = time.perf_counter() - t0
        per_iteration.append(seconds / res.iterations)
        yield {"poses": n + 1, "iterations": res.iterations, "converged": res.converged,
               "seconds": round(seconds, 3), "seconds_per_iteration": round(per_iteration[-1], 4)}
    yield {"length_ratios": [round(n / lengths[0], 2) for n in lengths],
           "time_per_iteration_ratios": [round(t / per_iteration[0], 2) for t in per_iteration]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON lines (default)")
    ap.add_argument("--datasets", default=str(ROOT.parent / "shared" / "datasets"))
    ap.add_argument("--robots", type=int, nargs="*", default=[1, 2, 3, 4, 5])
    ap.add_argument("--no-victoria-park", action="store_true")
    ap.add_argument("--scaling", action="store_true", help="also the per-iteration scaling on simulated runs")
    ap.add_argument("--lengths", type=int, nargs="+", default=[10000, 20000, 40000, 80000])
    args = ap.parse_args()
    logging.disable(logging.INFO)
    threadpool_limits(1)
    for row in real_runs(pathlib.Path(args.datasets), args.robots, not args.no_victoria_park):
        print(json.dumps(row), flush=True)
    if args.scaling:
        for row in scaling(args.lengths):
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
