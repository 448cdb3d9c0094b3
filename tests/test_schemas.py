"""Schemas: round-trips, strict decoding of bad input, non-finite refusal, JSON Schemas, keys."""

import json
import math

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas import (
    MESSAGE_TYPES,
    Ack,
    EndOfStream,
    FilterStats,
    InputSeq,
    Keys,
    LandmarkEstimate,
    LandmarkLayout,
    LandmarkPoint,
    MapEstimate,
    Odometry,
    ParticleFilterStats,
    Pose2D,
    PoseEstimate,
    RangeBearing,
    RangeBearingScan,
    SchemaError,
    StateSnapshot,
    TruthAssociations,
    decode,
    encode,
    json_schema,
)
from schemas.scenario import ScenarioError, load_scenario, parse_scenario
from zslam.common import resolve_scenario

EXAMPLES = [
    Pose2D(stamp_ns=5, seq=1, x=1.5, y=-2.0, theta=math.pi),
    LandmarkLayout(stamp_ns=0, seq=0, landmarks=[LandmarkPoint(id=-3, x=1.0, y=2.0)]),
    Odometry(stamp_ns=10, seq=2, v=0.5, omega=-0.1, dt=0.1, v_std=0.05),
    RangeBearingScan(stamp_ns=10, seq=0, observations=[RangeBearing(range=3.0, bearing=-0.2, landmark_id=99),
                                                       RangeBearing(range=1.0, bearing=0.1)], range_std=0.1),
    PoseEstimate(stamp_ns=1, seq=0, x=0.1, y=0.2, theta=0.3, covariance=[1e-300, 0.0, -0.0] + [5e-324] * 6,
                 landmark_count=3, input_seq=InputSeq(odom=4, scan=-1)),
    MapEstimate(stamp_ns=1, seq=0, landmarks=[LandmarkEstimate(id=2, x=1.0, y=2.0, covariance=[1.0, 0.1, 2.0])]),
    FilterStats(stamp_ns=1, seq=0, nis=2.5, dof=4, accepted=2, rejected=1, new_landmarks=0),
    ParticleFilterStats(stamp_ns=1, seq=0, nis=2.5, dof=4, accepted=2, rejected=1, new_landmarks=0, particles=100,
                        ess=37.5, resampled=True, resamples=4),
    StateSnapshot(stamp_ns=1, seq=0, mean=[0.1, 0.2, 0.3], covariance=[1.0] * 9, landmark_ids=[]),
    EndOfStream(stamp_ns=1, seq=0, stream="odom", last_seq=5, last_stamp_ns=100),
    TruthAssociations(stamp_ns=1, seq=0, scan_seq=0, landmark_ids=[3, None]),
    Ack(stamp_ns=0, seq=3, node="estimator", received={"odom": 120, "scan": 40}),
]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_is_bit_exact(msg):
    data = encode(msg)
    back = decode(type(msg), data)
    assert back == msg
    assert encode(back) == data
    assert json.loads(data)["stamp_ns"] == msg.stamp_ns


def test_particle_filter_stats_read_as_filter_stats_and_leave_filter_stats_bytes_unchanged():
    """The fastslam2 estimator's stats extend FilterStats on the same key: any FilterStats reader
    takes them, and the EKF's FilterStats encode exactly as before the extension existed."""
    fields = dict(stamp_ns=1, seq=0, nis=2.5, dof=4, accepted=2, rejected=1, new_landmarks=0)
    ext = ParticleFilterStats(**fields, particles=10, ess=3.5, resampled=False, resamples=1)
    assert decode(FilterStats, encode(ext)) == FilterStats(**fields)
    assert b"ess" not in encode(FilterStats(**fields))


def test_every_message_type_has_an_example():
    assert {type(m).__name__ for m in EXAMPLES} == set(MESSAGE_TYPES)


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"\x00\xffgarbage", "malformed"),
        (b'{"stamp_ns": 1}', "missing required field `seq`"),
        (b'{"stamp_ns": 1, "seq": 0, "v": "fast", "omega": 0, "dt": 0.1}', "Expected `float`, got `str` - at `$.v`"),
        (b'{"stamp_ns": 1, "seq": 0, "v": null, "omega": 0, "dt": 0.1}', "got `null`"),
        (b'{"stamp_ns": 1, "seq": 0, "v": 1e999, "omega": 0, "dt": 0.1}', "out of range"),
        (b'{"stamp_ns": 1, "seq": 0, "v": NaN, "omega": 0, "dt": 0.1}', "malformed"),
        (b'{"stamp_ns": 1, "seq": 0, "v": 1, "omega": 0, "dt": 0}', "> 0.0"),
        (b'{"stamp_ns": -5, "seq": 0, "v": 1, "omega": 0, "dt": 0.1}', ">= 0"),
        (b'[1, 2, 3]', "Expected `object`"),
    ],
)
def test_bad_odometry_is_refused_with_a_clear_reason(payload, reason):
    with pytest.raises(SchemaError, match=None) as exc:
        decode(Odometry, payload)
    assert reason in str(exc.value)


def test_an_older_decoder_reads_a_newer_nodes_message():
    """Schema evolution across hosts: a newer publisher appends fields (top level and nested); this
    version's decoder takes the fields it knows and ignores the rest."""

    class RangeBearingV2(msgspec.Struct):
        range: float
        bearing: float
        landmark_id: int | None = None
        range_std: float | None = None
        bearing_std: float | None = None
        intensity: float = 0.0  # appended in "v2"

    class ScanV2(msgspec.Struct):
        stamp_ns: int
        seq: int
        observations: list[RangeBearingV2]
        range_std: float | None = None
        bearing_std: float | None = None
        sensor_frame: str = "laser"  # appended in "v2"

    newer = msgspec.json.encode(ScanV2(stamp_ns=7, seq=3, observations=[RangeBearingV2(2.0, 0.5, 4, intensity=0.9)],
                                       sensor_frame="front"))
    assert b"sensor_frame" in newer and b"intensity" in newer
    assert decode(RangeBearingScan, newer) == RangeBearingScan(
        stamp_ns=7, seq=3, observations=[RangeBearing(range=2.0, bearing=0.5, landmark_id=4)])


finite = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**63 - 1), st.integers(0, 2**63 - 1), finite, finite, st.floats(-math.pi, math.pi))
def test_any_finite_pose_round_trips_bit_exactly(stamp, seq, x, y, theta):
    msg = Pose2D(stamp_ns=stamp, seq=seq, x=x, y=y, theta=theta)
    data = encode(msg)
    assert decode(Pose2D, data) == msg and encode(decode(Pose2D, data)) == data


@settings(max_examples=200, deadline=None)
@given(st.lists(finite, min_size=9, max_size=9), st.integers(0, 8), st.sampled_from([math.nan, math.inf, -math.inf]))
def test_any_non_finite_number_is_refused_where_it_is(cov, at, bad):
    cov[at] = bad
    est = PoseEstimate(stamp_ns=1, seq=0, x=0.0, y=0.0, theta=0.0, covariance=cov, landmark_count=0,
                       input_seq=InputSeq(odom=0, scan=0))
    with pytest.raises(SchemaError, match=rf"covariance\[{at}\]"):
        encode(est)


def test_non_finite_numbers_are_refused_on_encode():
    with pytest.raises(SchemaError, match=r"non-finite number nan at `\$.x`"):
        encode(Pose2D(stamp_ns=0, seq=0, x=float("nan"), y=0.0, theta=0.0))
    est = PoseEstimate(stamp_ns=1, seq=0, x=0.0, y=0.0, theta=0.0, covariance=[0.0] * 9, landmark_count=0,
                       input_seq=InputSeq(odom=0, scan=0))
    est.covariance[4] = float("inf")
    with pytest.raises(SchemaError, match=r"covariance\[4\]"):
        encode(est)
    scan = RangeBearingScan(stamp_ns=0, seq=0, observations=[RangeBearing(range=1.0, bearing=0.0)])
    scan.observations[0].bearing = float("-inf")
    with pytest.raises(SchemaError, match=r"observations\[0\].bearing"):
        encode(scan)


def test_json_schemas_are_plain_objects_that_validate_examples():
    jsonschema = pytest.importorskip("jsonschema")
    for msg in EXAMPLES:
        schema = json_schema(type(msg).__name__)
        assert schema["type"] == "object" and "$ref" not in schema
        assert {"stamp_ns", "seq"} <= set(schema["required"])
        jsonschema.validate(json.loads(encode(msg)), schema)


def test_keys_and_their_message_types():
    k = Keys("robot_a/run-1")
    assert k.odom == "robot_a/run-1/odom" and k.eos("sim") == "robot_a/run-1/eos/sim"
    assert k.message_type(k.scan) is RangeBearingScan
    assert k.message_type(k.eos("estimator")) is EndOfStream
    assert k.message_type(k.diag("estimator")) is None
    assert k.message_type("other/odom") is None
    for bad in ["", "a/*", "a//b", "x/**", "/lead", "trail/", "sp ace"]:
        with pytest.raises(ValueError):
            Keys(bad)


def test_scenario_errors_name_the_key_and_defaults_load():
    with pytest.raises(ScenarioError, match="unknown field `maxrange` - at `\\$.sensor`"):
        parse_scenario("[sensor]\nmaxrange = 3.0\n")
    with pytest.raises(ScenarioError, match="duration must be > 0"):
        parse_scenario("duration = 0\n")
    with pytest.raises(ScenarioError, match="Expected `float`, got `str`"):
        parse_scenario("duration = 'long'\n")
    scenario, _ = load_scenario(resolve_scenario("default"))
    assert scenario.world.random.count >= 20 and 50 <= scenario.duration <= 90 and scenario.rate_hz == 10


def test_msgspec_float_round_trip_sample():
    # the property the determinism contract relies on: JSON doubles survive exactly
    import numpy as np

    vals = np.random.default_rng(0).standard_normal(2000) * 10.0 ** np.random.default_rng(1).integers(-300, 300, 2000)
    assert msgspec.json.decode(msgspec.json.encode(vals.tolist())) == vals.tolist()


_json = st.recursive(st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=False)
                     | st.text(max_size=8), lambda inner: st.lists(inner, max_size=4)
                     | st.dictionaries(st.text(max_size=12), inner, max_size=6), max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(kind=st.sampled_from(sorted(MESSAGE_TYPES)), body=_json, raw=st.binary(max_size=64),
       fields=st.dictionaries(st.sampled_from(["stamp_ns", "seq", "v", "omega", "dt", "observations", "range",
                                               "bearing", "landmark_id", "covariance", "landmarks", "x", "y"]),
                              _json, max_size=6))
def test_every_decoder_refuses_anything_it_cannot_take_with_a_schema_error(kind, body, raw, fields):
    """Fuzz: arbitrary bytes, arbitrary JSON, and objects with the right field names and wrong
    values either decode to a valid message or raise SchemaError, nothing else."""
    for data in (raw, json.dumps(body).encode(), json.dumps(fields).encode()):
        try:
            msg = decode(MESSAGE_TYPES[kind], data)
        except SchemaError:
            continue
        encode(msg)  # what decodes is a message that encodes again


@settings(max_examples=200, deadline=None)
@given(text=st.text(max_size=200), table=st.dictionaries(
    st.sampled_from(["name", "seed", "duration", "rate_hz", "world", "robot", "sensor", "estimator", "odometry",
                     "typo"]), _json, max_size=5))
def test_the_scenario_loader_refuses_anything_it_cannot_take_with_a_scenario_error(text, table):
    toml_text = "\n".join(f"{k} = {json.dumps(v)}" for k, v in table.items() if v is not None
                          and not isinstance(v, dict | list))
    for candidate in (text, toml_text):
        try:
            parse_scenario(candidate)
        except ScenarioError:
            pass


@pytest.mark.parametrize("text, reason", [
    ("[sensor]\nbearing_std = inf\n", "non-finite number inf at `sensor.bearing_std`"),
    ("[odometry]\nomega_std = nan\n", "non-finite number nan at `odometry.omega_std`"),
    ("[estimator]\ninitial_pose_std = [nan, 0.0, 0.0]\n", "non-finite number nan at `estimator.initial_pose_std[0]`"),
    ("[estimator.limits]\nmax_dt = inf\n", "non-finite number inf at `estimator.limits.max_dt`"),
    ("[sensor]\nrange_std = -0.1\n", "sensor sigmas must be >= estimator.limits.min_std"),
    ("[sensor]\nrange_std = 0.0\n", "sensor sigmas must be >= estimator.limits.min_std"),
    ("[odometry]\nv_std = 1e-12\n", "odometry sigmas must be >= estimator.limits.min_std (1e-09; >= 0 with"),
    ("[odometry]\nv_std = -0.05\ndeclare_noise = false\n", "odometry sigmas must be >= estimator.limits.min_std"),
    ("[estimator]\nrange_std = 0.0\n", "range_std and bearing_std must be >= limits.min_std"),
    ("[estimator]\nbearing_std = 1e-300\n", "must be >= limits.min_std"),
    ("[estimator]\npose_noise_std = [-1.0, 0.0, 0.0]\n", "initial_pose_std and pose_noise_std must be >= 0"),
    ("[sensor]\nfov = -1.0\n", "sensor.fov must be in (0, 2 pi]"),
    ("[estimator]\nfov = 7.0\n", "estimator.fov must be in (0, 2 pi]"),
    ("[sensor]\nclutter_rate = -1.0\n", "clutter_rate >= 0 and outlier_prob in [0, 1]"),
    ("[sensor]\noutlier_prob = 2.0\n", "clutter_rate >= 0 and outlier_prob in [0, 1]"),
    ("[robot]\ncommands = [{ duration = -1.0, v = 1.0, omega = 0.0 }]\n", "durations must be >= 0"),
    ("[world.random]\ncount = 3\narea = [5.0, 0.0, 1.0, 4.0]\n", "xmin < xmax"),
    ("[estimator]\nstall_timeout = 0.0\n", "map_period and stall_timeout must be > 0"),
    ("duration = 1e12\n", "duration must be under 4.612e+09 s (stamps are int64 nanoseconds)"),
    ("rate_hz = 3e9\n", "rate_hz must be at most 1e9"),
    ("seed = -1\n", "seed and estimator.seed must be >= 0"),
    ("[estimator]\ninitial_pose_std = [1e300, 0.1, 0.1]\n", "every sigma (odometry, sensor, estimator) must be at"),
    ("[odometry]\nomega_std = 1e7\n", "every sigma (odometry, sensor, estimator) must be at most 1e+06"),
    ("[estimator]\nseed = -3\n", "seed and estimator.seed must be >= 0"),
    ("[sensor]\nclutter_rate = 1e9\n", "sensor.clutter_rate must be at most estimator.limits.max_observations (10000)"),
    ("[world.random]\ncount = 10000000\narea = [0.0, 0.0, 10.0, 10.0]\n", "world.random.count must be at most 100000"),
    ("[estimator]\nmax_spread_to_range = -1.0\n", "estimator.max_spread_to_range must be >= 0 (0: off)"),
    ("[estimator]\npromote_after = 0\n", "promote_after, delete_after and provisional_lifetime must be >= 1"),
    ("[estimator.limits]\nmin_std = 0.0\n", "min_std in (0, 1)"),
    ("[estimator.limits]\nlandmark_ids = [10, 2]\n", "low <= high"),
    ("[estimator.limits]\nmax_observations = 0\n", "max_message_bytes and max_landmarks must be >= 1"),
])
def test_a_scenario_value_no_node_could_run_with_is_refused_naming_it(text, reason):
    """Refused where the file is read, in words, not as a node's traceback mid-run (a sigma of
    inf, NaN anywhere, a negative noise, a field of view or probability out of range)."""
    with pytest.raises(ScenarioError) as err:
        parse_scenario(text)
    assert reason in str(err.value)


def test_noiseless_sources_are_allowed_when_they_do_not_declare_their_noise():
    text = "[odometry]\nv_std = 0.0\ndeclare_noise = false\n[sensor]\nbearing_std = 0.0\ndeclare_noise = false\n"
    scenario = parse_scenario(text)
    assert scenario.odometry.v_std == 0.0 and scenario.sensor.bearing_std == 0.0


def test_sensor_and_estimator_ranges_are_checked():
    for section in ("sensor", "estimator"):
        with pytest.raises(ScenarioError, match=f"{section} needs 0 <= min_range < max_range"):
            parse_scenario(f"[{section}]\nmin_range = 7.0\nmax_range = 6.0\n")
