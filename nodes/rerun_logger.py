"""Rerun recordings of a run, message by message: what the viewer node streams live and what
``zslam view`` writes from a log. World frame, metres, radians, time in seconds. Covariance
ellipses are 2-sigma outlines of the 2x2 position covariance (correlated, so rotated)."""

import math
import os
import pathlib

import numpy as np

from schemas import (
    FilterStats,
    LandmarkLayout,
    MapEstimate,
    Pose2D,
    PoseEstimate,
    RangeBearingScan,
    SchemaError,
    decode,
)
from slamcore.angles import wrap_angles
from slamcore.consistency import covariance_ellipse as ellipse


def _decimate(points: np.ndarray, max_points: int = 2000) -> np.ndarray:
    step = max(1, len(points) // max_points)
    return points[::step] if step > 1 else points


def blueprint():
    import rerun.blueprint as rrb

    return rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial2DView(origin="world", name="map"),
        rrb.Vertical(rrb.TimeSeriesView(origin="plots/nis", name="NIS / dof"),
                     rrb.TimeSeriesView(origin="plots/nees", name="pose NEES"),
                     rrb.TimeSeriesView(origin="plots/position_error", name="position error [m]"),
                     rrb.TimeSeriesView(origin="plots/landmarks", name="landmarks")),
        column_shares=[3, 2]))


class RerunLogger:
    """Logs zslam messages to a Rerun recording as they come (from a log or live from Zenoh),
    on the ``sim_time`` timeline: trajectories, landmarks with 2-sigma ellipses, the robot and
    its ellipse, the observations of each scan as rays, and NIS, NEES, error, landmark count."""

    def __init__(self, rec, ns: str, path_period_s: float = 1.0, pose_rate_hz: float = 10.0):
        """The robot, its ellipse and the plots are logged at most ``pose_rate_hz`` (sim time),
        so a 67 Hz odometry log stays light; every scan's rays and every map are logged."""
        import rerun as rr

        self.rr, self.rec, self.ns = rr, rec, ns
        self._pose_period_ns = int(1e9 / pose_rate_hz)
        self._next_pose_ns: int | None = None
        self.t0: int | None = None
        self.est_xy: list[tuple[float, float]] = []
        self.truth_xy: list[tuple[float, float]] = []
        self.truth: dict[int, tuple[float, float, float]] = {}
        self.last_truth: tuple[float, float, float] | None = None
        self.scans: dict[int, RangeBearingScan] = {}
        self.path_period_s = path_period_s
        self._next_path = -math.inf
        self.logged: dict[str, int] = {}
        rec.send_blueprint(blueprint())

    def _log(self, entity: str, archetype, static: bool = False) -> None:
        self.rec.log(entity, archetype, static=static)
        self.logged[entity] = self.logged.get(entity, 0) + 1

    def _time(self, stamp_ns: int) -> None:
        if self.t0 is None:
            self.t0 = stamp_ns
        self.rec.set_time("sim_time", duration=(stamp_ns - self.t0) / 1e9)

    def on_message(self, topic: str, data: bytes) -> None:
        if not topic.startswith(self.ns + "/"):
            return
        key = topic[len(self.ns) + 1:]
        try:
            handler = {"truth/pose": self._truth_pose, "truth/landmarks": self._truth_landmarks,
                       "estimate/pose": self._estimate, "estimate/map": self._map, "scan": self._scan,
                       "estimate/stats": self._stats}.get(key)
            if handler is not None:
                handler(data)
        except SchemaError:
            pass

    def _truth_pose(self, data: bytes) -> None:
        p = decode(Pose2D, data)
        self.truth[p.stamp_ns] = self.last_truth = (p.x, p.y, p.theta)
        self.truth_xy.append((p.x, p.y))
        if len(self.truth) > 10_000:  # keep memory bounded on long runs
            for k in sorted(self.truth)[:5_000]:
                del self.truth[k]

    def _truth_landmarks(self, data: bytes) -> None:
        lms = decode(LandmarkLayout, data).landmarks
        self._log("world/truth/landmarks", self.rr.Points2D([(lm.x, lm.y) for lm in lms],
                                                            labels=[str(lm.id) for lm in lms],
                                                            colors=[80, 80, 80], radii=0.08), static=True)

    def _scan(self, data: bytes) -> None:
        scan = decode(RangeBearingScan, data)
        self.scans[scan.seq] = scan

    def _stats(self, data: bytes) -> None:
        st = decode(FilterStats, data)
        if st.dof:
            self._time(st.stamp_ns)
            self._log("plots/nis", self.rr.Scalars(st.nis / st.dof))

    def _estimate(self, data: bytes) -> None:
        rr = self.rr
        e = decode(PoseEstimate, data)
        self._time(e.stamp_ns)
        self.est_xy.append((e.x, e.y))
        scan = self.scans.pop(e.input_seq.scan, None)
        if scan is not None and scan.stamp_ns == e.stamp_ns:
            rays = [[(e.x, e.y), (e.x + o.range * math.cos(e.theta + o.bearing),
                                  e.y + o.range * math.sin(e.theta + o.bearing))] for o in scan.observations]
            self._log("world/estimate/observations", rr.LineStrips2D(rays, colors=[250, 160, 30], radii=0.01))
        for seq in [s for s in self.scans if s < e.input_seq.scan]:
            del self.scans[seq]
        t = (e.stamp_ns - self.t0) / 1e9
        if t >= self._next_path:
            self._next_path = t + self.path_period_s
            self.paths()
        if self._next_pose_ns is not None and e.stamp_ns < self._next_pose_ns:
            return
        self._next_pose_ns = e.stamp_ns + self._pose_period_ns
        cov = np.array(e.covariance).reshape(3, 3)
        self._log("world/estimate/robot", rr.Points2D([(e.x, e.y)], colors=[30, 110, 250], radii=0.12))
        self._log("world/estimate/robot_ellipse", rr.LineStrips2D([ellipse((e.x, e.y), cov[:2, :2])],
                                                                  colors=[30, 110, 250]))
        self._log("plots/landmarks", rr.Scalars(e.landmark_count))
        tr = self.truth.get(e.stamp_ns, self.last_truth)
        if tr is not None:
            err = np.array([e.x - tr[0], e.y - tr[1], float(wrap_angles(e.theta - tr[2]))])
            self._log("plots/position_error", rr.Scalars(float(np.hypot(err[0], err[1]))))
            self._log("plots/nees", rr.Scalars(float(err @ np.linalg.solve(cov, err))))
            self._log("world/truth/robot", rr.Points2D([tr[:2]], colors=[40, 180, 60], radii=0.12))

    def paths(self) -> None:
        """The trajectories so far (logged once per path period and at the end)."""
        rr = self.rr
        if self.est_xy:
            self._log("world/estimate/trajectory", rr.LineStrips2D([_decimate(np.array(self.est_xy))],
                                                                   colors=[30, 110, 250], radii=0.02))
        if len(self.truth_xy) > 1:
            self._log("world/truth/trajectory", rr.LineStrips2D([_decimate(np.array(self.truth_xy))],
                                                                colors=[40, 180, 60], radii=0.02))

    def _map(self, data: bytes) -> None:
        m = decode(MapEstimate, data)
        self._time(m.stamp_ns)
        if not m.landmarks:
            return
        rr = self.rr
        lms = m.landmarks
        self._log("world/estimate/landmarks", rr.Points2D([(lm.x, lm.y) for lm in lms],
                                                          labels=[str(lm.id) for lm in lms],
                                                          colors=[220, 40, 40], radii=0.06))
        self._log("world/estimate/landmark_ellipses", rr.LineStrips2D(
            [ellipse((lm.x, lm.y), [[lm.covariance[0], lm.covariance[1]], [lm.covariance[1], lm.covariance[2]]])
             for lm in lms], colors=[220, 40, 40], radii=0.01))


def open_recording(recording_id: str, rrd: pathlib.Path | None):
    """A Rerun recording that spawns the viewer (rrd None) or saves to ``rrd``."""
    import rerun as rr

    rec = rr.RecordingStream("zslam", recording_id=recording_id)
    if rrd is None:
        rec.spawn()
    else:
        rec.save(str(rrd))
    return rec


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
