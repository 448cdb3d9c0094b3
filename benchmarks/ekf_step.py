"""Time one EKF-SLAM step (predict + a 10-observation scan update) against the dense reference.

Prints one JSON line per landmark count with the median step time, the dense seed-style
reference's time on the same inputs, the memory floor (one in-place pass over P of the same size)
and the in-place rank-2k BLAS update alone, both timed between the steps, the step's peak
traced memory and page faults (fresh pages of memory, each faulted in), and which OpenBLAS
kernels ran (OPENBLAS_CORETYPE overrides the library's own pick).

Usage, from the repository root: python -m benchmarks.ekf_step --json [--sizes 10 100]
"""

import argparse
import json
import resource
import statistics
import time
import tracemalloc

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

from slamcore import EkfSlam, FilterConfig, Observation, observe
from slamcore.blas import syrk_lower
from slamcore.models import motion_jacobians, process_noise
from tests import seed_reference as dense  # the seed's dense EKF, the test oracle

K_OBSERVED = 10
CONFIG = FilterConfig(v_std=0.05, omega_std=0.02, range_std=0.1, bearing_std=0.02, gate_prob=None)


def make_prior(rng, n_landmarks):
    n = 3 + 2 * n_landmarks
    mean = np.concatenate([[0.0, 0.0, 0.1], rng.uniform(-20, 20, 2 * n_landmarks)])
    B = rng.normal(scale=0.05, size=(n, 4))
    cov = B @ B.T
    cov[np.diag_indices(n)] += 0.01
    return mean, cov


def make_scan(rng, mean, n_landmarks):
    ids = rng.choice(n_landmarks, size=K_OBSERVED, replace=False)
    obs = []
    for i in sorted(ids):
        z = observe(mean[:3], mean[3 + 2 * i : 5 + 2 * i]) + rng.normal(0, [0.1, 0.02])
        obs.append(Observation(float(z[0]), float(z[1]), int(i)))
    return obs


def minor_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def time_engine(ekf, scans, control, block=5):
    """Median step time, and the medians of the two anchors timed in turns with the steps (blocks
    of ``block`` runs each, so that all three see the same machine, and the steps of a block find
    P where a run of the filter leaves it): one in-place pass over a matrix the size of P (the
    memory floor) and the in-place rank-2k BLAS update alone (the arithmetic floor of the
    step's update); and the steps' page faults, per step."""
    n = ekf.n
    floor_matrix = np.ones((n, n))
    rank_k = np.zeros((n, n))
    factor = np.random.default_rng(1).normal(size=(n, 2 * K_OBSERVED))
    times, floors, updates, faults = [], [], [], 0
    for start in range(0, len(scans), block):
        for _ in range(block):
            t0 = time.perf_counter()
            np.multiply(floor_matrix, 1.0, out=floor_matrix)
            floors.append(time.perf_counter() - t0)
        for _ in range(block):
            t0 = time.perf_counter()
            syrk_lower(rank_k, n, factor, -1e-9)
            updates.append(time.perf_counter() - t0)
        for obs in scans[start:start + block]:
            f0 = minor_faults()
            t0 = time.perf_counter()
            ekf.predict(*control)
            ekf.update(obs)
            times.append(time.perf_counter() - t0)
            faults += minor_faults() - f0
    return statistics.median(times), statistics.median(floors), statistics.median(updates), faults / len(scans)


def time_dense(mean, cov, scans, control):
    y, P = mean.copy(), cov.copy()
    R = np.diag([CONFIG.range_std**2, CONFIG.bearing_std**2])
    times = []
    for obs in scans:
        t0 = time.perf_counter()
        _, fu = motion_jacobians(y[:3], *control)
        q = process_noise(fu, CONFIG.v_std, CONFIG.omega_std)
        y, P = dense.ekf_slam_predict(y, P, np.array(control), q)
        y, P, *_ = dense.stacked_update(y, P, [(o.range, o.bearing) for o in obs], [o.landmark_id for o in obs], R)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def peak_of_step(ekf, obs, control):
    tracemalloc.start()
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    ekf.predict(*control)
    ekf.update(obs)
    peak = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.stop()
    return peak


def run(n_landmarks, seed=0):
    rng = np.random.default_rng(seed)
    mean, cov = make_prior(rng, n_landmarks)
    control = (0.5, 0.05, 0.1)
    steps = 40 if n_landmarks <= 1000 else 15
    dense_steps = 30 if n_landmarks <= 100 else (3 if n_landmarks <= 1000 else 2)
    scans = [make_scan(rng, mean, n_landmarks) for _ in range(steps)]
    ekf = EkfSlam.from_prior(CONFIG, mean, cov, range(n_landmarks))
    ekf.update(scans[0])  # warm up
    step_s, floor_s, rank_k_s, faults = time_engine(ekf, scans, control)
    dense_s = time_dense(mean, cov, scans[:dense_steps], control)
    peak = peak_of_step(ekf, scans[0], control)
    p_bytes = cov.nbytes
    return {
        "landmarks": n_landmarks,
        "step_ms": round(step_s * 1e3, 4),
        "dense_ms": round(dense_s * 1e3, 3),
        "speedup_vs_dense": round(dense_s / step_s, 1),
        "floor_ms": round(floor_s * 1e3, 4),
        "floor_ratio": round(step_s / floor_s, 2),
        "rank_k_update_ms": round(rank_k_s * 1e3, 4),
        "rank_k_update_over_floor": round(rank_k_s / floor_s, 2),
        "page_faults_per_step": round(faults, 2),
        "peak_mb": round(peak / 2**20, 3),
        "p_mb": round(p_bytes / 2**20, 3),
        "peak_over_p": round(peak / p_bytes, 4),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object per line (default)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 100, 1000, 2000])
    ap.add_argument("--blas-threads", type=int, default=1,
                    help="BLAS threads for engine and reference alike (1: what the nodes use)")
    args = ap.parse_args()
    # the kernels OpenBLAS runs (its own pick for this CPU, or OPENBLAS_CORETYPE's) set the rank-k update's pace
    kernels = sorted({str(lib.get("architecture")) for lib in threadpool_info() if lib["user_api"] == "blas"})
    with threadpool_limits(args.blas_threads):
        for n in args.sizes:
            print(json.dumps({**run(n), "blas_threads": args.blas_threads, "blas_kernels": kernels}), flush=True)


if __name__ == "__main__":
    main()
