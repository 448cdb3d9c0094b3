"""Test helpers: in-process runs of the sim, sensor and estimator logic (no Zenoh), and a
simulated run straight through slamcore for the smoother."""

import math

import numpy as np

from nodes.estimator import EstimatorLogic
from nodes.sensor import SensorLogic
from nodes.sim import SimLogic
from schemas import Keys, encode
from schemas.scenario import parse_scenario
from slamcore.simulation import Command, RobotSim, SensorModel, simulate_scan
from slamcore.smoother import Controls, Sightings

SMALL_SCENARIO = """
name = "small"
seed = 3
duration = 12.0
rate_hz = 10.0
[world.random]
count = 15
area = [-3.0, -3.0, 9.0, 9.0]
min_separation = 1.0
[robot]
commands = [{ duration = 5.0, v = 1.0, omega = 0.0 }, { duration = 2.0, v = 1.0, omega = 0.7853981633974483 }]
"""


def small_scenario(**overrides) -> object:
    """A 12 s run of one 14 s loop past 15 landmarks (``SMALL_SCENARIO``), fields overridden."""
    scenario = parse_scenario(SMALL_SCENARIO)
    for k, v in overrides.items():
        setattr(scenario, k, v)
    return scenario


def generate_inputs(scenario, keys: Keys):
    """The sim and sensor outputs of a scenario, in publication order: list of (key, bytes)."""
    sim, sensor = SimLogic(scenario, keys), SensorLogic(scenario, keys)
    out = []

    def emit(pairs):
        for key, msg in pairs:
            out.append((key, encode(msg)))
            if key == keys.truth_pose:
                emit(sensor.on_pose(msg))

    emit(sim.start())
    while not sim.done:
        emit(sim.tick())
    emit(sim.end())
    emit(sensor.end())
    return out


def run_estimator(scenario, keys: Keys, inputs, eos=True, prepare_ahead=True):
    """Feed (key, bytes) inputs to a fresh EstimatorLogic; returns (logic, outputs)."""
    logic = EstimatorLogic(scenario.estimator, keys, scenario.robot.initial_pose, prepare_ahead=prepare_ahead)
    outputs = []
    for key, data in inputs:
        if key in (keys.odom, keys.scan):
            outputs += logic.on_input(key, data)
        elif eos and "/eos/" in key:
            outputs += logic.on_eos(key, data)
    outputs += logic.finish()
    return logic, outputs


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


def sightings_of(rows, r_std: float, b_std: float) -> Sightings:
    """(node, id, range, bearing) rows as smoother Sightings with these sigmas."""
    s = np.array(rows, dtype=float).reshape(-1, 4)
    return Sightings(s[:, 0].astype(int), s[:, 1].astype(int), s[:, 2], s[:, 3],
                     np.full(len(s), r_std), np.full(len(s), b_std))
