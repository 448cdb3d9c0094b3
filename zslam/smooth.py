"""``zslam smooth LOG``: the whole run re-estimated at once with :mod:`slamcore.smoother`.

The log's inputs first go through the estimator in-process, exactly as ``zslam replay
--in-process`` feeds them. Its estimates are the smoother's starting point, and its map says
which landmarks there are. Each sighting is identified by the scan's own landmark id (known
association) or by the filter's association (nn, jcbb; sightings it left unassociated are left
out). The new log holds the inputs, the ground truth and the end-of-stream markers. It also holds
one smoothed ``estimate/pose`` per input the filter processed, with the same stamp, seq and
input_seq as the filter's and its marginal covariance; one ``estimate/stats`` per scan saying
which sightings the smoother used; and the smoothed map as one ``estimate/map`` at the end.
``zslam eval`` scores it like any other log.
"""

import json
import pathlib
import sys
import time

import msgspec
import numpy as np

from nodes.mcapwriter import McapRecorder, check_writable
from nodes.support import log
from schemas import (
    FilterStats,
    LandmarkEstimate,
    MapEstimate,
    Odometry,
    PoseEstimate,
    RangeBearingScan,
    SchemaError,
    decode,
    encode,
)
from schemas.errors import ZslamError
from slamcore.smoother import Controls, Sightings, SmoothedRun, smooth
from zslam import common
from zslam.replay import ReplayInputs, estimator_logic, feed, output_metadata

MAX_SCHUR_BYTES = 2 << 30  # the dense pose-landmark block of the solver


class SmoothingProblem:
    """The smoother's inputs, read off the filter's run: what it consumed, in its order."""

    def __init__(self, inputs: ReplayInputs, outputs: list[tuple[str, bytes]]):
        """``outputs``: the filter's, in order."""
        keys, cfg = inputs.keys, inputs.scenario.estimator
        by_seq = {"odom": {}, "scan": {}}
        for stream, data in inputs.events:
            try:
                m = decode(Odometry if stream == "odom" else RangeBearingScan, data)
            except SchemaError:
                continue  # the filter dropped it too
            by_seq[stream].setdefault(m.seq, m)
        poses = [decode(PoseEstimate, d) for k, d in outputs if k == keys.estimate_pose]
        stats = [decode(FilterStats, d) for k, d in outputs if k == keys.estimate_stats]
        maps = [decode(MapEstimate, d) for k, d in outputs if k == keys.estimate_map]
        self.filter_poses = poses
        self.mapped = {lm.id: (lm.x, lm.y) for lm in maps[-1].landmarks} if maps else {}
        known = cfg.association == "known"
        ctrl, init = [], [tuple(inputs.scenario.robot.initial_pose)]
        rows, trusted = [], []
        self.scan_stats = stats  # the filter's, one per scan it processed
        self.sighting_of = []  # (scan index, observation index) of each sighting
        self.node_of_pose = []  # pose node of each filter pose estimate
        last_odom, scans_seen = -1, 0
        self.unmapped = 0  # sightings of landmarks that are not in the filter's final map
        for p in poses:
            if p.input_seq.odom != last_odom:
                last_odom = p.input_seq.odom
                m = by_seq["odom"][last_odom]
                ctrl.append((m.v, m.omega, m.dt, cfg.v_std if m.v_std is None else m.v_std,
                             cfg.omega_std if m.omega_std is None else m.omega_std))
                init.append((p.x, p.y, p.theta))
            else:
                scan, st = by_seq["scan"][p.input_seq.scan], stats[scans_seen]
                scans_seen += 1
                for j, (o, assoc) in enumerate(zip(scan.observations, st.associations)):
                    lid = o.landmark_id if known else assoc
                    if lid is None:
                        continue
                    if lid not in self.mapped:
                        self.unmapped += 1
                        continue
                    r_std = o.range_std or scan.range_std or cfg.range_std
                    b_std = o.bearing_std or scan.bearing_std or cfg.bearing_std
                    rows.append((len(init) - 1, lid, o.range, o.bearing, r_std, b_std))
                    trusted.append(assoc is not None)
                    self.sighting_of.append((scans_seen - 1, j))
            self.node_of_pose.append(len(init) - 1)
        c = np.array(ctrl, dtype=float).reshape(-1, 5)
        self.controls = Controls(c[:, 0], c[:, 1], c[:, 2], c[:, 3], c[:, 4])
        s = np.array(rows, dtype=float).reshape(-1, 6)
        self.sightings = Sightings(s[:, 0].astype(int), s[:, 1].astype(int), s[:, 2], s[:, 3], s[:, 4], s[:, 5])
        self.trusted = np.array(trusted, dtype=bool)
        self.init_poses = np.array(init, dtype=float)
        self.initial_pose = inputs.scenario.robot.initial_pose
        self.cfg = cfg

    def solve(self, on_iteration=None, keyframes: bool = True, relative_decrease: float = 1e-6) -> SmoothedRun:
        size = 3 * len(self.init_poses) * 2 * len(self.mapped) * 8
        if size > MAX_SCHUR_BYTES:
            raise ZslamError(f"too large to smooth: {len(self.init_poses)} poses x {len(self.mapped)} landmarks "
                            f"needs {size / 2**30:.1f} GiB (limit {MAX_SCHUR_BYTES / 2**30:.0f} GiB)")
        cfg = self.cfg
        return smooth(self.initial_pose, cfg.initial_pose_std, self.controls, self.sightings, self.init_poses,
                      self.mapped, cfg.pose_noise_std, cfg.gate_prob, self.trusted, on_iteration=on_iteration,
                      keyframes=keyframes, relative_decrease=relative_decrease)


def smooth_log(inputs: ReplayInputs, out_path, command_line: str = "", progress=None, on_iteration=None) -> dict:
    """Filter, smooth and write the smoothed log; returns a summary."""
    t0 = time.perf_counter()
    steps = list(feed(estimator_logic(inputs), inputs, inputs.events, progress))
    problem = SmoothingProblem(inputs, [kd for *_, released in steps for kd in released])
    if not problem.filter_poses:
        raise ZslamError("the log has no odometry or scans the estimator could use")
    res = problem.solve(on_iteration)
    summary = {"poses": len(res.poses), "landmarks": len(res.landmark_ids), "sightings": len(res.outliers),
               "outliers": int(res.outliers.sum()), "unmapped_sightings": problem.unmapped,
               "iterations": res.iterations, "converged": res.converged,
               "initial_cost": round(res.initial_cost, 3), "cost": round(res.cost, 3)}
    meta = output_metadata(inputs, command_line, "smooth")
    meta["smoother"] = json.dumps(summary, sort_keys=True)
    rec = McapRecorder(out_path, inputs.keys, meta)
    try:
        inputs.copy_truth(rec)
        pose_key = inputs.keys.estimate_pose
        smoothed = iter(_smoothed_poses(problem, res))
        stats_key = inputs.keys.estimate_stats
        stats = iter(_smoothed_stats(problem, res))
        for key, data, released in steps:
            inputs.record_input(rec, key, data)
            for k, _ in released:
                if k == pose_key:
                    rec.write(k, next(smoothed))
                elif k == stats_key:
                    rec.write(k, next(stats))
        last = max(p.stamp_ns for p in problem.filter_poses)
        rec.write(inputs.keys.estimate_map, encode(MapEstimate(stamp_ns=last, seq=0, landmarks=[
            LandmarkEstimate(id=int(lid), x=float(m[0]), y=float(m[1]),
                             covariance=[float(c[0, 0]), float(c[0, 1]), float(c[1, 1])])
            for lid, m, c in zip(res.landmark_ids, res.landmarks, res.landmark_covs)])))
    finally:
        rec.finish()
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    return summary


def _smoothed_poses(problem: SmoothingProblem, res: SmoothedRun):
    """Each filter pose estimate with the smoothed pose and marginal covariance of its node."""
    for p, node in zip(problem.filter_poses, problem.node_of_pose):
        x, y, th = (float(v) for v in res.poses[node])
        yield encode(msgspec.structs.replace(p, x=x, y=y, theta=th, covariance=res.pose_covs[node].ravel().tolist()))


def _smoothed_stats(problem: SmoothingProblem, res: SmoothedRun):
    """Each scan's FilterStats as the smoother used its sightings: the landmark each was taken as
    (null if left out or gated out), accepted and rejected counts, and as ``nis`` the sum of the
    normalised squared residuals at the solution."""
    per_scan = {}
    for (scan, obs), lid, out, chi2 in zip(problem.sighting_of, problem.sightings.landmark_id, res.outliers,
                                           res.chi2):
        per_scan.setdefault(scan, []).append((obs, int(lid), bool(out), float(chi2)))
    for i, st in enumerate(problem.scan_stats):
        assoc = [None] * len(st.associations)
        nis, accepted, rejected = 0.0, 0, 0
        for obs, lid, out, chi2 in per_scan.get(i, []):
            if out:
                rejected += 1
            else:
                assoc[obs] = lid
                accepted += 1
                nis += chi2
        yield encode(msgspec.structs.replace(st, nis=nis, dof=2 * accepted, accepted=accepted, rejected=rejected,
                                             associations=assoc))


def default_out(log_path) -> pathlib.Path:
    return pathlib.Path("logs") / f"{pathlib.Path(log_path).stem}.smoothed.mcap"


def add_arguments(parser) -> None:
    parser.description = ("Runs the log's inputs through the estimator, then solves for every pose and landmark at "
                          "once (Levenberg-Marquardt over odometry and sightings, outliers gated out), seeded by the "
                          "filter. Writes the inputs, ground truth and one smoothed estimate/pose per filter "
                          "estimate (with marginal covariance) and the smoothed estimate/map; score it with "
                          "zslam eval.")
    parser.add_argument("log")
    parser.add_argument("--out", help="MCAP to write (default: logs/<LOG stem>.smoothed.mcap)")
    parser.add_argument("--scenario", help="scenario file or name whose [estimator] section to use")
    common.add_estimator_arguments(parser)


def run(args) -> int:
    inputs = ReplayInputs(args.log, args.scenario, estimator=common.estimator_overrides(args))
    out = pathlib.Path(args.out) if args.out else default_out(args.log)
    if out.resolve() == pathlib.Path(args.log).resolve():
        raise ZslamError("--out must differ from the log being smoothed")
    check_writable(out)
    filtering = common.Progress("filter", len(inputs.events), " events")
    smoothing = common.Progress("smooth", 0, " iterations")

    def on_iteration(iteration: int, cost: float) -> None:
        filtering.close()
        smoothing.update(iteration, f"cost {cost:.1f}")

    try:
        summary = smooth_log(inputs, out, " ".join(["zslam", *sys.argv[1:]]), filtering,
                             on_iteration)
    finally:
        filtering.close()
        smoothing.close()
    print(f"smoothed {summary['poses']} poses and {summary['landmarks']} landmarks in {summary['iterations']} "
          f"iterations ({summary['seconds']:.1f} s); {summary['outliers']} of {summary['sightings']} sightings "
          f"left out as outliers -> {out}")
    if not summary["converged"]:
        log.warning("the smoother stopped before converging (an iteration limit, no step lowering the cost, "
                    "or outliers still changing): the result is its best estimate so far")
    return 0
