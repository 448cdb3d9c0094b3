"""The online map over the run, beside a causal batch solve: how far the filter's map is from the
landmark truth at points through each validation run, not only at its end.

For each robot K, calibrated on MRCLAM dataset 6 (as ``benchmarks.datasets``), and each run
without Vicon (datasets 1, 4 and 9 by default): the run's inputs are cut after each fraction of
them, and at each cut
- the filter's map (its last ``estimate/map`` by then) and
- the smoother over the same inputs (``zslam smooth`` on the cut run: causal, every input up to
  the cut and none after, seeded by the filter)
are scored against ``Landmark_Groundtruth.dat`` after a rigid alignment (``zslam eval``'s
``map_score``; dataset 1 without landmarks 11 and 17, which its truth file has exchanged, as
the README's tables). A run's final figure is that of ``benchmarks.datasets``; the cuts show the
maps on the way.

Usage: python -m benchmarks.maps_over_run --json [--robots 1 2] [--validation 1 4 9]
       [--fractions 0.2 0.4 0.6 0.8 1.0] [--no-reanchor-on-repair] [--datasets DIR]
"""

import argparse
import json
import pathlib
import tempfile

import numpy as np

from schemas import Header, Keys, decode
from slamcore.blas import one_blas_thread
from zslam.evaluate import map_score
from zslam.importers import fit_calibration, import_mrclam, read_landmark_truth, read_mrclam, write_import
from zslam.replay import ReplayInputs, estimator_logic, feed
from zslam.smooth import SmoothingProblem

ROOT = pathlib.Path(__file__).resolve().parents[1]
TARGET_M = 0.20  # issue 16's bound on a validation run's online map error
EXCHANGED_IN_DATASET_1 = {11, 17}  # its Landmark_Groundtruth.dat has these two swapped (README)


def map_error(estimated: dict, truth: dict) -> float | None:
    """The aligned RMSE of ``estimated`` (id -> (x, y)) over the ids it shares with ``truth``."""
    score = map_score(estimated, truth)
    return round(score["map_aligned_rmse_m"], 4) if score else None


def maps_at_cuts(log: pathlib.Path, truth: dict, fractions: list[float], estimator: dict | None = None) -> dict:
    """The filter's and the causal smoother's map errors after each fraction of the log's inputs
    (``estimator``: settings to change, e.g. ``{"reanchor_on_repair": False}``), and whether the
    filter re-anchored."""
    inputs = ReplayInputs(log, estimator=estimator)
    events = list(inputs.events)
    seqs = [decode(Header, data).seq for _, data in events]
    out = {"reanchor_on_repair": inputs.scenario.estimator.reanchor_on_repair, "fractions": fractions,
           "filter_map_m": [], "causal_smoother_map_m": [], "causal_smoother_converged": []}
    for fraction in fractions:
        cut = max(1, round(len(events) * fraction))
        inputs.events = events[:cut]
        for stream in inputs.last_seq:  # the cut run ends where it was cut: no seq after it is missing
            inputs.last_seq[stream] = max((q for (s, _), q in zip(events[:cut], seqs) if s == stream), default=-1)
        outputs = [kd for *_, released in feed(estimator_logic(inputs), inputs, inputs.events) for kd in released]
        problem = SmoothingProblem(inputs, outputs)
        if len(problem.mapped) < 2:
            filt = smooth = None
            converged = None
        else:
            res = problem.solve()
            filt = map_error(problem.mapped, truth)
            smooth = map_error(dict(zip(res.landmark_ids, map(tuple, res.landmarks.tolist()))), truth)
            converged = res.converged
        out["filter_map_m"].append(filt)
        out["causal_smoother_map_m"].append(smooth)
        out["causal_smoother_converged"].append(converged)
    for who in ("filter", "causal_smoother"):
        known = [e for e in out[f"{who}_map_m"] if e is not None]
        out[f"{who}_worst_m"] = max(known) if known else None
        out[f"{who}_cuts_over_target"] = sum(e > TARGET_M for e in known)
    return out


def summary(rows: list[dict]) -> dict:
    """Cuts over the target and the worst map, for the filter and the causal smoother."""
    out = {"runs": len(rows), "cuts": sum(len(r["fractions"]) for r in rows), "target_m": TARGET_M}
    for who in ("filter", "causal_smoother"):
        worst = [r[f"{who}_worst_m"] for r in rows if r[f"{who}_worst_m"] is not None]
        out[f"{who}_cuts_over_target"] = sum(r[f"{who}_cuts_over_target"] for r in rows)
        out[f"{who}_runs_with_a_cut_over_target"] = sum(r[f"{who}_cuts_over_target"] > 0 for r in rows)
        out[f"{who}_worst_m"] = max(worst) if worst else None
        out[f"{who}_median_m"] = float(np.median([e for r in rows for e in r[f"{who}_map_m"] if e is not None]))
    return {"summary": out}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON lines (default)")
    ap.add_argument("--datasets", default=str(ROOT.parent / "shared" / "datasets"))
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--validation", type=int, nargs="+", default=[1, 4, 9])
    ap.add_argument("--fractions", type=float, nargs="+", default=[0.2, 0.4, 0.6, 0.8, 1.0])
    ap.add_argument("--reanchor-on-repair", action=argparse.BooleanOptionalAction, default=None,
                    help="the filter with estimator.reanchor_on_repair or without (default: the import's, on; "
                         "README, Estimators)")
    args = ap.parse_args()
    if not all(0.0 < f <= 1.0 for f in args.fractions):
        ap.error("--fractions: each in (0, 1]")
    base = pathlib.Path(args.datasets) / "utias_mrclam"
    one_blas_thread()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for robot in args.robots:
            cal = fit_calibration(read_mrclam(base / "MRCLAM_Dataset6", robot))
            for dataset in args.validation:
                d = base / f"MRCLAM_Dataset{dataset}"
                name = f"mrclam{dataset}_robot{robot}"
                log = pathlib.Path(tmp) / f"{name}.mcap"
                write_import(import_mrclam(d, robot, calibration=cal), log, Keys("zslam"), name,
                             "benchmarks/maps_over_run.py")
                truth = read_landmark_truth(d / "Landmark_Groundtruth.dat")
                if dataset == 1:
                    truth = {i: xy for i, xy in truth.items() if i not in EXCHANGED_IN_DATASET_1}
                row = {"dataset": f"MRCLAM{dataset}", "robot": robot, "calibration": f"MRCLAM6 robot {robot}",
                       **maps_at_cuts(log, truth, args.fractions, None if args.reanchor_on_repair is None
                                      else {"reanchor_on_repair": args.reanchor_on_repair})}
                rows.append(row)
                print(json.dumps(row), flush=True)
    print(json.dumps(summary(rows)), flush=True)


if __name__ == "__main__":
    main()
