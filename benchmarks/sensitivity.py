"""How much the real-run figures move when a setting moves a little: the validation protocol's
runs (dataset-6 calibration applied to MRCLAM 1, 4 and 9) and dataset 6 in-sample, replayed with
each of a few small changes of the gate, the re-mapping streak and the relocalisation window.

A figure that swings under such changes was a draw, not a property of the estimator: the spread
(min, max over the variants) says how far one run's figure can be trusted. Per robot and method:
the map error against the landmark truth (datasets 1, 4, 9; dataset 1 without the two landmarks
whose labels its truth file exchanges) or the aligned ATE (dataset 6).

Usage: python -m benchmarks.sensitivity --json [--robots 1 4] [--runs 6 9] [--methods fej riekf]
"""

import argparse
import json
import pathlib
import tempfile

import msgspec
from threadpoolctl import threadpool_limits

from schemas import Keys
from zslam.evaluate import Evaluation
from zslam.importers import fit_calibration, import_mrclam, read_mrclam, write_import
from zslam.replay import ReplayInputs, replay_in_process

ROOT = pathlib.Path(__file__).resolve().parents[1]
VARIANTS = [{}, {"gate_prob": 0.998}, {"gate_prob": 0.9995}, {"remap_after_rejections": 2},
            {"remap_after_rejections": 4}, {"relocalise_window": 30}, {"relocalise_window": 50}]


# dataset 6 has robot truth; dataset 1's truth file has two landmarks' labels exchanged, so its
# maps are scored without them (README); elsewhere a landmark mapped at another's place counts
FIGURE = {6: "ate_aligned_rmse_m", 1: "map_aligned_rmse_without_those_labels_m"}


def figure(log: pathlib.Path, method: str, change: dict, out: pathlib.Path, dataset: int) -> float:
    """The run's figure (:data:`FIGURE`) with ``method`` and the estimator settings ``change``d."""
    inputs = ReplayInputs(log, estimator={"method": method})
    inputs.scenario = msgspec.structs.replace(inputs.scenario,
                                              estimator=msgspec.structs.replace(inputs.scenario.estimator, **change))
    replay_in_process(inputs, out)
    rep = Evaluation(out, require_truth=dataset == 6).report()
    return rep.get(FIGURE.get(dataset, "map_aligned_rmse_m"), rep.get("map_aligned_rmse_m"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON lines (default)")
    ap.add_argument("--datasets", default=str(ROOT.parent / "shared" / "datasets"))
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--runs", type=int, nargs="+", default=[6, 1, 4, 9], help="MRCLAM datasets (6: in-sample)")
    ap.add_argument("--methods", nargs="+", default=["fej", "riekf"])
    args = ap.parse_args()
    base = pathlib.Path(args.datasets) / "utias_mrclam"
    threadpool_limits(1)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for robot in args.robots:
            cal = fit_calibration(read_mrclam(base / "MRCLAM_Dataset6", robot))
            for dataset in args.runs:
                name = f"mrclam{dataset}_robot{robot}"
                log = tmp / f"{name}.mcap"
                write_import(import_mrclam(base / f"MRCLAM_Dataset{dataset}", robot, calibration=cal), log,
                             Keys("zslam"), name, "benchmarks/sensitivity.py")
                for method in args.methods:
                    values = [figure(log, method, change, tmp / "out.mcap", dataset) for change in VARIANTS]
                    print(json.dumps({"dataset": f"MRCLAM{dataset}", "robot": robot, "method": method,
                                      "figure": FIGURE.get(dataset, "map_aligned_rmse_m"),
                                      "spread_over_default": round((max(values) - min(values)) / values[0], 2),
                                      "default": round(values[0], 4), "min": round(min(values), 4),
                                      "max": round(max(values), 4), "variants": [round(v, 4) for v in values[1:]],
                                      "changes": VARIANTS[1:]}), flush=True)


if __name__ == "__main__":
    main()
