"""Key expressions of DESIGN.md section 3, all under one namespace ``{ns}``."""

import re

from schemas import messages as m

_NS_RE = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")

# key suffix -> message type of that key (prefix matches end with '/')
_SUFFIX_TYPES = {
    "truth/pose": m.Pose2D,
    "truth/landmarks": m.LandmarkLayout,
    "truth/associations": m.TruthAssociations,
    "odom": m.Odometry,
    "scan": m.RangeBearingScan,
    "estimate/pose": m.PoseEstimate,
    "estimate/map": m.MapEstimate,
    "estimate/stats": m.FilterStats,
    "estimate/state": m.StateSnapshot,
}


def validate_namespace(ns: str) -> str:
    """Return ``ns`` if it is a usable namespace (no wildcards, no empty chunks), else raise."""
    if not _NS_RE.match(ns):
        raise ValueError(f"invalid namespace {ns!r}: use letters, digits, '_', '-' and '/' between chunks")
    return ns


class Keys:
    """The key expressions of one pipeline namespace."""

    def __init__(self, ns: str = "zslam"):
        self.ns = validate_namespace(ns)
        p = self.ns + "/"
        self.truth_pose = p + "truth/pose"
        self.truth_landmarks = p + "truth/landmarks"
        self.truth_associations = p + "truth/associations"
        self.odom = p + "odom"
        self.scan = p + "scan"
        self.estimate_pose = p + "estimate/pose"
        self.estimate_map = p + "estimate/map"
        self.estimate_stats = p + "estimate/stats"
        self.estimate_state = p + "estimate/state"
        self.recorder_inputs = p + "recorder/inputs"  # queryable: the inputs recorded so far
        self.all = p + "**"
        self.estimates = p + "estimate/**"

    def diag(self, node: str) -> str:
        return f"{self.ns}/diag/{node}"

    def eos(self, node: str) -> str:
        return f"{self.ns}/eos/{node}"

    def ack(self, node: str) -> str:
        return f"{self.ns}/ack/{node}"

    def alive(self, node: str) -> str:
        return f"{self.ns}/alive/{node}"

    def suffix(self, key: str) -> str | None:
        """The part of ``key`` after the namespace, or None if it is not in this namespace."""
        p = self.ns + "/"
        return key[len(p) :] if key.startswith(p) else None

    def message_type(self, key: str):
        """The message type carried on ``key``, or None (diagnostics and unknown keys)."""
        suffix = self.suffix(key)
        if suffix is None:
            return None
        if suffix.startswith("eos/"):
            return m.EndOfStream
        if suffix.startswith("ack/"):
            return m.Ack
        return _SUFFIX_TYPES.get(suffix)
