"""Extra MCAP channels in Foxglove's well-known JSON schemas, so a log opens in Foxglove's 3D
panel with no conversion: the estimated and true trajectories as ``foxglove.PosesInFrame`` and the
map (estimated landmarks with 2-sigma ellipses, true landmarks) as ``foxglove.SceneUpdate``.
Frame ``world``; z = 0; written at each map estimate and at the end.
"""

import json
import math

import msgspec

from schemas import Keys, LandmarkLayout, MapEstimate, Pose2D, PoseEstimate, SchemaError, decode
from slamcore.consistency import covariance_ellipse as ellipse

_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
         "required": ["sec", "nsec"]}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}, "required": list("xyz")}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}, "required": list("xyzw")}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT},
         "required": ["position", "orientation"]}
_COLOR = {"type": "object", "properties": {k: {"type": "number", "minimum": 0, "maximum": 1} for k in "rgba"},
          "required": list("rgba")}

POSES_IN_FRAME = {
    "title": "foxglove.PosesInFrame",
    "description": "An array of timestamped poses for an object or reference frame in 3D space",
    "type": "object",
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "poses": {"type": "array", "items": _POSE}},
    "required": ["timestamp", "frame_id", "poses"],
}
_SPHERE = {"type": "object", "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR},
           "required": ["pose", "size", "color"]}
_LINE = {"type": "object", "properties": {
    "type": {"type": "integer", "enum": [0, 1, 2], "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
    "pose": _POSE, "thickness": {"type": "number", "minimum": 0}, "scale_invariant": {"type": "boolean"},
    "points": {"type": "array", "items": _VEC3}, "color": _COLOR, "colors": {"type": "array", "items": _COLOR},
    "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}}},
    "required": ["type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"]}
SCENE_UPDATE = {
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": _TIME, "frame_locked": {"type": "boolean"},
            "metadata": {"type": "array", "items": {"type": "object"}},
            "arrows": {"type": "array"}, "cubes": {"type": "array"}, "spheres": {"type": "array", "items": _SPHERE},
            "cylinders": {"type": "array"}, "lines": {"type": "array", "items": _LINE},
            "triangles": {"type": "array"}, "texts": {"type": "array"}, "models": {"type": "array"}},
            "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows", "cubes",
                         "spheres", "cylinders", "lines", "triangles", "texts", "models"]}},
    },
    "required": ["deletions", "entities"],
}
SCHEMAS = {"foxglove.PosesInFrame": POSES_IN_FRAME, "foxglove.SceneUpdate": SCENE_UPDATE}

_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _time(stamp_ns: int) -> dict:
    return {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}


def _pose(x: float, y: float, theta: float) -> dict:
    return {"position": {"x": x, "y": y, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2), "w": math.cos(theta / 2)}}


def _color(r, g, b, a=1.0) -> dict:
    return {"r": r, "g": g, "b": b, "a": a}


def _entity(stamp_ns: int, ident: str, spheres=(), lines=()) -> dict:
    return {"timestamp": _time(stamp_ns), "frame_id": "world", "id": ident,
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [], "arrows": [], "cubes": [],
            "spheres": list(spheres), "cylinders": [], "lines": list(lines), "triangles": [], "texts": [],
            "models": []}


class _Trail:
    """A trajectory kept at a uniform stride in at most 2 x ``limit`` poses, plus the latest:
    when full it keeps every other pose and doubles the stride, so a recorder's memory stays
    bounded however long the run, and the trajectory stays evenly sampled."""

    def __init__(self, limit: int):
        self.limit = limit
        self.kept: list[dict] = []
        self.stride = 1
        self.count = 0
        self.latest: dict | None = None

    def __len__(self) -> int:
        return len(self.kept)

    def add(self, pose: dict) -> None:
        if self.count % self.stride == 0:
            self.kept.append(pose)
            if len(self.kept) > 2 * self.limit:
                self.kept = self.kept[::2]
                self.stride *= 2
        self.count += 1
        self.latest = pose

    def poses(self) -> list[dict]:
        """The kept poses, oldest first, ending with the latest."""
        if self.latest is None:
            return []
        return self.kept if self.kept[-1] is self.latest else [*self.kept, self.latest]


class FoxgloveChannels:
    """Turns the zslam messages a recorder sees into Foxglove messages (topic, schema, stamp, bytes)."""

    def __init__(self, keys: Keys, max_poses: int = 2000):
        self.keys = keys
        self.topic_estimate = f"{keys.ns}/foxglove/trajectory_estimate"
        self.topic_truth = f"{keys.ns}/foxglove/trajectory_truth"
        self.topic_map = f"{keys.ns}/foxglove/map"
        self.max_poses = max_poses
        self.estimate = _Trail(max_poses)  # poses in Foxglove's form, converted once on arrival
        self.truth = _Trail(max_poses)
        self.true_landmarks: list[tuple[int, float, float]] = []
        self.seq = 0

    def on_message(self, key: str, data: bytes) -> list[tuple[str, str, int, bytes, bytes]]:
        """Foxglove messages due after this zslam message: (topic, schema name, stamp, data, schema)."""
        try:
            if key == self.keys.estimate_pose:
                e = decode(PoseEstimate, data)
                self.estimate.add(_pose(e.x, e.y, e.theta))
            elif key == self.keys.truth_pose:
                p = decode(Pose2D, data)
                self.truth.add(_pose(p.x, p.y, p.theta))
            elif key == self.keys.truth_landmarks:
                self.true_landmarks = [(lm.id, lm.x, lm.y) for lm in decode(LandmarkLayout, data).landmarks]
            elif key == self.keys.estimate_map:
                return self._snapshot(decode(MapEstimate, data))
        except SchemaError:
            pass
        return []

    def _poses(self, poses: list[dict]) -> list[dict]:
        """At most about ``max_poses`` of them, evenly spaced, the last one included."""
        step = -(-len(poses) // self.max_poses)
        return poses[len(poses) - 1 :: -step][::-1]

    def _snapshot(self, m: MapEstimate) -> list[tuple[str, str, int, bytes, bytes]]:
        stamp = m.stamp_ns
        out = []
        for topic, trail in ((self.topic_estimate, self.estimate), (self.topic_truth, self.truth)):
            poses = trail.poses()
            if poses:
                msg = {"timestamp": _time(stamp), "frame_id": "world", "poses": self._poses(poses)}
                out.append((topic, "foxglove.PosesInFrame", stamp, msgspec.json.encode(msg),
                            schema_bytes("foxglove.PosesInFrame")))
        spheres = [{"pose": _pose(lm.x, lm.y, 0.0), "size": {"x": 0.15, "y": 0.15, "z": 0.15},
                    "color": _color(0.86, 0.16, 0.16)} for lm in m.landmarks]
        lines = [{"type": 0, "pose": _IDENTITY, "thickness": 0.02, "scale_invariant": False,
                  "points": [{"x": float(x), "y": float(y), "z": 0.0} for x, y in
                             ellipse((lm.x, lm.y), [[lm.covariance[0], lm.covariance[1]],
                                                    [lm.covariance[1], lm.covariance[2]]]).tolist()],
                  "color": _color(0.86, 0.16, 0.16), "colors": [], "indices": []} for lm in m.landmarks]
        entities = [_entity(stamp, "estimated_landmarks", spheres, lines)]
        if self.true_landmarks:
            entities.append(_entity(stamp, "true_landmarks", [
                {"pose": _pose(x, y, 0.0), "size": {"x": 0.1, "y": 0.1, "z": 0.3}, "color": _color(0.3, 0.3, 0.3)}
                for _, x, y in self.true_landmarks]))
        out.append((self.topic_map, "foxglove.SceneUpdate", stamp,
                    msgspec.json.encode({"deletions": [], "entities": entities}), schema_bytes("foxglove.SceneUpdate")))
        self.seq += 1
        return out


def schema_bytes(name: str) -> bytes:
    return json.dumps(SCHEMAS[name]).encode()
