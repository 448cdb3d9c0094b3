"""``zslam eval LOG`` and ``zslam export-tum LOG``: scores a log against its ground truth.

Trajectory error (ATE, RMSE of position) of the estimates against ``truth/pose`` interpolated at
each estimate's stamp, raw and after the best-fit SE(2) alignment (rotation + translation, no
scale, as ``evo_ape -a``); the same for dead reckoning (the log's odometry integrated from the
estimator's initial pose); landmark error of the final map against ``truth/landmarks``; pose NEES.
Without pose truth (a real run with no motion capture): the map against the landmark truth after
its own rigid alignment, per landmark and as RMSE, and the filter's innovation consistency (NIS
per dof, the fraction of scans inside the two-sided 95% band, the sightings the gate rejected),
which need no truth at all.
"""

import json
import logging
import math
import pathlib

import numpy as np
from scipy.stats import chi2

from schemas import (
    FilterStats,
    LandmarkLayout,
    MapEstimate,
    Odometry,
    Pose2D,
    PoseEstimate,
    SchemaError,
    TruthAssociations,
    decode,
)
from schemas.errors import ZslamError
from schemas.scenario import estimator_method
from slamcore.angles import interpolate_poses, wrap_angles
from slamcore.models import motion
from zslam.logread import read_log, scenario_of

log = logging.getLogger("zslam.evaluate")


def _decoded(contents, suffix, kind):
    out = []
    for topic, _, _, data in contents.messages:
        if topic.endswith("/" + suffix):
            try:
                out.append(decode(kind, data))
            except SchemaError:
                pass
    return out


def align_se2(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R (2x2) and translation t minimising sum |R src_i + t - dst_i|^2 (Umeyama, no scale)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    H = (src - ms).T @ (dst - md)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, md - R @ ms


def rmse(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(err * err, axis=1)))) if len(err) else float("nan")


def map_score(estimated: dict, truth: dict) -> dict:
    """A map (id -> (x, y)) against the landmark truth after the map's own best rigid alignment
    (no pose truth needed): RMSE, the largest error, each landmark's error, and the labels whose
    estimate lies at another true landmark (swapped ids: in the association or in the truth file,
    not a mapping error; named so a reader can tell). With such labels, also the RMSE of the
    others, aligned again without them (beside the RMSE of all, never instead of it). Empty with
    fewer than two common ids."""
    ids = sorted(set(estimated) & set(truth))
    if len(ids) < 2:
        return {}
    aligned, err = _aligned_errors(estimated, truth, ids)
    out = {"map_aligned_rmse_m": float(np.sqrt(np.mean(err * err))), "map_max_error_m": float(err.max()),
           "map_errors_m": {str(i): round(float(e), 4) for i, e in zip(ids, err)}}
    all_ids = list(truth)
    all_xy = np.array([truth[i] for i in all_ids], dtype=float)
    swapped = {}
    for i, e, xy in zip(ids, err, aligned):
        d = np.hypot(*(all_xy - xy).T)
        k = int(np.argmin(d))
        if all_ids[k] != i and d[k] < e / 3:
            swapped[str(i)] = all_ids[k]
    if swapped:
        out["map_labels_at_another_landmark"] = swapped
        rest = [i for i in ids if str(i) not in swapped]
        if len(rest) >= 2:
            rest_err = _aligned_errors(estimated, truth, rest)[1]
            out["map_aligned_rmse_without_those_labels_m"] = float(np.sqrt(np.mean(rest_err * rest_err)))
    return out


def _aligned_errors(estimated: dict, truth: dict, ids: list) -> tuple[np.ndarray, np.ndarray]:
    """The estimates of ``ids`` after their best rigid alignment to the truth, and each one's error."""
    m = np.array([estimated[i] for i in ids], dtype=float)
    g = np.array([truth[i] for i in ids], dtype=float)
    R, t = align_se2(m, g)
    aligned = m @ R.T + t
    return aligned, np.hypot(*(aligned - g).T)


def truth_at(t: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The truth (rows stamp, x, y, theta) at times ``t``."""
    return interpolate_poses(t, truth[:, 0], truth[:, 1:])


class Evaluation:
    """Everything eval and export-tum need, extracted from one log."""

    def __init__(self, path, require_truth: bool = True, landmarks: dict | None = None):
        """Without ``require_truth`` a log with no truth/pose is taken too (``has_truth`` False).
        ``landmarks`` (id -> (x, y)) replaces the log's truth/landmarks."""
        contents = read_log(path)
        self.complete = contents.complete
        if not contents.complete:
            log.warning("%s was %s: using the messages that could be read", path, contents.damage)
        truth = _decoded(contents, "truth/pose", Pose2D)
        self.has_truth = len(truth) >= 2
        if not self.has_truth and require_truth:
            raise ZslamError(f"{path} has no truth/pose channel to evaluate against")
        self.truth = np.array(sorted((p.stamp_ns, p.x, p.y, p.theta) for p in truth), dtype=float).reshape(-1, 4)
        by_stamp = {}
        for e in _decoded(contents, "estimate/pose", PoseEstimate):
            by_stamp[e.stamp_ns] = e  # the last estimate at a stamp
        lo, hi = (self.truth[0, 0], self.truth[-1, 0]) if self.has_truth else (-np.inf, np.inf)
        ests = [by_stamp[s] for s in sorted(by_stamp) if lo <= s <= hi]
        if not ests:
            span = " inside the truth's time span" if self.has_truth else ""
            raise ZslamError(f"{path} has no estimate/pose{span}")
        self.est_t = np.array([e.stamp_ns for e in ests], dtype=float)
        self.est = np.array([(e.x, e.y, e.theta) for e in ests])
        self.est_cov = np.array([e.covariance for e in ests]).reshape(-1, 3, 3)
        self.est_truth = truth_at(self.est_t, self.truth) if self.has_truth else np.full_like(self.est, np.nan)
        scenario, _ = scenario_of(contents)
        method = estimator_method(scenario.estimator)
        self.estimator = f"{method} ({scenario.estimator.particles} particles)" if method == "fastslam2" else method
        odom = sorted(_decoded(contents, "odom", Odometry), key=lambda m: m.stamp_ns)
        pose = np.array(scenario.robot.initial_pose, dtype=float)
        dr = []
        for m in odom:
            pose = motion(pose, m.v, m.omega, m.dt)
            if lo <= m.stamp_ns <= hi:
                dr.append((m.stamp_ns, *pose))
        self.dr = np.array(dr, dtype=float).reshape(-1, 4)
        self.dr_truth = (truth_at(self.dr[:, 0], self.truth) if len(self.dr) and self.has_truth
                         else np.zeros((0, 3)))
        stats = sorted(_decoded(contents, "estimate/stats", FilterStats), key=lambda m: m.stamp_ns)
        self.nis = np.array([(st.stamp_ns, st.nis / st.dof) for st in stats if st.dof > 0]).reshape(-1, 2)
        nis_dof = np.array([(st.nis, st.dof) for st in stats if st.dof > 0], dtype=float).reshape(-1, 2)
        self.nis_inside_band = ((chi2.ppf(0.025, nis_dof[:, 1]) <= nis_dof[:, 0])
                                & (nis_dof[:, 0] <= chi2.ppf(0.975, nis_dof[:, 1])))
        self.sightings = (sum(st.accepted for st in stats), sum(st.rejected for st in stats))
        layouts = _decoded(contents, "truth/landmarks", LandmarkLayout)
        self.true_landmarks = {lm.id: (lm.x, lm.y) for lm in layouts[-1].landmarks} if layouts else {}
        if landmarks is not None:
            self.true_landmarks = dict(landmarks)
        maps = _decoded(contents, "estimate/map", MapEstimate)
        self.final_map = maps[-1].landmarks if maps else []
        self.map = {lm.id: (lm.x, lm.y) for lm in self.final_map}
        truth_assoc = {a.stamp_ns: a.landmark_ids for a in _decoded(contents, "truth/associations", TruthAssociations)}
        self.scans = [(st.associations, truth_assoc[st.stamp_ns])
                      for st in stats
                      if st.stamp_ns in truth_assoc and len(st.associations) == len(truth_assoc[st.stamp_ns])]
        self.identity = self._majority_identity()

    def _majority_identity(self) -> dict[int, int]:
        """Estimated landmark id -> the true id it was most often given to (ties: smaller id)."""
        if not self.scans:  # no association truth: ids are taken as they are (known association)
            return {i: i for i in self.map}
        votes: dict[int, dict[int, int]] = {}
        for est, true in self.scans:
            for a, t in zip(est, true):
                if a is not None and t is not None:
                    v = votes.setdefault(a, {})
                    v[t] = v.get(t, 0) + 1
        return {a: min(v, key=lambda t: (-v[t], t)) for a, v in votes.items()}

    def association_report(self) -> dict:
        """Precision and recall of the associations made to already-mapped landmarks."""
        if not self.scans:
            return {}
        known_before: set[int] = set()
        mapped_true: set[int] = set()
        matches = correct = possible = 0
        for est, true in self.scans:
            for a, t in zip(est, true):
                if t is not None and t in mapped_true:
                    possible += 1
                if a is not None and a in known_before:
                    matches += 1
                    if t is not None and self.identity.get(a) == t:
                        correct += 1
            for a in est:
                if a is not None:
                    known_before.add(a)
                    if a in self.identity:
                        mapped_true.add(self.identity[a])
        mapped = [self.identity.get(i) for i in self.map]
        return {
            "association_precision": correct / matches if matches else float("nan"),
            "association_recall": correct / possible if possible else float("nan"),
            "associations_made": matches,
            "duplicated_landmarks": len(mapped) - len({m for m in mapped if m is not None}),
            "spurious_landmarks": sum(1 for m in mapped if m is None),
        }

    def tum_lines(self, which: str) -> list[str]:
        """TUM lines (t x y z qx qy qz qw) of 'estimate', 'truth' (at the estimate stamps) or 'dead_reckoning'."""
        t, p = {"estimate": (self.est_t, self.est), "truth": (self.est_t, self.est_truth),
                "dead_reckoning": (self.dr[:, 0], self.dr[:, 1:])}[which]
        return [f"{ti / 1e9:.9f} {x!r} {y!r} 0.0 0.0 0.0 {math.sin(th / 2)!r} {math.cos(th / 2)!r}"
                for ti, (x, y, th) in zip(t.tolist(), p.tolist())]

    def nees(self) -> np.ndarray:
        """Pose NEES of every estimate against the interpolated truth; infinite where the
        estimate claims a singular (e.g. zero) covariance, as a collapsed particle set can."""
        err = self.est - self.est_truth
        err[:, 2] = wrap_angles(err[:, 2])
        out = np.full(len(err), np.inf)
        regular = np.linalg.cond(self.est_cov) < 1e15
        if regular.any():
            e = err[regular]
            out[regular] = np.einsum("ni,ni->n", e, np.linalg.solve(self.est_cov[regular], e[:, :, None])[:, :, 0])
        return out

    def position_errors(self) -> np.ndarray:
        return np.hypot(*(self.est[:, :2] - self.est_truth[:, :2]).T)

    def consistency_report(self) -> dict:
        """Innovation consistency, which needs no truth: NIS per dof (1 for a consistent filter)
        averaged over the scans, the fraction of scans whose NIS is inside its chi-square 95% band,
        and the sightings the gate accepted and rejected."""
        accepted, rejected = self.sightings
        return {"nis_per_dof_mean": float(self.nis[:, 1].mean()) if len(self.nis) else float("nan"),
                "nis_within_95_percent": float(self.nis_inside_band.mean()) if len(self.nis) else float("nan"),
                "sightings_accepted": accepted, "sightings_rejected": rejected,
                "rejected_fraction": rejected / (accepted + rejected) if accepted + rejected else float("nan")}

    def map_report(self) -> dict:
        """:func:`map_score` of the final map (estimated ids through the association identity)."""
        est = {self.identity[i]: xy for i, xy in self.map.items() if self.identity.get(i) in self.true_landmarks}
        return {"landmarks_mapped": len(self.map), "landmarks_true": len(self.true_landmarks),
                **map_score(est, self.true_landmarks)}

    def report(self) -> dict:
        if not self.has_truth:
            return {"estimator": self.estimator, "estimates": len(self.est), "pose_truth": False,
                    **self.consistency_report(), **self.association_report(), **self.map_report()}
        est_xy, gt_xy = self.est[:, :2], self.est_truth[:, :2]
        R, t = align_se2(est_xy, gt_xy)
        aligned = est_xy @ R.T + t
        out = {
            "estimator": self.estimator,
            "estimates": len(self.est),
            "ate_rmse_m": rmse(est_xy - gt_xy),
            "ate_aligned_rmse_m": rmse(aligned - gt_xy),
            "final_position_error_m": float(np.hypot(*(est_xy[-1] - gt_xy[-1]))),
        }
        if len(self.dr):
            dxy, dgt = self.dr[:, 1:3], self.dr_truth[:, :2]
            Rd, td = align_se2(dxy, dgt)
            out["dead_reckoning_ate_rmse_m"] = rmse(dxy - dgt)
            out["dead_reckoning_ate_aligned_rmse_m"] = rmse(dxy @ Rd.T + td - dgt)
            dead_reckoning = out["dead_reckoning_ate_aligned_rmse_m"]
            out["improvement_over_dead_reckoning"] = dead_reckoning / out["ate_aligned_rmse_m"]
        nees = self.nees()
        out["nees_mean"] = float(nees.mean())
        out["nees_median"] = float(np.median(nees))
        out["nees_within_95_percent"] = float(np.mean(nees <= chi2.ppf(0.95, 3)))
        out.update(self.consistency_report())
        out.update(self.association_report())
        pairs = sorted((i, self.identity[i]) for i in self.map if self.identity.get(i) in self.true_landmarks)
        if pairs:
            m = np.array([self.map[i] for i, _ in pairs])
            g = np.array([self.true_landmarks[t] for _, t in pairs])
            out["landmark_rmse_m"] = rmse(m - g)
            out["landmark_aligned_rmse_m"] = rmse(m @ R.T + t - g)
        out.update(self.map_report())
        return out


def add_arguments(parser) -> None:
    parser.description = ("ATE raw and SE(2)-aligned against truth/pose, dead reckoning, landmark error against "
                          "truth/landmarks, NEES, NIS; a table, or --json. A log without truth/pose (a run with no "
                          "motion capture) is scored by its map against the landmark truth (its own rigid "
                          "alignment, per landmark) and by its NIS.")
    parser.add_argument("log", nargs="+", help="one log, or several to compare side by side (e.g. replays of "
                                               "one log with --method ekf, fej and fastslam2)")
    parser.add_argument("--json", action="store_true", help="one JSON object (several logs: one per line)")
    parser.add_argument("--landmarks", metavar="FILE",
                        help="landmark truth to score the map against, instead of the log's truth/landmarks: an "
                             "MRCLAM Landmark_Groundtruth.dat (subject, x, y, x std, y std)")


def _cell(v) -> str:
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def _flat(rep: dict) -> dict:
    """A report with its per-landmark dict spread into rows, for the table."""
    out = {}
    for k, v in rep.items():
        if isinstance(v, dict):
            name = k.removesuffix("s_m") + "_m" if k.endswith("s_m") else k  # map_errors_m -> map_error_m[id]
            out.update({f"{name}[{i}]": e for i, e in v.items()})
        else:
            out[k] = v
    return out


def run(args) -> int:
    truth = None
    if args.landmarks:
        from zslam.importers import read_landmark_truth

        truth = read_landmark_truth(args.landmarks)
    reports = [Evaluation(path, require_truth=False, landmarks=truth).report() for path in args.log]
    if args.json:
        for path, rep in zip(args.log, reports):
            print(json.dumps(rep if len(args.log) == 1 else {"log": path, **rep}, allow_nan=True))
        return 0
    reports = [_flat(rep) for rep in reports]
    keys = list(dict.fromkeys(k for rep in reports for k in rep))
    first = max([36, *(len(k) + 1 for k in keys)])  # the names' column: as wide as the longest
    if len(reports) == 1:
        for k in keys:
            print(f"{k:<{first}} {_cell(reports[0][k])}")
        return 0
    names = [pathlib.Path(p).name for p in args.log]
    columns = [[name, *(_cell(rep.get(k, "-")) for k in keys)] for name, rep in zip(names, reports)]
    widths = [max(len(c) for c in col) + 2 for col in columns]
    for row, k in enumerate(["", *keys]):
        print(f"{k:<{first}}" + "".join(f"{col[row]:>{w}}" for col, w in zip(columns, widths)))
    return 0
