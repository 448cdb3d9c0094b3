"""A lost robot: seeded Monte-Carlo runs of the slipping ring (slamcore.simulation.slipping_ring)
through the default estimator's map upkeep, with relocalisation (estimator.relocalise_window)
and without (re-mapping only). The robot circles 20 landmarks; at step 600 of 1400 its true
heading slips (0.3, 1 or -2 rad), or its odometry starts under-reporting its turn rate (x0.9,
x0.7), and nothing tells the filter. Per case and setting: the runs in which the robot is found
again (position RMSE over the last 600 steps under 0.3 m, map within 5 degrees of its frame), the
median of both figures, relocalisations and re-mapped landmarks. The seeds (from ``--seed``) are
not those of the tests.

Usage: python -m benchmarks.relocalise --json [--runs 20] [--seed 10]
"""

import argparse
import json
import math

import numpy as np

from nodes.estimator import filter_config
from schemas.scenario import Estimator
from slamcore.consistency import lost_robot_run
from zslam.evaluate import align_se2

CASES = {"slip 1 rad": {"slip": 1.0}, "slip -2 rad": {"slip": -2.0}, "slip 0.3 rad": {"slip": 0.3},
         "no slip": {"slip": 0.0}, "turns x0.9": {"slip": 0.0, "turn_scale": 0.9},
         "turns x0.7": {"slip": 0.0, "turn_scale": 0.7}}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON lines (default)")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=10)
    args = ap.parse_args()
    est = Estimator(v_std=0.05, omega_std=0.02, range_std=0.1, bearing_std=0.02)
    cfg = filter_config(est)
    summary = {}
    for case, kw in CASES.items():
        for window in (est.relocalise_window, 0):
            path, turn, fixes, remapped = [], [], 0, 0
            for seed in range(args.seed, args.seed + args.runs):
                out = lost_robot_run(seed, cfg, est.remap_after_rejections, window, slip_at=600, steps=1400, **kw)
                R, _ = align_se2(out["map"], out["true_map"])
                turn.append(abs(math.degrees(math.atan2(R[1, 0], R[0, 0]))))
                path.append(float(np.sqrt(np.mean(np.square(out["errors"][800:])))))
                fixes += len(out["fixes"])
                remapped += out["remapped"]
            path, turn = np.array(path), np.array(turn)
            found = int(np.sum((path < 0.3) & (turn < 5.0)))
            row = {"case": case, "relocalise_window": window, "runs": args.runs, "found": found,
                   "path_rmse_median_m": round(float(np.median(path)), 3),
                   "map_rotation_median_deg": round(float(np.median(turn)), 2),
                   "relocalised": fixes, "landmarks_remapped": remapped}
            summary[f"{case}, window {window}: found"] = found
            print(json.dumps(row), flush=True)
    print(json.dumps({"summary": summary, "runs": args.runs}), flush=True)


if __name__ == "__main__":
    main()
