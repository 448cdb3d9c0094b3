"""The scenario file format (TOML): world, robot commands, tick rate, noise, sensor, estimator.

Decoded strictly with msgspec: an unknown key is an error that names it. Units are SI and
radians; every noise is a 1-sigma value.
"""

import math
import pathlib
import tomllib

import msgspec

from schemas.errors import ScenarioError
from schemas.finite import check_finite
from schemas.messages import MAX_TIME_S, LandmarkPoint
from slamcore.models import check_noise_windows

ASSOCIATIONS = ("known", "nn", "jcbb")  # data association policies of the estimator
# estimators: the seed's EKF-SLAM, the FEJ-EKF, the OC-EKF, FastSLAM 2.0 (slamcore.fastslam)
METHODS = ("ekf", "fej", "oc", "riekf", "fastslam2")


class Strict(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    pass


MAX_STD = 1e6  # m, rad, m/s, rad/s: a noise model's sigma
MAX_RANDOM_LANDMARKS = 100_000  # the tries nodes.world gives the placement: it cannot place more


class RandomLandmarks(Strict):
    """``count`` landmarks uniform in ``area`` = [xmin, ymin, xmax, ymax], at least
    ``min_separation`` apart, drawn from the scenario seed."""

    count: int
    area: tuple[float, float, float, float]
    min_separation: float = 0.0


class World(Strict):
    landmarks: list[LandmarkPoint] = []
    random: RandomLandmarks | None = None


class Command(Strict):
    duration: float
    v: float
    omega: float


class Robot(Strict):
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    commands: list[Command] = []
    repeat: bool = True


class OdometryNoise(Strict):
    """Noise on the reported (v, omega); ``declare_noise`` puts v_std/omega_std in each message."""

    v_std: float = 0.05
    omega_std: float = 0.02
    declare_noise: bool = True


class Sensor(Strict):
    every_ticks: int = 1
    min_range: float = 0.05  # m: nothing closer is detected
    max_range: float = 6.0
    fov: float = math.pi
    range_std: float = 0.1
    bearing_std: float = 0.02
    detection_prob: float = 1.0
    unknown_ids: bool = False
    clutter_rate: float = 0.0  # mean false detections per scan (Poisson, uniform in range and fov)
    outlier_prob: float = 0.0  # chance a detection is a gross error instead
    declare_noise: bool = True


class Limits(Strict):
    """What the estimator takes as physically possible input; beyond it an input is a counted,
    logged drop (never a crash, never a silent change of the estimate). The defaults are far
    beyond any real robot or sensor, and within what the filters' arithmetic handles."""

    max_speed: float = 100.0  # |v| [m/s], and v_std
    max_turn_rate: float = 100.0  # |omega| [rad/s], and omega_std
    max_dt: float = 3600.0  # odometry interval [s]
    max_range: float = 1.0e4  # range [m], and range_std
    max_bearing: float = 2 * math.pi  # |bearing| [rad], and bearing_std
    min_std: float = 1e-9  # any sigma a message declares [m, rad, m/s, rad/s]: its square stays a normal number
    landmark_ids: tuple[int, int] = (0, 2**31 - 1)  # the ids a sighting may carry, inclusive
    max_observations: int = 10_000  # per scan
    max_message_bytes: int = 4 << 20  # an input larger than this is refused undecoded (its header alone read)
    max_landmarks: int = 5_000  # in the state (known ids): sightings of new ids beyond are dropped
    max_stamp_lead: float = 3600.0  # [s] a stamp this far past its stream's last one is refused
    input_queue: int = 4096  # inputs waiting per stream before Zenoh is back-pressured
    max_pending_queries: int = 64  # estimate/state queries waiting; more are refused
    max_queries_per_s: float = 100.0  # estimate/state answers per second; faster ones are refused


class Estimator(Strict):
    """Filter noise used when a message does not declare its own, the gate, and output rates."""

    v_std: float = 0.05
    omega_std: float = 0.02
    range_std: float = 0.1
    bearing_std: float = 0.02
    pose_noise_std: tuple[float, float, float] | None = None
    initial_pose_std: tuple[float, float, float] = (1e-3, 1e-3, 1e-3)
    gate_prob: float | None = 0.999
    joseph: bool = False
    # the estimator: "ekf", "fej", "oc", "riekf" or "fastslam2"; unset: "fej" if first_estimate_jacobians, else "ekf"
    method: str | None = None
    # FEJ-EKF linearisation (slamcore.FilterConfig): consistent over long runs; false: the seed's filter
    first_estimate_jacobians: bool = True
    # FEJ: observations of a landmark whose current estimate is further from its first than this
    # fraction of the robot's distance to it take the OC-EKF's Jacobian (slamcore.FilterConfig); 0: never
    constrain_when_first_estimate_off: float = 0.2
    # ekf/fej/oc/riekf: a sighting of a mapped landmark is not fused when the spread of the
    # landmark's position relative to the robot is over this many times its predicted range (the
    # robot may be on its far side: slamcore FilterConfig.max_spread_to_range; README, Estimators,
    # for where it helps and where it does not); 0: off, every sighting fused
    max_spread_to_range: float = 0.0
    # fastslam2: particle count, the seed of its random generator, and the effective sample size
    # (a fraction of the particles) under which it resamples
    particles: int = 100
    seed: int = 0
    resample_threshold: float = 0.5
    map_period: float = 1.0
    stall_timeout: float = 5.0
    association: str = "known"
    # known association: a landmark whose sightings are gated out this many scans in a row is
    # re-mapped from its next sighting (slamcore.mapping.RejectionStreaks); 0: never
    remap_after_rejections: int = 3
    # known association, ekf/fej/oc: when the filter's pose disagrees with the other landmarks too
    # (a lost robot), the last this many scans with sightings relocalise it against the map instead
    # of re-mapping (slamcore.relocalise.MapUpkeep); 0: never
    relocalise_window: int = 40
    # known association, ekf/fej/oc/riekf: after a scan on which the map was repaired (a landmark
    # re-mapped, the robot relocalised), the filter takes the pose, the map and their covariance
    # from the smoother run over every input so far (slamcore.causal; docs/real-data.md)
    reanchor_on_repair: bool = False
    # ekf/fej/oc: estimate a turn-rate bias of the odometry (the robot turns at omega + b) as a
    # state with this prior 1-sigma [rad/s], drifting by turn_bias_walk [rad/s per sqrt(s)]; unset: no
    # state (fastslam2 has none: its particles run without it, and say so when it is set)
    turn_bias_std: float | None = None
    turn_bias_walk: float = 0.0
    # ekf/fej/oc/riekf: odometry whose error is correlated in time, as [window_s, v_ratio,
    # omega_ratio] by increasing window (sigma fitted over that window / the messages' sigma,
    # at most 1; zslam calibrate fits them): each step's noise is scaled to the error expected
    # since the last sighting, falling back on the full noise for a scan it does not explain
    # (slamcore FilterConfig.odometry_noise_windows); empty: white noise at the messages' sigmas
    odometry_noise_windows: list[tuple[float, float, float]] = []
    # unknown association (nn, jcbb): the gate beyond which an observation founds a new landmark,
    # sightings to promote a provisional landmark, and misses (predicted visible, not seen) to drop it
    new_landmark_gate_prob: float = 0.9999999
    promote_after: int = 3
    delete_after: int = 3
    provisional_lifetime: int = 10
    # the sensor's range (min, max) and field of view, to predict what should be seen
    min_range: float = 0.05
    max_range: float = 6.0
    fov: float = math.pi
    limits: Limits = msgspec.field(default_factory=Limits)


def estimator_method(cfg: Estimator) -> str:
    """The estimator a config selects (``method``, else by ``first_estimate_jacobians``)."""
    if cfg.method is not None:
        return cfg.method
    return "fej" if cfg.first_estimate_jacobians else "ekf"


def duration_problem(duration: float) -> str | None:
    """Why a sim of ``duration`` seconds cannot run, or None: it must be > 0, and short enough
    that its stamps fit int64 nanoseconds."""
    if not duration > 0:
        return "duration must be > 0"
    if not duration < MAX_TIME_S:
        return f"duration must be under {MAX_TIME_S:.4g} s (stamps are int64 nanoseconds)"
    return None


class Scenario(Strict):
    name: str = "scenario"
    seed: int = 0
    duration: float = 60.0
    rate_hz: float = 10.0
    world: World = msgspec.field(default_factory=World)
    robot: Robot = msgspec.field(default_factory=Robot)
    odometry: OdometryNoise = msgspec.field(default_factory=OdometryNoise)
    sensor: Sensor = msgspec.field(default_factory=Sensor)
    estimator: Estimator = msgspec.field(default_factory=Estimator)

    def __post_init__(self):
        try:
            check_finite(self)
        except ValueError as exc:  # NaN or infinity in a TOML file: every setting is a finite number
            raise ValueError(str(exc).replace("`$.", "`")) from None
        problems = _value_problems(self)
        if problem := duration_problem(self.duration):
            problems.append(problem)
        if self.rate_hz <= 0:
            problems.append("rate_hz must be > 0")
        elif self.rate_hz > 1e9:
            problems.append("rate_hz must be at most 1e9 (stamps are whole nanoseconds)")
        if self.sensor.every_ticks < 1:
            problems.append("sensor.every_ticks must be >= 1")
        if not 0.0 <= self.sensor.min_range < self.sensor.max_range:
            problems.append("sensor needs 0 <= min_range < max_range")
        if not 0.0 <= self.estimator.min_range < self.estimator.max_range:
            problems.append("estimator needs 0 <= min_range < max_range")
        if not 0.0 <= self.sensor.detection_prob <= 1.0:
            problems.append("sensor.detection_prob must be in [0, 1]")
        if self.estimator.association not in ASSOCIATIONS:
            problems.append("estimator.association must be known, nn or jcbb")
        if self.estimator.gate_prob is not None and not 0.0 < self.estimator.gate_prob < 1.0:
            problems.append("estimator.gate_prob must be in (0, 1)")
        if self.estimator.method is not None and self.estimator.method not in METHODS:
            problems.append(f"estimator.method must be one of {', '.join(METHODS)}")
        if not 1 <= self.estimator.particles <= 1_000_000:
            problems.append("estimator.particles must be in [1, 1000000]")
        if not 0.0 <= self.estimator.resample_threshold <= 1.0:
            problems.append("estimator.resample_threshold must be in [0, 1]")
        if self.estimator.remap_after_rejections < 0:
            problems.append("estimator.remap_after_rejections must be >= 0")
        if self.estimator.relocalise_window < 0 or self.estimator.relocalise_window == 1:
            problems.append("estimator.relocalise_window must be 0 (off) or at least 2")
        if not 0.0 <= self.estimator.constrain_when_first_estimate_off < math.inf:
            problems.append("estimator.constrain_when_first_estimate_off must be >= 0")
        if not 0.0 <= self.estimator.max_spread_to_range < math.inf:
            problems.append("estimator.max_spread_to_range must be >= 0 (0: off)")
        bias_std, walk = self.estimator.turn_bias_std, self.estimator.turn_bias_walk
        if bias_std is not None and not 0.0 < bias_std < math.inf:
            problems.append("estimator.turn_bias_std must be > 0 (or unset)")
        if not 0.0 <= walk < math.inf:
            problems.append("estimator.turn_bias_walk must be >= 0")
        try:
            check_noise_windows(self.estimator.odometry_noise_windows)
        except ValueError as exc:
            problems.append(f"estimator.{exc}")
        lim = self.estimator.limits
        if lim.input_queue < 1 or lim.max_pending_queries < 1:
            problems.append("estimator.limits.input_queue and max_pending_queries must be >= 1")
        if not 0.0 < lim.max_queries_per_s < math.inf:
            problems.append("estimator.limits.max_queries_per_s must be > 0")
        if problems:
            raise ValueError("; ".join(problems))


def _value_problems(sc: "Scenario") -> list[str]:
    """What is wrong with a scenario's sigmas, angles, probabilities, counts and limits (each a phrase)."""
    odo, sen, est, lim = sc.odometry, sc.sensor, sc.estimator, sc.estimator.limits
    problems = []
    for where, declared, sigmas in (("odometry", odo.declare_noise, (odo.v_std, odo.omega_std)),
                                    ("sensor", sen.declare_noise, (sen.range_std, sen.bearing_std))):
        if any(std < 0 or (declared and std < lim.min_std) for std in sigmas):  # the estimator would refuse them
            problems.append(f"{where} sigmas must be >= estimator.limits.min_std ({lim.min_std}; >= 0 with "
                            "declare_noise = false)")
    if min(est.v_std, est.omega_std, est.range_std, est.bearing_std) < lim.min_std:
        problems.append(f"estimator v_std, omega_std, range_std and bearing_std must be >= limits.min_std "
                        f"({lim.min_std})")
    if min(est.initial_pose_std) < 0 or min(est.pose_noise_std or (0.0,)) < 0:
        problems.append("estimator.initial_pose_std and pose_noise_std must be >= 0")
    sigmas = (odo.v_std, odo.omega_std, sen.range_std, sen.bearing_std, est.v_std, est.omega_std, est.range_std,
              est.bearing_std, *est.initial_pose_std, *(est.pose_noise_std or ()), est.turn_bias_std or 0.0,
              est.turn_bias_walk)
    if max(sigmas) > MAX_STD:  # the covariances they make would overflow, or carry no information
        problems.append(f"every sigma (odometry, sensor, estimator) must be at most {MAX_STD:g}")
    for where, fov in (("sensor", sen.fov), ("estimator", est.fov)):
        if not 0.0 < fov <= 2 * math.pi:
            problems.append(f"{where}.fov must be in (0, 2 pi]")
    if sen.clutter_rate < 0 or not 0.0 <= sen.outlier_prob <= 1.0:
        problems.append("sensor needs clutter_rate >= 0 and outlier_prob in [0, 1]")
    elif sen.clutter_rate > lim.max_observations:
        problems.append(f"sensor.clutter_rate must be at most estimator.limits.max_observations "
                        f"({lim.max_observations}): the estimator refuses a scan with more returns")
    if sc.seed < 0 or est.seed < 0:
        problems.append("seed and estimator.seed must be >= 0")
    if any(c.duration < 0 for c in sc.robot.commands):
        problems.append("robot.commands durations must be >= 0")
    rnd = sc.world.random
    if rnd is not None and (rnd.count < 0 or rnd.min_separation < 0 or not (rnd.area[0] < rnd.area[2]
                                                                            and rnd.area[1] < rnd.area[3])):
        problems.append("world.random needs count >= 0, min_separation >= 0 and area [xmin, ymin, xmax, ymax] "
                        "with xmin < xmax, ymin < ymax")
    elif rnd is not None and rnd.count > MAX_RANDOM_LANDMARKS:
        problems.append(f"world.random.count must be at most {MAX_RANDOM_LANDMARKS}")
    if est.map_period <= 0 or est.stall_timeout <= 0:
        problems.append("estimator.map_period and stall_timeout must be > 0")
    if min(est.promote_after, est.delete_after, est.provisional_lifetime) < 1:
        problems.append("estimator.promote_after, delete_after and provisional_lifetime must be >= 1")
    if not 0.0 < est.new_landmark_gate_prob < 1.0:
        problems.append("estimator.new_landmark_gate_prob must be in (0, 1)")
    maxima = (lim.max_speed, lim.max_turn_rate, lim.max_dt, lim.max_range, lim.max_bearing, lim.max_stamp_lead)
    if min(maxima) <= 0 or not 0.0 < lim.min_std < 1.0 or lim.landmark_ids[0] > lim.landmark_ids[1]:
        problems.append("estimator.limits needs maxima > 0, min_std in (0, 1) and landmark_ids [low, high] with "
                        "low <= high")
    if min(lim.max_observations, lim.max_message_bytes, lim.max_landmarks) < 1:
        problems.append("estimator.limits.max_observations, max_message_bytes and max_landmarks must be >= 1")
    return problems


# what a command line may change
ESTIMATOR_OVERRIDES = ("method", "association", "particles", "reanchor_on_repair")


def with_estimator(scenario: Scenario, overrides: dict) -> Scenario:
    """``scenario`` with estimator settings replaced (keys of ESTIMATOR_OVERRIDES), checked
    as the file's own would be."""
    unknown = set(overrides) - set(ESTIMATOR_OVERRIDES)
    if unknown:
        raise ScenarioError(f"cannot override estimator setting(s) {', '.join(sorted(unknown))}")
    if not overrides:
        return scenario
    try:  # replace() checks the new Scenario (its __post_init__)
        return msgspec.structs.replace(scenario, estimator=msgspec.structs.replace(scenario.estimator, **overrides))
    except ValueError as exc:
        raise ScenarioError(f"estimator override: {exc}") from None


def parse_scenario(text: str, source: str = "<scenario>") -> Scenario:
    try:
        return msgspec.toml.decode(text.encode(), type=Scenario)
    except (msgspec.ValidationError, msgspec.DecodeError, tomllib.TOMLDecodeError) as exc:
        raise ScenarioError(f"{source}: {exc}") from None


def load_scenario(path: str | pathlib.Path) -> tuple[Scenario, str]:
    """Read and validate a scenario file; returns the Scenario and its text."""
    path = pathlib.Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario {path}: {exc.strerror}") from None
    return parse_scenario(text, str(path)), text
