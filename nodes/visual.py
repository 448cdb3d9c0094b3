"""Pictures of a run: ``zslam view`` (a Rerun recording) and ``zslam plot`` (a static PNG, from
the same :class:`~nodes.evaluate.Evaluation` as ``zslam eval``). World frame, metres, radians,
time in seconds. Covariance ellipses are 2-sigma outlines of the 2x2 position covariance
(correlated, so rotated)."""

import math
import os
import pathlib

import numpy as np

from nodes.common import Progress
from nodes.mcaplog import read_log
from nodes.runtime import UserError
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
from slamcore.consistency import chi2_bounds


def ellipse(mean, cov2, sigma: float = 2.0, points: int = 36) -> np.ndarray:
    """Closed outline (points+1 x 2) of the sigma-ellipse of a 2x2 covariance."""
    vals, vecs = np.linalg.eigh(np.asarray(cov2, dtype=float))
    t = np.linspace(0.0, 2.0 * math.pi, points + 1)
    circle = np.stack([np.cos(t), np.sin(t)], axis=1)
    return np.asarray(mean, dtype=float) + sigma * (circle * np.sqrt(np.maximum(vals, 0.0))) @ vecs.T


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


def write_rerun(path, rrd: pathlib.Path | None) -> dict[str, int]:
    """Replay a log's messages in stamp order into a Rerun recording; returns rows per entity."""
    contents = read_log(path)
    ns = next((t[: -len("/estimate/pose")] for t in contents.channels if t.endswith("/estimate/pose")), None)
    if ns is None:
        raise UserError(f"{path} has no estimate/pose channel to show")
    rec = open_recording(pathlib.Path(path).stem, rrd)
    logger = RerunLogger(rec, ns)
    progress = Progress("view", len(contents.messages), " messages")
    for i, (topic, _, _, data) in enumerate(sorted(contents.messages, key=lambda m: (m[1], m[2]))):
        logger.on_message(topic, data)
        if i % 2000 == 0:
            progress.update(i)
    progress.close()
    logger.paths()
    rec.flush()
    if rrd is not None:
        rec.disconnect()
    return logger.logged


def run_view(args) -> int:
    if has_display() and not args.rrd:
        write_rerun(args.log, None)
        print("opened the Rerun viewer")
        return 0
    rrd = pathlib.Path(args.rrd or pathlib.Path(args.log).with_suffix(".rrd"))
    write_rerun(args.log, rrd)
    why = "" if args.rrd else " (no display here: open it with `rerun FILE` where there is one)"
    print(f"wrote {rrd}{why}")
    return 0


def run_plot(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.gridspec import GridSpec

    from nodes.evaluate import Evaluation

    ev = Evaluation(args.log)
    name = pathlib.Path(args.log).stem
    fig = plt.figure(figsize=(args.width / args.dpi, args.height / args.dpi), dpi=args.dpi)
    gs = GridSpec(2, 2, width_ratios=[3, 2], figure=fig)
    ax = fig.add_subplot(gs[:, 0])
    ax.plot(ev.truth[:, 1], ev.truth[:, 2], color="tab:green", lw=1.2, label="truth")
    ax.plot(ev.est[:, 0], ev.est[:, 1], color="tab:blue", lw=1.2, label="estimate")
    if len(ev.dr):
        ax.plot(ev.dr[:, 1], ev.dr[:, 2], color="0.6", lw=0.8, ls="--", label="dead reckoning")
    if ev.true_landmarks:
        xy = np.array(list(ev.true_landmarks.values()))
        ax.scatter(xy[:, 0], xy[:, 1], marker="x", color="0.3", s=30, label="true landmarks", zorder=3)
    lms = ev.final_map
    if lms:
        ax.scatter([lm.x for lm in lms], [lm.y for lm in lms], color="tab:red", s=12, label="estimated landmarks",
                   zorder=4)
        for lm in lms:
            ring = ellipse((lm.x, lm.y), [[lm.covariance[0], lm.covariance[1]], [lm.covariance[1], lm.covariance[2]]])
            ax.plot(ring[:, 0], ring[:, 1], color="tab:red", lw=0.6)
    ring = ellipse(ev.est[-1, :2], ev.est_cov[-1, :2, :2])
    ax.plot(ring[:, 0], ring[:, 1], color="tab:blue", lw=1.0)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{name}: map and trajectories (ellipses 2 sigma)")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    t = (ev.est_t - ev.est_t[0]) / 1e9
    ax_e = fig.add_subplot(gs[0, 1])
    ax_n = fig.add_subplot(gs[1, 1], sharex=ax_e)
    ax_e.plot(t, ev.position_errors(), color="tab:blue", lw=0.8)
    ax_n.semilogy(t, np.maximum(ev.nees(), 1e-6), color="tab:purple", lw=0.6, label="NEES")
    lo, hi = chi2_bounds(3, 1)
    ax_n.axhspan(lo, hi, color="tab:green", alpha=0.15, label="95% bounds (3 dof)")
    ax_n.set_ylim(bottom=1e-2)
    ax_n.legend(loc="upper right", fontsize=8)
    ax_e.set_ylabel("position error [m]")
    ax_e.grid(alpha=0.3)
    ax_n.set_ylabel("pose NEES")
    ax_n.set_xlabel("time [s]")
    ax_n.grid(alpha=0.3)
    fig.tight_layout()
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=args.dpi)
    plt.close(fig)
    print(f"wrote {out} ({args.width}x{args.height})")
    return 0
