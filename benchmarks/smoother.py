"""Smoother scaling: seconds per Levenberg-Marquardt iteration against trajectory length, on a
seeded simulated run (12 landmarks, a sighting scan every 10 controls). One JSON line per length
and a last line with the time ratios, which are about the length ratios if the cost is linear.

Usage: python benchmarks/smoother.py --json [--lengths 10000 20000 40000 80000]
"""

import argparse
import json
import math
import pathlib
import sys
import time

import numpy as np
from threadpoolctl import threadpool_limits

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from slamcore.simulation import Command, RobotSim, SensorModel, simulate_scan  # noqa: E402
from slamcore.smoother import Controls, Sightings, smooth  # noqa: E402

V_STD, W_STD, R_STD, B_STD, DT = 0.05, 0.03, 0.05, 0.01, 0.05


def problem(steps: int, rng: np.random.Generator):
    lms = np.array([(x, y) for x in (-2.0, 2.0, 6.0, 10.0) for y in (-3.0, 3.0, 9.0)])
    robot = RobotSim((0.0, 0.0, 0.0), [Command(6.0, 1.0, 0.0), Command(2.0, 1.0, math.pi / 4)], True,
                     V_STD, W_STD, rng)
    sensor = SensorModel(max_range=5.0, fov=math.pi, range_std=R_STD, bearing_std=B_STD)
    u, rows, truth = [], [], [robot.pose.copy()]
    for k in range(steps):
        u.append(robot.step(k * DT, DT))
        truth.append(robot.pose.copy())
        if k % 10 == 9:
            rows += [(k + 1, lid, r, b) for r, b, lid, _ in simulate_scan(sensor, robot.pose, lms, range(12), rng)]
    u, s = np.array(u), np.array(rows, dtype=float)
    controls = Controls(u[:, 0], u[:, 1], np.full(steps, DT), np.full(steps, V_STD), np.full(steps, W_STD))
    sightings = Sightings(s[:, 0].astype(int), s[:, 1].astype(int), s[:, 2], s[:, 3],
                          np.full(len(s), R_STD), np.full(len(s), B_STD))
    truth = np.array(truth)
    init = truth + rng.normal(0, [0.05, 0.05, 0.01], truth.shape)  # a start near the solution
    return controls, sightings, init, {i: lms[i] + 0.05 for i in range(12)}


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
