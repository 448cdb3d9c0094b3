"""The scenario's world, built the same way by every node that needs it (seeded, pure)."""

import numpy as np

from schemas.errors import ScenarioError
from schemas.scenario import MAX_RANDOM_LANDMARKS, Scenario
from slamcore.simulation import Command, RobotSim, SensorModel, random_landmarks

# one independent random stream per source, spawned from the scenario seed
_WORLD, _ROBOT, _SENSOR = range(3)


def rng_for(scenario: Scenario, which: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(scenario.seed).spawn(3)[which])


def landmarks(scenario: Scenario) -> tuple[list[int], np.ndarray]:
    """True landmark ids and positions (N x 2): the explicit ones, then the random ones. Raises
    ScenarioError for a world that cannot be built (a duplicate id, landmarks that do not fit)."""
    ids = [lm.id for lm in scenario.world.landmarks]
    pts = [(lm.x, lm.y) for lm in scenario.world.landmarks]
    if len(set(ids)) != len(ids):
        raise ScenarioError("duplicate landmark id in the scenario's world.landmarks")
    rnd = scenario.world.random
    if rnd is not None and rnd.count > 0:
        start = max(ids, default=-1) + 1
        try:
            extra = random_landmarks(rng_for(scenario, _WORLD), rnd.count, rnd.area, rnd.min_separation,
                                     max_tries=MAX_RANDOM_LANDMARKS)
        except ValueError as exc:
            raise ScenarioError(f"world.random: {exc}") from None
        ids += list(range(start, start + rnd.count))
        pts += [tuple(p) for p in extra]
    return ids, np.array(pts, dtype=float).reshape(len(ids), 2)


def robot(scenario: Scenario) -> RobotSim:
    r = scenario.robot
    return RobotSim(r.initial_pose, [Command(c.duration, c.v, c.omega) for c in r.commands], r.repeat,
                    scenario.odometry.v_std, scenario.odometry.omega_std, rng_for(scenario, _ROBOT))


def sensor_model(scenario: Scenario) -> SensorModel:
    s = scenario.sensor
    return SensorModel(s.max_range, s.fov, s.range_std, s.bearing_std, s.detection_prob, s.clutter_rate,
                       s.outlier_prob, s.min_range)


def sensor_rng(scenario: Scenario) -> np.random.Generator:
    return rng_for(scenario, _SENSOR)


def tick_ns(scenario: Scenario) -> int:
    return int(round(1e9 / scenario.rate_hz))


def tick_count(scenario: Scenario) -> int:
    return int(round(scenario.duration * scenario.rate_hz))
