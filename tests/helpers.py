"""Test helpers: in-process runs of the sim, sensor and estimator logic (no Zenoh)."""

from nodes.estimator import EstimatorLogic
from nodes.sensor import SensorLogic
from nodes.sim import SimLogic
from schemas import Keys, encode
from schemas.scenario import parse_scenario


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
