"""The pipeline's node logic in one process, no Zenoh: a scenario's sim and sensor outputs in
publication order, and a fresh estimator over recorded inputs. What tests and benchmarks drive
when they need a run without processes; the same classes the nodes run."""

from nodes.estimator import EstimatorLogic
from nodes.sensor import SensorLogic
from nodes.sim import SimLogic
from schemas import Keys, encode
from slamcore.blas import one_blas_thread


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
    """Feed (key, bytes) inputs to a fresh EstimatorLogic (with one BLAS thread, as the estimator
    node); returns (logic, outputs)."""
    logic = EstimatorLogic(scenario.estimator, keys, scenario.robot.initial_pose, prepare_ahead=prepare_ahead)
    outputs = []
    with one_blas_thread():
        for key, data in inputs:
            if key in (keys.odom, keys.scan):
                outputs += logic.on_input(key, data)
            elif eos and "/eos/" in key:
                outputs += logic.on_eos(key, data)
        outputs += logic.finish()
    return logic, outputs
