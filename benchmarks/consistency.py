"""Monte-Carlo consistency of the EKF variants (standard, FEJ, OC, right-invariant) on seeded worlds, known
association, no gate: the robot drives a 5 m circle among 20 landmarks, every 4th of them on
the path (radius 5 +- 0.15 m), the others at 2-8 m; a 6 m, 180-degree range-bearing sensor.
Per variant: time-averaged pose NEES (3 dof) with the 95% band of the mean over the runs, the
fraction of steps inside it, position RMSE, and the final joint map NEES (2 dof per landmark) of
the published covariance (with first estimates carried to the current ones) and of the filter's own.
``--noise-scale`` multiplies the odometry (and ``--sensor-scale`` the sensor) noise; ``--world``
drives elsewhere (few landmarks, a narrow field of view, fast turns, many landmarks close
together, a long-range sensor: slamcore.consistency.WORLDS).

Usage: python -m benchmarks.consistency --json [--runs 50] [--steps 2000] [--world sparse]
       [--max-spread-to-range 1]
"""

import argparse
import json

import numpy as np
from scipy.stats import chi2

from schemas.scenario import Estimator
from slamcore import FilterConfig
from slamcore.consistency import WORLDS, consistency_run

VARIANTS = {"ekf": {}, "fej": {"first_estimate_jacobians": True},
            "oc": {"first_estimate_jacobians": True, "observability_constrained": True},
            "fej+oc": {"first_estimate_jacobians": True,
                       "constrain_when_first_estimate_off": Estimator().constrain_when_first_estimate_off},
            "riekf": {"invariant": True}}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise-scale", type=float, default=1.0)
    ap.add_argument("--sensor-scale", type=float, default=1.0)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS))
    ap.add_argument("--world", choices=list(WORLDS), default="ring",
                    help="where the robot drives (slamcore.consistency.WORLDS; default: the ring)")
    ap.add_argument("--max-spread-to-range", type=float, default=0.0,
                    help="leave unfused the sightings from within a landmark's spread, for every variant "
                         "(estimator.max_spread_to_range; default 0: off)")
    args = ap.parse_args()
    noise = dict(v_std=0.05 * args.noise_scale, omega_std=0.02 * args.noise_scale,
                 range_std=0.1 * args.sensor_scale, bearing_std=0.02 * args.sensor_scale, gate_prob=None,
                 max_spread_to_range=args.max_spread_to_range or None)
    configs = {name: FilterConfig(**noise, **VARIANTS[name]) for name in args.variants}
    world = WORLDS[args.world]
    runs = [consistency_run(args.seed + i, args.steps, configs, world=world) for i in range(args.runs)]
    lo, hi = chi2.ppf([0.025, 0.975], 3 * args.runs) / args.runs
    for name in args.variants:
        mean_nees = np.mean([r[name]["nees"] for r in runs], axis=0)  # per step, over the runs
        map_nees = np.array([r[name]["map_nees"] for r in runs])
        map_nees_filter = np.array([r[name]["map_nees_filter"] for r in runs])
        dof = sum(r[name]["map_dof"] for r in runs)  # landmarks never seen have none
        mlo, mhi = chi2.ppf([0.025, 0.975], dof) / args.runs
        print(json.dumps({
            "variant": name, "world": args.world, "runs": args.runs, "steps": args.steps,
            "noise_scale": args.noise_scale, "sensor_scale": args.sensor_scale,
            "pose_nees_time_average": round(float(mean_nees.mean()), 3),
            "pose_nees_band": [round(float(lo), 3), round(float(hi), 3)],
            "steps_in_band": round(float(np.mean((mean_nees >= lo) & (mean_nees <= hi))), 3),
            "runs_with_nees_over_10": int(sum(np.mean(r[name]["nees"]) > 10 for r in runs)),
            "position_rmse_m": round(float(np.sqrt(np.mean([r[name]["err"] ** 2 for r in runs]))), 4),
            "map_nees_mean": round(float(map_nees.mean()), 2), "map_dof": dof / args.runs,
            "map_nees_of_the_filters_own_covariance": round(float(map_nees_filter.mean()), 2),
            "map_nees_band": [round(float(mlo), 2), round(float(mhi), 2)]}), flush=True)


if __name__ == "__main__":
    main()
