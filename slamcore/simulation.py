"""Ground-truth simulation: landmark layouts, a robot following a command schedule, and a
range-bearing sensor with field of view, detection probability and clutter.

World frame, SI units, radians. Randomness comes only from the ``numpy.random.Generator``
passed in, so the same seed gives the same world, noise and scans.
"""

import math
from dataclasses import dataclass

import numpy as np

from slamcore.angles import wrap_angle
from slamcore.models import motion, observe
from slamcore.smoother import Controls, Sightings


def random_landmarks(rng: np.random.Generator, count: int, area, min_separation: float = 0.0,
                     max_tries: int = 100_000) -> np.ndarray:
    """``count`` points uniform in ``area`` = (xmin, ymin, xmax, ymax), pairwise >= min_separation:
    each draw is kept if no kept point is closer (only those within two cells of a grid with cells
    at least ``min_separation`` wide can be)."""
    xmin, ymin, xmax, ymax = area
    points: list[tuple[float, float]] = []
    cells: dict[tuple[int, int], list[tuple[float, float]]] = {}
    cell = max(min_separation, max(xmax - xmin, ymax - ymin) / 4096)  # at most 4096 cells a side
    tries = 0
    while len(points) < count:
        tries += 1
        if tries > max_tries:
            raise ValueError(f"cannot place {count} landmarks {min_separation} m apart in {area}")
        p = (float(rng.uniform(xmin, xmax)), float(rng.uniform(ymin, ymax)))
        if min_separation > 0.0:
            cx, cy = math.floor((p[0] - xmin) / cell), math.floor((p[1] - ymin) / cell)
            near = (q for i in range(cx - 2, cx + 3) for j in range(cy - 2, cy + 3) for q in cells.get((i, j), ()))
            if any(math.hypot(p[0] - q[0], p[1] - q[1]) < min_separation for q in near):
                continue
            cells.setdefault((cx, cy), []).append(p)
        points.append(p)
    return np.array(points).reshape(count, 2)


@dataclass(frozen=True)
class Command:
    duration: float
    v: float
    omega: float


def command_at(commands: list[Command], t: float, repeat: bool) -> tuple[float, float]:
    """The (v, omega) commanded at time t of a schedule; (0, 0) after its end unless repeated."""
    total = sum(c.duration for c in commands)
    if not commands or total <= 0:
        return 0.0, 0.0
    if repeat:
        t = math.fmod(t, total)
    for c in commands:
        if t < c.duration:
            return c.v, c.omega
        t -= c.duration
    return 0.0, 0.0


class RobotSim:
    """A unicycle driven exactly by its commands; odometry reports them with Gaussian noise."""

    def __init__(self, pose, commands: list[Command], repeat: bool, v_std: float, omega_std: float,
                 rng: np.random.Generator):
        self.pose = np.array(pose, dtype=float)
        self.pose[2] = wrap_angle(self.pose[2])
        self.commands, self.repeat = commands, repeat
        self.v_std, self.omega_std = v_std, omega_std
        self.rng = rng

    def step(self, t_start: float, dt: float) -> tuple[float, float]:
        """Drive over (t_start, t_start + dt]; returns the noisy odometry (v, omega)."""
        return self.drive(*command_at(self.commands, t_start, self.repeat), dt)

    def drive(self, v: float, omega: float, dt: float) -> tuple[float, float]:
        """Drive (v, omega) for dt, whatever the schedule says; returns the noisy odometry."""
        self.pose = motion(self.pose, v, omega, dt)
        noise = self.rng.normal(0.0, 1.0, 2)
        return v + self.v_std * noise[0], omega + self.omega_std * noise[1]


@dataclass(frozen=True)
class SensorModel:
    max_range: float
    fov: float
    range_std: float
    bearing_std: float
    detection_prob: float = 1.0
    clutter_rate: float = 0.0
    outlier_prob: float = 0.0
    min_range: float = 0.05


def simulate_scan(model: SensorModel, pose, landmarks: np.ndarray, ids, rng: np.random.Generator):
    """Observations of one scan as (range, bearing, sensed_id, true_id): the id the sensor reports
    (None for clutter) and the truth (None for clutter and gross errors).

    Landmarks inside range and field of view are detected with ``detection_prob``; a Poisson
    number of clutter detections (mean ``clutter_rate``) is uniform in range and field of view. With
    ``outlier_prob`` a detection is a gross error instead (range uniform, bearing noise x10) and
    counts as a false detection (true id None). Order: detections by landmark order, then clutter.
    """
    out = []
    half = 0.5 * model.fov
    for lid, lm in zip(ids, landmarks):
        r, b = observe(pose, lm)
        detect = rng.uniform() < model.detection_prob  # drawn for every landmark: stable streams
        noise = rng.normal(0.0, 1.0, 2)
        if r > model.max_range or abs(b) > half or not detect:
            continue
        rr = r + model.range_std * noise[0]
        if rr < model.min_range:
            continue
        true_id = int(lid)
        if model.outlier_prob > 0 and rng.uniform() < model.outlier_prob:
            rr = float(rng.uniform(model.min_range, model.max_range))
            noise[1] *= 10.0
            true_id = None
        out.append((float(rr), wrap_angle(float(b + model.bearing_std * noise[1])), int(lid), true_id))
    n_clutter = int(rng.poisson(model.clutter_rate)) if model.clutter_rate > 0 else 0
    for _ in range(n_clutter):
        r = float(rng.uniform(model.min_range, model.max_range))
        b = float(rng.uniform(-half, half))
        out.append((r, b, None, None))
    return out


LOOP_COMMANDS = [Command(6.0, 1.0, 0.0), Command(2.0, 1.0, math.pi / 4)]
LANDMARK_GRID = np.array([(x, y) for x in (-2.0, 2.0, 6.0, 10.0) for y in (-3.0, 3.0, 9.0)])


def simulated_run(rng: np.random.Generator, steps: int, dt: float, v_std: float, w_std: float, r_std: float,
                  b_std: float, scan_every: int = 1):
    """A seeded run of LOOP_COMMANDS past LANDMARK_GRID (range 5 m, half-circle view), a scan after
    every ``scan_every`` controls: (Controls, sightings as (node, id, range, bearing) rows, true
    poses, landmarks)."""
    robot = RobotSim((0.0, 0.0, 0.0), LOOP_COMMANDS, True, v_std, w_std, rng)
    sensor = SensorModel(max_range=5.0, fov=math.pi, range_std=r_std, bearing_std=b_std)
    u, rows, truth = [], [], [robot.pose.copy()]
    for k in range(steps):
        u.append(robot.step(k * dt, dt))
        truth.append(robot.pose.copy())
        if (k + 1) % scan_every == 0:
            for r, b, lid, _ in simulate_scan(sensor, robot.pose, LANDMARK_GRID, range(len(LANDMARK_GRID)), rng):
                rows.append((k + 1, lid, r, b))
    u = np.array(u)
    controls = Controls(u[:, 0], u[:, 1], np.full(steps, dt), np.full(steps, v_std), np.full(steps, w_std))
    return controls, rows, np.array(truth), LANDMARK_GRID


def ring_world(rng: np.random.Generator, count: int = 20, radius: float = 5.0) -> np.ndarray:
    """``count`` landmarks around a circle of ``radius`` (a robot's path): every 4th on it (within
    0.15 m), the others 2-8 m from the centre. Passing within centimetres of a landmark is where a
    linearisation at a poor first estimate fails."""
    angles = np.linspace(0, 2 * np.pi, count, endpoint=False)
    r = np.where(np.arange(count) % 4 == 0, radius + rng.uniform(-0.15, 0.15, count), rng.uniform(2.0, 8.0, count))
    return np.stack([r * np.cos(angles), r * np.sin(angles)], axis=1)


def waypoint_controls(rng: np.random.Generator, steps: int, dt: float, half_width: float, speed: float,
                      max_turn_rate: float, start) -> list[tuple[float, float]]:
    """The (v, omega) of each step of a robot steering from ``start`` at random waypoints in the
    square of ``half_width`` about the origin (a new one within 1 m of the last): turning at
    twice its heading error up to ``max_turn_rate``, slowing in turns to 0.2 of ``speed``."""
    pose = np.array(start, dtype=float)
    goal = rng.uniform(-half_width, half_width, 2)
    out = []
    for _ in range(steps):
        if math.hypot(goal[0] - pose[0], goal[1] - pose[1]) < 1.0:
            goal = rng.uniform(-half_width, half_width, 2)
        err = wrap_angle(math.atan2(goal[1] - pose[1], goal[0] - pose[0]) - pose[2])
        v, omega = speed * max(0.2, math.cos(err)), max(-max_turn_rate, min(max_turn_rate, 2.0 * err))
        out.append((v, omega))
        pose = motion(pose, v, omega, dt)
    return out


def figure_eight_controls(steps: int, dt: float, speed: float, turn_rate: float) -> list[tuple[float, float]]:
    """Full circles at ``turn_rate``, alternately left and right."""
    per_circle = max(1, int(2.0 * math.pi / abs(turn_rate) / dt))
    return [(speed, turn_rate if (k // per_circle) % 2 == 0 else -turn_rate) for k in range(steps)]


def sightings_of(rows, r_std: float, b_std: float) -> Sightings:
    """(node, id, range, bearing) rows as smoother Sightings with these sigmas."""
    s = np.array(rows, dtype=float).reshape(-1, 4)
    return Sightings(s[:, 0].astype(int), s[:, 1].astype(int), s[:, 2], s[:, 3],
                     np.full(len(s), r_std), np.full(len(s), b_std))


def slipping_ring(rng: np.random.Generator, v_std: float, omega_std: float, range_std: float, bearing_std: float,
                  slip: float = 1.0, slip_at: int = 600, steps: int = 1400, turn_scale: float = 1.0,
                  dt: float = 0.1):
    """A robot circling the :func:`ring_world` (1 m/s, 0.2 rad/s) seen by a 6 m, 180-degree sensor,
    whose true heading slips by ``slip`` rad at step ``slip_at`` and whose odometry reports
    ``turn_scale`` times its true turn rate from then on, neither of which the odometry says:
    (landmarks, start pose, steps), each step (v, omega, dt, scan rows (range, bearing, id,
    visible), the true pose after it)."""
    landmarks = ring_world(rng)
    start = (0.0, -5.0, 0.0)
    robot = RobotSim(start, [Command(1e9, 1.0, 0.2)], False, v_std, omega_std, rng)
    sensor = SensorModel(max_range=6.0, fov=math.pi, range_std=range_std, bearing_std=bearing_std)
    out = []
    for k in range(steps):
        v, w = robot.step(k * dt, dt)
        if k == slip_at:
            robot.pose[2] += slip
        if k >= slip_at:
            w *= turn_scale
        out.append((v, w, dt, simulate_scan(sensor, robot.pose, landmarks, range(len(landmarks)), rng),
                    robot.pose.copy()))
    return landmarks, start, out
