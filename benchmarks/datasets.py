"""Real data end to end: import, in-process replay and evaluation of every MRCLAM dataset-6 robot
and of Victoria Park. One JSON line per run.

Usage: python benchmarks/datasets.py --json [--datasets ../shared/datasets]
"""

import argparse
import json
import pathlib
import sys
import tempfile
import time

import numpy as np
from threadpoolctl import threadpool_limits

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nodes.evaluate import Evaluation  # noqa: E402
from nodes.importers import import_mrclam, import_victoria_park, write_import  # noqa: E402
from nodes.mcaplog import read_log  # noqa: E402
from nodes.replay import ReplayInputs, replay_in_process  # noqa: E402
from schemas import FilterStats, Keys, MapEstimate, PoseEstimate, decode  # noqa: E402


def run(res, tmp: pathlib.Path, name: str) -> tuple[dict, pathlib.Path]:
    src, est = tmp / f"{name}.mcap", tmp / f"{name}.est.mcap"
    write_import(res, src, Keys("zslam"), name, "benchmarks/datasets.py")
    t0 = time.perf_counter()
    out = replay_in_process(ReplayInputs(src), est)
    return {"events": out["events"], "replay_s": round(time.perf_counter() - t0, 2)}, est


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON lines (default)")
    ap.add_argument("--datasets", default=str(ROOT.parent / "shared" / "datasets"))
    args = ap.parse_args()
    base = pathlib.Path(args.datasets)
    threadpool_limits(1)
    ates = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for robot in range(1, 6):
            res = import_mrclam(base / "utias_mrclam" / "MRCLAM_Dataset6", robot)
            timing, est = run(res, tmp, f"mrclam6_robot{robot}")
            rep = Evaluation(est).report()
            ates.append(rep["ate_aligned_rmse_m"])
            print(json.dumps({"dataset": "MRCLAM6", "robot": robot, **timing,
                              **{k: round(v, 4) if isinstance(v, float) else v for k, v in rep.items()},
                              "calibration": {k: v for k, v in res.counts.items() if k.startswith("calibrated")}}),
                  flush=True)
        print(json.dumps({"dataset": "MRCLAM6", "mean_ate_aligned_rmse_m": round(float(np.mean(ates)), 4)}))
        res = import_victoria_park(base / "victoria_park_gtsam" / "victoria_park.txt")
        timing, est = run(res, tmp, "victoria_park")
        c = read_log(est)
        stats = [decode(FilterStats, d) for t, _, _, d in c.messages if t.endswith("estimate/stats")]
        final_map = [decode(MapEstimate, d) for t, _, _, d in c.messages if t.endswith("estimate/map")][-1]
        poses = np.array([(p.x, p.y) for p in (decode(PoseEstimate, d) for t, _, _, d in c.messages
                                                if t.endswith("estimate/pose"))])
        lm = np.array([(l.x, l.y) for l in final_map.landmarks])
        near = np.min(np.linalg.norm(lm[:, None, :] - poses[None, ::10, :], axis=2), axis=1)
        print(json.dumps({"dataset": "VictoriaPark", **timing, "landmarks": len(final_map.landmarks),
                          "sightings_accepted": sum(s.accepted for s in stats),
                          "sightings_rejected": sum(s.rejected for s in stats),
                          "extent_m": np.round(np.ptp(poses, axis=0), 1).tolist(),
                          "start_to_end_m": round(float(np.linalg.norm(poses[-1] - poses[0])), 2),
                          "landmark_to_path_median_m": round(float(np.median(near)), 2),
                          "landmark_to_path_max_m": round(float(near.max()), 2)}))


if __name__ == "__main__":
    main()
