"""Smoother scaling: seconds per Levenberg-Marquardt iteration against trajectory length, on a
seeded simulated run (12 landmarks, a sighting scan every 10 controls). One JSON line per length
and a last line with the time ratios, which are about the length ratios if the cost is linear.

Usage: python benchmarks/smoother.py --json [--lengths 10000 20000 40000 80000]
"""

import argparse
import json
import pathlib
import time

import numpy as np
from threadpoolctl import threadpool_limits

from slamcore.simulation import sightings_of, simulated_run
from slamcore.smoother import smooth

ROOT = pathlib.Path(__file__).resolve().parents[1]

V_STD, W_STD, R_STD, B_STD, DT = 0.05, 0.03, 0.05, 0.01, 0.05


def problem(steps: int, rng: np.random.Generator):
    controls, rows, truth, lms = simulated_run(rng, steps, DT, V_STD, W_STD, R_STD, B_STD, scan_every=10)
    init = truth + rng.normal(0, [0.05, 0.05, 0.01], truth.shape)  # a start near the solution
    return controls, sightings_of(rows, R_STD, B_STD), init, {i: lms[i] + 0.05 for i in range(len(lms))}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON lines (default)")
    ap.add_argument("--lengths", type=int, nargs="+", default=[10000, 20000, 40000, 80000])
    args = ap.parse_args()
    threadpool_limits(1)
    per_iteration = []
    for n in args.lengths:
        controls, sightings, init, init_map = problem(n, np.random.default_rng(0))
        t0 = time.perf_counter()
        res = smooth((0.0, 0.0, 0.0), (1e-3, 1e-3, 1e-3), controls, sightings, init, init_map)
        seconds = time.perf_counter() - t0
        per_iteration.append(seconds / res.iterations)
        print(json.dumps({"poses": n + 1, "sightings": len(sightings.node), "iterations": res.iterations,
                          "converged": res.converged, "seconds": round(seconds, 3),
                          "seconds_per_iteration": round(per_iteration[-1], 4)}), flush=True)
    print(json.dumps({"length_ratios": [round(n / args.lengths[0], 2) for n in args.lengths],
                      "time_per_iteration_ratios": [round(t / per_iteration[0], 2) for t in per_iteration]}))


if __name__ == "__main__":
    main()
