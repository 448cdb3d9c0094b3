"""The messages of DESIGN.md section 4 (SI units, radians wrapped to (-pi, pi], stamps in ns).

Every message has ``stamp_ns`` (logical time, never receive time) and ``seq`` (per-publisher
counter from 0). Decoding checks types and ranges but ignores unknown fields (a newer publisher's
appended fields), and every float must be finite:
msgspec's JSON decoder already refuses NaN tokens and out-of-range numbers, and ``encode``
refuses a message holding NaN or infinity (which JSON would carry as null).
Schema changes are append-only: new fields get defaults.
"""

from typing import Annotated

import msgspec

NonNegInt = Annotated[int, msgspec.Meta(ge=0)]
NonNegFloat = Annotated[float, msgspec.Meta(ge=0.0)]
PosFloat = Annotated[float, msgspec.Meta(gt=0.0)]
Cov3x3 = Annotated[list[float], msgspec.Meta(min_length=9, max_length=9)]
Cov2x2Upper = Annotated[list[float], msgspec.Meta(min_length=3, max_length=3)]
MAX_TIME_S = 2**62 / 1e9  # ~146 years: what an int64 nanosecond stamp holds with room to spare


class Message(msgspec.Struct):
    """Base of all wire messages. Decoding ignores fields it does not know, so an older node
    reads a newer node's messages (schema changes are append-only, new fields with defaults)."""


class Part(msgspec.Struct):
    """Base of nested records (checked by their message)."""


class Header(msgspec.Struct):
    """The two fields every message has; decoding it ignores the rest (used by the recorder)."""

    stamp_ns: int
    seq: int


class Pose2D(Message):
    stamp_ns: NonNegInt
    seq: NonNegInt
    x: float
    y: float
    theta: float


class LandmarkPoint(Part):
    id: int
    x: float
    y: float


class LandmarkLayout(Message):
    stamp_ns: NonNegInt
    seq: NonNegInt
    landmarks: list[LandmarkPoint]


class Odometry(Message):
    """Control (v [m/s], omega [rad/s]) applied over (stamp - dt, stamp]; optional 1-sigma noise."""

    stamp_ns: NonNegInt
    seq: NonNegInt
    v: float
    omega: float
    dt: PosFloat
    v_std: NonNegFloat | None = None
    omega_std: NonNegFloat | None = None


class RangeBearing(Part):
    """One observation: range [m], bearing [rad] from the heading, landmark id or null if unknown;
    optional 1-sigma noise of this observation (null: the scan's, or the estimator's)."""

    range: PosFloat
    bearing: float
    landmark_id: int | None = None
    range_std: PosFloat | None = None
    bearing_std: PosFloat | None = None


class RangeBearingScan(Message):
    stamp_ns: NonNegInt
    seq: NonNegInt
    observations: list[RangeBearing]
    range_std: PosFloat | None = None
    bearing_std: PosFloat | None = None


class InputSeq(Part):
    """Last input consumed of each stream (-1: none yet)."""

    odom: int
    scan: int


class PoseEstimate(Message):
    stamp_ns: NonNegInt
    seq: NonNegInt
    x: float
    y: float
    theta: float
    covariance: Cov3x3
    landmark_count: NonNegInt
    input_seq: InputSeq


class LandmarkEstimate(Part):
    id: int
    x: float
    y: float
    covariance: Cov2x2Upper  # [cxx, cxy, cyy]


class MapEstimate(Message):
    stamp_ns: NonNegInt
    seq: NonNegInt
    landmarks: list[LandmarkEstimate]


class FilterStats(Message):
    """Per scan update. ``late`` counts inputs consumed after their stream was declared stalled;
    ``ignored`` observations matched nothing but were too close to a landmark to found one."""

    stamp_ns: NonNegInt
    seq: NonNegInt
    nis: NonNegFloat
    dof: NonNegInt
    accepted: NonNegInt
    rejected: NonNegInt
    new_landmarks: NonNegInt
    late: NonNegInt = 0
    stalled: list[str] = []
    ignored: NonNegInt = 0
    associations: list[int | None] = []  # landmark id given to each observation of the scan, or null


class ParticleFilterStats(FilterStats):
    """FilterStats of the particle filter (fastslam2), with its particle count, the effective
    sample size after this scan's weighting, whether it resampled and how often so far. Any
    FilterStats decoder reads it (the fields are appended)."""

    particles: NonNegInt = 0
    ess: NonNegFloat = 0.0
    resampled: bool = False
    resamples: NonNegInt = 0


class StateSnapshot(Message):
    stamp_ns: NonNegInt
    seq: NonNegInt
    mean: list[float]
    covariance: list[float]
    landmark_ids: list[int]


class EndOfStream(Message):
    """Last message of a stream: the seq and stamp of the stream's last message (-1: none)."""

    stamp_ns: NonNegInt
    seq: NonNegInt
    stream: str
    last_seq: int
    last_stamp_ns: int


class TruthAssociations(Message):
    """True landmark id (null for clutter) of each observation of the scan with ``scan_seq``."""

    stamp_ns: NonNegInt
    seq: NonNegInt
    scan_seq: NonNegInt
    landmark_ids: list[int | None]


class Ack(Message):
    """Flow control (``{ns}/ack/{node}``): how many messages ``node`` has taken off each key it
    consumes, by key suffix (e.g. ``{"odom": 120, "scan": 40}``). A source stays at most a window
    ahead of every consumer's count. Timing-dependent: never recorded or compared."""

    stamp_ns: NonNegInt
    seq: NonNegInt
    node: str
    received: dict[str, NonNegInt]


MESSAGE_TYPES: dict[str, type[Message]] = {
    t.__name__: t
    for t in (
        Pose2D,
        LandmarkLayout,
        Odometry,
        RangeBearingScan,
        PoseEstimate,
        MapEstimate,
        FilterStats,
        ParticleFilterStats,
        StateSnapshot,
        EndOfStream,
        TruthAssociations,
        Ack,
    )
}
