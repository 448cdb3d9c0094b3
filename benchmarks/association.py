"""Time per scan of data association (nearest neighbour and JCBB) with 10, 20 and 40
observations among 200 mapped landmarks, including the predictions for all landmarks.

Usage: python benchmarks/association.py --json
"""

import argparse
import json
import statistics
import time

import numpy as np
from threadpoolctl import threadpool_limits

from slamcore import EkfSlam, FilterConfig, observe
from slamcore.association import jcbb, nearest_neighbour, predict_all

R_VAR, B_VAR = 0.1**2, 0.02**2


def setup(rng, n_landmarks=200):
    lms = rng.uniform(-25, 25, (n_landmarks, 2))
    mean = np.concatenate([[0.0, 0.0, 0.0], lms.ravel()])
    n = mean.size
    B = rng.normal(scale=0.03, size=(n, 3))
    cov = B @ B.T + np.eye(n) * 0.01
    return EkfSlam.from_prior(FilterConfig(), mean, cov, range(n_landmarks)), lms


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON lines (default)")
    ap.parse_args()
    threadpool_limits(1)
    rng = np.random.default_rng(0)
    ekf, lms = setup(rng)
    order = np.argsort(np.hypot(lms[:, 0], lms[:, 1]))
    for k in (10, 20, 40):
        visible = order[:k]
        scans = [np.array([observe(ekf.pose, lms[j]) + rng.normal(0, [0.1, 0.02]) for j in visible])
                 for _ in range(20)]
        for name in ("nn", "jcbb"):
            times, correct = [], 0
            for z in scans:
                t0 = time.perf_counter()
                pred = predict_all(ekf, R_VAR, B_VAR)
                if name == "nn":
                    labels = nearest_neighbour(pred, z, 0.999, 0.9999999)
                else:
                    labels = jcbb(pred, z, 0.999, 0.9999999, R_VAR, B_VAR)
                times.append(time.perf_counter() - t0)
                correct += sum(int(a == j) for a, j in zip(labels, visible))
            print(json.dumps({"policy": name, "observations": k, "mapped_landmarks": 200,
                              "ms_per_scan_median": round(statistics.median(times) * 1e3, 3),
                              "ms_per_scan_max": round(max(times) * 1e3, 3),
                              "correct_fraction": round(correct / (k * len(scans)), 4)}), flush=True)


if __name__ == "__main__":
    main()
