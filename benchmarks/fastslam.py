"""FastSLAM 2.0 against the EKF on the same logs: ATE and pose NEES on seeded Monte-Carlo runs of
the default and clutter scenarios (each seed its own world and noise) and on MRCLAM dataset 6,
for 10, 100 and 1000 particles; and the time of one scan update against particles and landmarks.

Every run goes through the user's path: a log written from the scenario's sim and sensor, then
``zslam replay --in-process`` with ``--method`` (ReplayInputs + replay_in_process) and ``zslam
eval`` (Evaluation). Target: with 100 particles, mean ATE within 1.2x of the EKF's on the default
scenario; a scan update under 2 ms at 40 landmarks with 100 particles.

Usage: python -m benchmarks.fastslam --json [--seeds 5] [--mrclam-robots 1] [--datasets ../shared/datasets]
"""

import argparse
import json
import math
import pathlib
import statistics
import sys
import tempfile
import time

import numpy as np
from threadpoolctl import threadpool_limits

from nodes.inprocess import generate_inputs
from nodes.mcapwriter import McapRecorder
from schemas import Keys
from slamcore import FilterConfig, Observation
from slamcore.fastslam import FastSlam2, ParticleConfig
from zslam import common
from zslam.evaluate import Evaluation
from zslam.importers import import_mrclam, write_import
from zslam.replay import ReplayInputs, replay_in_process

ROOT = pathlib.Path(__file__).resolve().parents[1]
PARTICLES = (10, 100, 1000)
KEYS = Keys("bench_fastslam")


def write_scenario_log(name: str, seed: int, path: pathlib.Path) -> None:
    """A scenario's sim and sensor outputs (world and noise from ``seed``) as a log."""
    _, scenario, text = common.load(name)
    scenario.seed = seed
    rec = McapRecorder(path, KEYS, common.run_metadata(scenario, text, "benchmarks/fastslam.py", KEYS.ns))
    for key, data in generate_inputs(scenario, KEYS):
        rec.write(key, data)
    rec.finish()


def score(src: pathlib.Path, out: pathlib.Path, **estimator) -> dict:
    """Replay ``src`` in-process with the estimator settings given, and evaluate the result."""
    inputs = ReplayInputs(src, estimator=estimator)
    print(f"{src.name}: {estimator}", file=sys.stderr, flush=True)
    res = replay_in_process(inputs, out)
    rep = Evaluation(out).report()
    return {"ate_aligned_rmse_m": rep["ate_aligned_rmse_m"], "ate_rmse_m": rep["ate_rmse_m"],
            "nees_mean": rep["nees_mean"], "nees_median": rep["nees_median"],
            "nees_within_95_percent": rep["nees_within_95_percent"],
            "landmark_aligned_rmse_m": rep.get("landmark_aligned_rmse_m"),
            "us_per_event": 1e6 * res["seconds"] / max(res["events"], 1)}


def compare(logs: list[pathlib.Path], tmp: pathlib.Path, particles, label: str) -> dict:
    """Each estimator on every log: per-log figures and their means; ATE ratios to the EKF (FEJ)."""
    runs = {"fej": [], "ekf": [], **{f"fastslam2_{p}": [] for p in particles}}
    for i, src in enumerate(logs):
        runs["fej"].append(score(src, tmp / f"{label}{i}.fej.mcap", method="fej"))
        runs["ekf"].append(score(src, tmp / f"{label}{i}.ekf.mcap", method="ekf"))
        for p in particles:
            runs[f"fastslam2_{p}"].append(score(src, tmp / f"{label}{i}.fs{p}.mcap", method="fastslam2", particles=p))
    out = {}
    for name, rs in runs.items():
        keys = [k for k in rs[0] if rs[0][k] is not None]
        out[name] = {f"mean_{k}": round(statistics.fmean(r[k] for r in rs), 4) for k in keys}
        out[name]["ate_aligned_per_run"] = [round(r["ate_aligned_rmse_m"], 4) for r in rs]
    base = out["fej"]["mean_ate_aligned_rmse_m"]
    for p in particles:
        out[f"fastslam2_{p}"]["ate_ratio_to_fej"] = round(out[f"fastslam2_{p}"]["mean_ate_aligned_rmse_m"] / base, 3)
    return out


def step_times(particle_counts, landmark_counts, sightings: int = 8, repeats: int = 100) -> list[dict]:
    """Median time of one odometry step and of one scan update with ``sightings`` sightings of a
    map of N landmarks (cycling through the map), after the map is built; slamcore alone."""
    rows = []
    cfg = FilterConfig(v_std=0.05, omega_std=0.02, range_std=0.1, bearing_std=0.02)
    for n in landmark_counts:
        angles = np.linspace(-1.4, 1.4, n)
        every = [Observation(5.0 + 0.01 * j, float(a), j) for j, a in enumerate(angles)]
        k = min(sightings, n)
        scans = [[every[(i * k + j) % n] for j in range(k)] for i in range(repeats)]
        for p in particle_counts:
            f = FastSlam2(cfg, ParticleConfig(p, 0))
            f.update(every)
            predict, update = [], []
            for scan in scans:
                t0 = time.perf_counter()
                f.predict(0.0, 0.0, 0.1)
                t1 = time.perf_counter()
                f.update(scan)
                t2 = time.perf_counter()
                predict.append(t1 - t0)
                update.append(t2 - t1)
            f.maps.collect()  # what the maps hold, shared, against a copy per particle
            rows.append({"particles": p, "landmarks": n, "sightings_per_scan": k,
                         "predict_ms_median": round(1e3 * statistics.median(predict), 3),
                         "update_ms_median": round(1e3 * statistics.median(update), 3),
                         "landmark_records_stored": int(f.maps.stored[1]), "landmark_records_if_copied": p * n})
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object (default)")
    ap.add_argument("--seeds", type=int, default=5, help="Monte-Carlo runs per scenario")
    ap.add_argument("--mrclam-robots", type=int, default=1, help="MRCLAM dataset-6 robots to run (0: none)")
    ap.add_argument("--datasets", default=str(ROOT.parent / "shared" / "datasets"))
    args = ap.parse_args()
    threadpool_limits(1)
    report = {"particles": list(PARTICLES)}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for name in ("default", "clutter"):
            logs = []
            for seed in range(1, args.seeds + 1):
                logs.append(tmp / f"{name}{seed}.mcap")
                write_scenario_log(name, seed, logs[-1])
            report[name] = compare(logs, tmp, PARTICLES, name)
        if args.mrclam_robots:
            logs = []
            for robot in range(1, args.mrclam_robots + 1):
                ds6 = pathlib.Path(args.datasets) / "utias_mrclam" / "MRCLAM_Dataset6"
                res = import_mrclam(ds6, robot, self_calibrate=True)
                logs.append(tmp / f"mrclam6_{robot}.mcap")
                write_import(res, logs[-1], Keys("zslam"), f"mrclam6-robot{robot}", "benchmarks/fastslam.py")
            report["mrclam6"] = compare(logs, tmp, PARTICLES, "mrclam")
    report["step"] = step_times((10, 100, 1000), (10, 40, 160, 640))
    at40 = next(r for r in report["step"] if r["particles"] == 100 and r["landmarks"] == 40)
    ratio = report["default"]["fastslam2_100"]["ate_ratio_to_fej"]
    report["targets"] = {"default_ate_ratio_100_particles": ratio, "default_ate_ratio_met": ratio <= 1.2,
                         "update_ms_100_particles_40_landmarks": at40["update_ms_median"],
                         "update_ms_met": at40["update_ms_median"] < 2.0}
    print(json.dumps(_finite(report), allow_nan=False))


def _finite(x):
    """The report with non-finite numbers as None (a NEES is infinite where a collapsed particle
    set claims a singular covariance: ``nees_median`` and the in-band share still say how it did)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


if __name__ == "__main__":
    main()
