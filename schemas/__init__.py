"""Wire and log schemas of zslam: msgspec Structs, their JSON codec and JSON Schemas, the keys."""

from schemas.codec import SchemaError, decode, encode, json_schema
from schemas.keys import Keys, validate_namespace
from schemas.messages import (
    MESSAGE_TYPES,
    Ack,
    EndOfStream,
    FilterStats,
    Header,
    InputSeq,
    LandmarkEstimate,
    LandmarkLayout,
    LandmarkPoint,
    MapEstimate,
    Odometry,
    Pose2D,
    PoseEstimate,
    RangeBearing,
    RangeBearingScan,
    StateSnapshot,
    TruthAssociations,
)

__all__ = [
    "MESSAGE_TYPES",
    "Ack",
    "EndOfStream",
    "FilterStats",
    "Header",
    "InputSeq",
    "Keys",
    "LandmarkEstimate",
    "LandmarkLayout",
    "LandmarkPoint",
    "MapEstimate",
    "Odometry",
    "Pose2D",
    "PoseEstimate",
    "RangeBearing",
    "RangeBearingScan",
    "SchemaError",
    "StateSnapshot",
    "TruthAssociations",
    "decode",
    "encode",
    "json_schema",
    "validate_namespace",
]
