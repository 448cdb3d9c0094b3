"""Filter consistency statistics: NEES and NIS with their chi-square acceptance bounds."""

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri

from slamcore.angles import wrap_angle


def pose_error(estimate, truth) -> np.ndarray:
    """Estimate minus truth of a pose [x, y, theta], heading difference wrapped."""
    e = np.asarray(estimate, dtype=float)[:3] - np.asarray(truth, dtype=float)[:3]
    e[2] = wrap_angle(e[2])
    return e


def nees(error, cov) -> float:
    """Normalised estimation error squared, error^T cov^-1 error."""
    error = np.asarray(error, dtype=float)
    return float(error @ np.linalg.solve(np.asarray(cov, dtype=float), error))


def nis(innovation, S) -> float:
    """Normalised innovation squared, nu^T S^-1 nu."""
    return nees(innovation, S)


def chi2_quantile(prob: float, dof: int = 2) -> float:
    """The chi-square(dof) quantile at ``prob``: a gate that passes that share of true matches
    (closed form for 2 dof, -2 ln(1 - p), which is what every per-sighting gate uses)."""
    return -2.0 * math.log1p(-prob) if dof == 2 else float(chdtri(dof, 1.0 - prob))


def chi2_bounds(dof: int, runs: int = 1, prob: float = 0.95) -> tuple[float, float]:
    """Two-sided ``prob`` bounds of the average of ``runs`` chi-square(dof) samples."""
    tail = 0.5 * (1.0 - prob)
    # chdtri(k, q) is the chi-square(k) quantile with upper tail q (scipy.special imports fast)
    return float(chdtri(runs * dof, 1.0 - tail)) / runs, float(chdtri(runs * dof, tail)) / runs


def covariance_ellipse(mean, cov2, sigma: float = 2.0, points: int = 36) -> np.ndarray:
    """Closed outline (points+1 x 2) of the sigma-ellipse of a 2x2 covariance."""
    vals, vecs = np.linalg.eigh(np.asarray(cov2, dtype=float))
    t = np.linspace(0.0, 2.0 * math.pi, points + 1)
    circle = np.stack([np.cos(t), np.sin(t)], axis=1)
    return np.asarray(mean, dtype=float) + sigma * (circle * np.sqrt(np.maximum(vals, 0.0))) @ vecs.T


@dataclass(frozen=True)
class MonteCarloWorld:
    """Where a consistency run drives: ``path`` "ring" (a 5 m circle at 1 m/s and 0.2 rad/s among
    :func:`~slamcore.simulation.ring_world` landmarks, some on the path), "waypoints" (random
    waypoints, :func:`~slamcore.simulation.waypoint_controls`) or "figure8" (circles at
    ``max_turn_rate``, alternately left and right), the latter two among ``landmarks`` uniform in
    the square of ``half_width``; the range-bearing sensor's range and field of view."""

    path: str = "ring"
    landmarks: int = 20
    half_width: float = 10.0
    max_range: float = 6.0
    fov: float = math.pi
    speed: float = 1.0
    max_turn_rate: float = 0.2

    def __post_init__(self):
        if self.path not in ("ring", "waypoints", "figure8"):
            raise ValueError(f"unknown path {self.path!r}: ring, waypoints or figure8")


# The ring, and worlds unlike it: few landmarks (long blind stretches), a narrow field of view,
# fast turns, many landmarks close together, a long-range sensor seeing all round.
WORLDS = {
    "ring": MonteCarloWorld(),
    "sparse": MonteCarloWorld("waypoints", 6, 10.0, speed=0.8, max_turn_rate=0.5),
    "narrow-fov": MonteCarloWorld("waypoints", 30, 8.0, 10.0, math.pi / 3, 0.8, 0.5),
    "fast-turns": MonteCarloWorld("figure8", 20, 6.0, max_turn_rate=1.0),
    "dense": MonteCarloWorld("waypoints", 60, 5.0, 4.0, speed=0.6, max_turn_rate=0.6),
    "long-range": MonteCarloWorld("waypoints", 15, 15.0, 20.0, 2.0 * math.pi, 1.0, 0.4),
}


def consistency_run(seed: int, steps: int, configs: dict, dt: float = 0.1,
                    world: MonteCarloWorld = WORLDS["ring"]) -> dict:
    """One seeded Monte-Carlo run in ``world`` (by default the ring: a robot on a 5 m circle among
    landmarks some of which are on its path, seen by a 6 m, 180-degree sensor), known
    association, through one EKF per config (name -> FilterConfig) on the same data, noise as the
    configs declare (the first's). Per config: pose NEES and position error at every step, and the
    final joint map NEES with its dof: of the published covariance (``map_nees``,
    :meth:`~slamcore.ekf.EkfSlam.slam_state`) and of the filter's own (``map_nees_filter``)."""
    from slamcore.ekf import EkfSlam, Observation
    from slamcore.simulation import (
        Command,
        RobotSim,
        SensorModel,
        figure_eight_controls,
        ring_world,
        simulate_scan,
        waypoint_controls,
    )

    rng = np.random.default_rng(seed)
    c0 = next(iter(configs.values()))
    if world.path == "ring":
        lms, start, controls = ring_world(rng), (0.0, -5.0, 0.0), None
    else:
        lms, start = rng.uniform(-world.half_width, world.half_width, (world.landmarks, 2)), (0.0, 0.0, 0.0)
        controls = (figure_eight_controls(steps, dt, world.speed, world.max_turn_rate) if world.path == "figure8" else
                    waypoint_controls(rng, steps, dt, 0.8 * world.half_width, world.speed, world.max_turn_rate, start))
    robot = RobotSim(start, [Command(1e9, 1.0, 0.2)] if controls is None else [], False, c0.v_std, c0.omega_std, rng)
    sensor = SensorModel(max_range=world.max_range, fov=world.fov, range_std=c0.range_std,
                         bearing_std=c0.bearing_std)
    filters = {name: EkfSlam(cfg, start) for name, cfg in configs.items()}
    out = {name: {"nees": np.empty(steps), "err": np.empty(steps)} for name in configs}
    for k in range(steps):
        v, w = robot.step(k * dt, dt) if controls is None else robot.drive(*controls[k], dt)
        obs = [Observation(r, b, lid) for r, b, lid, _ in simulate_scan(sensor, robot.pose, lms, range(len(lms)), rng)]
        for name, f in filters.items():
            f.predict(v, w, dt)
            f.update(obs)
            e = pose_error(f.pose, robot.pose)
            out[name]["nees"][k] = nees(e, f.pose_cov)
            out[name]["err"][k] = math.hypot(e[0], e[1])
    for name, f in filters.items():
        mean, cov = f.slam_state()
        e = mean[3:] - lms[f.landmark_ids].ravel()
        own = f.cov[-len(e):, -len(e):]
        out[name]["map_nees"] = float(e @ np.linalg.solve(cov[3:, 3:], e))
        out[name]["map_nees_filter"] = float(e @ np.linalg.solve(own, e))
        out[name]["map_dof"] = len(e)
    return out


def lost_robot_run(seed: int, config, remap_after: int, window: int, reanchor: bool = False, **slipping) -> dict:
    """One seeded run of :func:`~slamcore.simulation.slipping_ring` (``slipping``: its slip,
    slip_at, steps, turn_scale) through an EKF with the estimator's map upkeep
    (:class:`~slamcore.relocalise.MapUpkeep`: re-mapping after ``remap_after`` rejections,
    relocalising from ``window`` scans, 0: never), and with ``reanchor`` re-anchored on the causal
    solve after each repair (:class:`~slamcore.causal.CausalSolve`, as the estimator's
    ``reanchor_on_repair``). The position error at every step, the fixes (step, Fix, true pose),
    the landmarks re-mapped, and the final map with the true one."""
    from slamcore.causal import CausalSolve
    from slamcore.ekf import EkfSlam, Observation
    from slamcore.relocalise import MapUpkeep
    from slamcore.simulation import slipping_ring

    cfg = config
    landmarks, start, run = slipping_ring(np.random.default_rng(seed), cfg.v_std, cfg.omega_std, cfg.range_std,
                                          cfg.bearing_std, **slipping)
    ekf = EkfSlam(cfg, start)
    upkeep = MapUpkeep(remap_after, window, cfg)
    solve = CausalSolve(start, cfg.initial_pose_std, cfg.pose_noise_std, cfg.gate_prob) if reanchor else None
    errors, fixes, remapped = np.empty(len(run)), [], 0
    r_var, b_var = cfg.range_std ** 2, cfg.bearing_std ** 2
    for k, (v, w, dt, scan, truth) in enumerate(run):
        ekf.predict(v, w, dt)
        upkeep.odometry(v, w, dt)
        if solve is not None:  # the predicted pose, as the estimator records it
            solve.odometry(v, w, dt, cfg.v_std, cfg.omega_std, ekf.pose)
        obs = [Observation(r, b, lid) for r, b, lid, _ in scan]
        res = ekf.update(obs)
        done = upkeep.after_scan(ekf, obs, res, r_var, b_var)
        if solve is not None:
            solve.scan(obs, r_var, b_var, res.accepted + res.new_landmarks)
            if done.remapped or done.fix is not None:
                solve.solve_into(ekf)
        remapped += len(done.remapped)
        if done.fix is not None:
            fixes.append((k, done.fix, truth))
        errors[k] = math.dist(ekf.pose[:2], truth[:2])
    return {"errors": errors, "fixes": fixes, "remapped": remapped,
            "map": ekf.landmark_means, "true_map": landmarks[ekf.landmark_ids]}
