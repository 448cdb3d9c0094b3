"""Finding a lost robot again in its map (known association).

A robot whose heading slips (a wheel that skids, a turn faster than the odometry's calibration
knows) is lost: its sightings disagree with the map, so the gate rejects them. The map is still
right, so the remedy is to find the robot in it again, not to re-map the landmarks from the lost
pose (which rebuilds the map in the lost pose's frame). Most scans see one landmark, too few to
fix a pose, so :class:`Relocaliser` keeps the sightings of the last scans and the odometry
between them: each scan's pose follows from the current one through the composed odometry, and
all their sightings together fix the current pose with the map held as it is. The uncertainty
of the odometry and of the landmarks is added to each sighting's. A heading grid seeds
Gauss-Newton, so a slip of any size is found.

World frame, SI units, radians; pure and deterministic.
"""

import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from slamcore.angles import wrap_angle, wrap_angles
from slamcore.blas import one_blas_thread
from slamcore.consistency import chi2_quantile, nees, pose_error
from slamcore.ekf import EkfSlam, FilterConfig, Observation, UpdateResult
from slamcore.mapping import RejectionStreaks
from slamcore.models import compose_odometry, compose_poses, invert_pose, range_bearing_entries


@dataclass(frozen=True)
class Fix:
    """The current pose as the window's sightings fix it against the map."""

    pose: np.ndarray  # (3,)
    cov: np.ndarray  # (3, 3)
    chi2: float  # of the window's sightings at this pose
    dof: int  # 2 per sighting, less the 3 of the pose
    landmarks: int  # distinct landmarks sighted in the window
    suspect_since: int = 0  # landmarks mapped from this scan number on may have been mapped from the lost pose


@dataclass(frozen=True)
class Verdict:
    """What the window says about landmarks the gate keeps rejecting: ``"remap"`` (the pose agrees
    with the other landmarks, so these are misplaced), ``"relocalise"`` (the robot is lost and
    ``fix`` is where it is) or ``"wait"`` (lost, and the window cannot fix the pose yet)."""

    action: str
    fix: Fix | None = None


class _Window:
    """The window's sightings of mapped landmarks, stacked: each one's scan pose in the frame of
    the pose now (``d``, one per scan) with the joint covariance of those relative poses (nested
    odometry: correlated), and the landmarks with their joint covariance in the filter."""

    def __init__(self, sightings, scan_of, d, d_cov, ekf: EkfSlam):
        self.ids = np.array([s[2] for s in sightings])
        self.z = np.array([(s[0], s[1]) for s in sightings])
        self.r_var = np.array([(s[3], s[4]) for s in sightings]).ravel()
        self.scan_of = np.asarray(scan_of)
        self.d = d[self.scan_of]
        self.d_joint = d_cov
        marks = sorted(set(self.ids.tolist()))
        self.mark_of = np.array([marks.index(i) for i in self.ids.tolist()])
        means, self.m_joint = ekf.landmarks_joint(marks)
        self.m = means[self.mark_of]

    def marginals(self) -> tuple[np.ndarray, np.ndarray]:
        """Each sighting's relative-pose (k, 3, 3) and landmark (k, 2, 2) covariance."""
        s, m = 3 * self.scan_of, 2 * self.mark_of
        d = np.array([self.d_joint[i:i + 3, i:i + 3] for i in s.tolist()])
        return d, np.array([self.m_joint[i:i + 2, i:i + 2] for i in m.tolist()])

    def residuals(self, x, pose_cov=None):
        """Stacked innovations (2k,), their joint covariance (2k, 2k) and Jacobian to ``x`` (2k, 3)."""
        poses, ja, jb = compose_poses(x, self.d)  # each sighting's scan pose
        dx, dy = self.m[:, 0] - poses[:, 0], self.m[:, 1] - poses[:, 1]
        r, j00, j01, j10, j11 = range_bearing_entries(dx, dy)
        k = len(r)
        nu = np.stack([self.z[:, 0] - r, wrap_angles(self.z[:, 1] - (np.arctan2(dy, dx) - poses[:, 2]))], 1).ravel()
        hm = np.empty((k, 2, 2))  # to the landmark; to the scan pose's position it is -hm
        hm[:, 0, 0], hm[:, 0, 1], hm[:, 1, 0], hm[:, 1, 1] = j00, j01, j10, j11
        hp = np.zeros((k, 2, 3))
        hp[:, :, :2] = -hm
        hp[:, 1, 2] = -1.0
        jx = (hp @ ja).reshape(2 * k, 3)
        rows = np.arange(2 * k)
        hd = np.zeros((2 * k, self.d_joint.shape[0]))
        cols = 3 * np.repeat(self.scan_of, 2)[:, None] + np.arange(3)
        hd[rows[:, None], cols] = (hp @ jb).reshape(2 * k, 3)
        hl = np.zeros((2 * k, self.m_joint.shape[0]))
        cols = 2 * np.repeat(self.mark_of, 2)[:, None] + np.arange(2)
        hl[rows[:, None], cols] = hm.reshape(2 * k, 2)
        cov = hd @ self.d_joint @ hd.T + hl @ self.m_joint @ hl.T
        cov[rows, rows] += self.r_var
        if pose_cov is not None:
            cov += jx @ pose_cov @ jx.T
        return nu, cov, jx


def _chi2(nu, cov, keep=None) -> float:
    """``nu^T cov^-1 nu``, of the sightings ``keep`` (a mask) if given."""
    if keep is not None:
        rows = np.repeat(keep, 2)
        nu, cov = nu[rows], cov[np.ix_(rows, rows)]
    return nees(nu, cov)


class Relocaliser:
    """The last ``window`` scans' sightings and the odometry between them, and what they say
    when a landmark's sightings keep being rejected (:meth:`assess`).

    A pose is accepted only if the sightings it is fixed from pass a chi-square test at it
    (``gate_prob``, 2 dof per sighting less 3), the window's do not at the filter's own estimate,
    no second pose apart from it passes too, and they are of at least ``min_landmarks`` distinct
    landmarks: from two, the fix leans on the shape of the odometry between the scans, which is
    what is wrong when a robot is lost (on MRCLAM dataset 9 most two-landmark fixes were tens of
    degrees off; those from three or more were within a few)."""

    def __init__(self, window: int, v_std: float, omega_std: float, gate_prob: float = 0.999, pose_noise_std=None,
                 headings: int = 72, min_landmarks: int = 3, max_steps: int = 5_000):
        if window < 2:
            raise ValueError("window must be at least 2 scans")
        self.window = window
        self.gate_prob = gate_prob
        self.pose_noise_std = pose_noise_std
        self.headings = headings
        self.min_landmarks = min_landmarks
        self.v_std, self.omega_std = v_std, omega_std
        self._scans: deque = deque()  # (controls since the scan before, sightings, landmarks mapped, scan number)
        self._pending: deque = deque(maxlen=max_steps)  # controls since the last scan kept
        self._waited = 0  # scans assessed "wait" since the last verdict of another kind
        self.scans_seen = 0  # scans given to :meth:`scan`, each kept one numbered by it

    @property
    def odometry_sink(self):
        """Takes each odometry step the filter predicted with, as a tuple (v, omega, dt, v_std,
        omega_std), the stds None for the defaults given: one C-level append per step."""
        return self._pending.append

    def scan(self, observations: list[Observation], r_var: float, b_var: float, mapped=()) -> None:
        """One scan's sightings (after the filter's update with them) and the landmarks it mapped."""
        self.scans_seen += 1
        if len(self._pending) == self._pending.maxlen:  # so long blind that older steps were
            self._scans.clear()  # dropped: the scans kept can no longer be related to now
        sightings = [(o.range, o.bearing, o.landmark_id, *o.variances(r_var, b_var)) for o in observations]
        if not sightings:
            return
        self._scans.append((list(self._pending), sightings, list(mapped), self.scans_seen))
        self._pending.clear()
        if len(self._scans) > self.window:
            self._scans.popleft()

    def clear(self) -> None:
        """Forget the window (after a fix: its sightings were taken from the pose that was lost)."""
        self._scans.clear()
        self._pending.clear()
        self._waited = 0

    def _relative_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Each kept scan's pose in the frame of the pose now (s, 3), and their joint covariance
        (3s, 3s): the motion from scan i to now is the segment to scan i+1 composed with the
        motion from there, so each one's error is a linear map of the segments' independent
        errors."""
        def composed(controls):
            if not controls:
                return np.zeros(3), np.zeros((3, 3))
            v, w, dt, sv, sw = zip(*controls)
            sv = [self.v_std if s is None else s for s in sv]
            sw = [self.omega_std if s is None else s for s in sw]
            return compose_odometry(*map(np.array, (v, w, dt, sv, sw)), self.pose_noise_std)

        scans = list(self._scans)
        n = len(scans)
        ahead, seg_cov = composed(self._pending)  # motion from the last scan to now, in its frame
        noise = np.zeros((3 * n, 3 * n))  # segment covariances: pending last, then the one into scan i
        noise[-3:, -3:] = seg_cov
        gain = np.zeros((3, 3 * n))  # the error of ``ahead`` in terms of the segments' errors
        gain[:, -3:] = np.eye(3)
        d, maps = np.zeros((n, 3)), np.zeros((3 * n, 3 * n))
        for i in range(n - 1, -1, -1):
            d[i], jinv = invert_pose(ahead)
            maps[3 * i:3 * i + 3] = jinv @ gain
            if i:
                seg, seg_cov = composed(scans[i][0])
                ahead, ja, jb = compose_poses(seg, ahead)
                gain = jb @ gain
                gain[:, 3 * i - 3:3 * i] = ja
                noise[3 * i - 3:3 * i, 3 * i - 3:3 * i] = seg_cov
        return d, maps @ noise @ maps.T

    def _window(self, ekf: EkfSlam, scans: int, relative, leave_out=frozenset(), only=None) -> _Window | None:
        """The last ``scans`` kept scans' sightings of mapped landmarks not in ``leave_out`` (and
        in ``only``, if given; ``relative``: the scans' :meth:`_relative_poses`)."""
        d, d_cov = relative
        start = max(0, len(self._scans) - scans)
        flat, scan_of = [], []
        for i, (_, sightings, _, _) in enumerate(self._scans):
            if i >= start:
                for s in sightings:
                    if ekf.has_landmark(s[2]) and s[2] not in leave_out and (only is None or s[2] in only):
                        flat.append(s)
                        scan_of.append(i)
        if not flat:
            return None
        return _Window(flat, scan_of, d, d_cov, ekf)

    def assess(self, ekf: EkfSlam, due: list[int], recent: int, suspect_since: int | None = None) -> Verdict:
        """:meth:`_assess` with one BLAS thread (:func:`slamcore.blas.one_blas_thread`): a window's
        stacked sightings reach the sizes whose LU and Cholesky factorisations OpenBLAS splits over
        its threads, so the fix would otherwise depend on the process it is made in."""
        with one_blas_thread():
            return self._assess(ekf, due, recent, suspect_since)

    def _assess(self, ekf: EkfSlam, due: list[int], recent: int, suspect_since: int | None) -> Verdict:
        """What to do about landmarks ``due`` for re-mapping, rejected in the last ``recent`` scans
        and without a break since scan number ``suspect_since`` (None: the last ``recent``).

        Landmarks mapped since then were mapped from a pose that may be the lost one: they are no
        evidence for the filter's pose, a fix is tried without them where none passes with them,
        and they are the ones :meth:`mapped_from_lost_pose` looks at after a fix.

        If other landmarks sighted in those scans agree with the filter's pose, the due ones are
        misplaced: re-map. Otherwise, if the window's sightings disagree with the pose, the
        robot may be lost: the longest recent stretch of the window (all of it, its later half,
        quarter, ..., its last ``recent`` scans) whose sightings fix a pose relocalises it. If
        none does, wait (up to ``window`` such assessments in a row), then re-map. With too few landmarks in
        the window to fix a pose at all, re-map at once."""
        pose, pose_cov = ekf.pose.astype(float), ekf.pose_cov
        scans = len(self._scans)
        relative = self._relative_poses()
        whole = self._window(ekf, scans, relative)
        if whole is None or len(set(whole.ids.tolist())) < self.min_landmarks:
            return self._verdict("remap")  # no fix is possible: nothing to wait for
        nu, cov, _ = whole.residuals(pose, pose_cov)
        since = self.scans_seen - recent + 1  # the scan numbers of the last ``recent`` scans start here
        if suspect_since is not None:
            since = min(since, suspect_since)
        young = self.mapped_since(since)
        lately = ~np.isin(whole.ids, due + list(young)) & (whole.scan_of >= scans - recent)
        if lately.any() and _chi2(nu, cov, lately) <= chi2_quantile(self.gate_prob, 2 * int(lately.sum())):
            return self._verdict("remap")  # the pose agrees with the rest of the map
        if _chi2(nu, cov) > chi2_quantile(self.gate_prob, len(nu)):
            for length in sorted({scans >> i for i in range(scans.bit_length())} | {recent}, reverse=True):
                if length >= recent:
                    fix = self._solve(self._window(ekf, length, relative))
                    if fix is None and young:  # without the landmarks that may have been mapped from the lost pose
                        fix = self._solve(self._window(ekf, length, relative, young))
                    if fix is not None:
                        return self._verdict("relocalise", replace(fix, suspect_since=since))
        if self._waited >= self.window:
            return self._verdict("remap")  # no fix in a whole window: the map, not the robot, is off
        self._waited += 1
        return Verdict("wait")

    def mapped_since(self, number: int) -> frozenset[int]:
        """The landmarks the window's scans from scan number ``number`` on mapped."""
        return frozenset(lid for _, _, mapped, at in self._scans if at >= number for lid in mapped)

    def mapped_from_lost_pose(self, ekf: EkfSlam, fix: Fix) -> list[int]:
        """Landmarks mapped since ``fix.suspect_since`` whose sightings in the window fit it better when
        moved with the robot (by the rigid motion from the filter's pose to the fix) than where they
        are: they were mapped from the pose that was lost. (One BLAS thread, as :meth:`assess`.)"""
        with one_blas_thread():
            return self._mapped_from_lost_pose(ekf, fix)

    def _mapped_from_lost_pose(self, ekf: EkfSlam, fix: Fix) -> list[int]:
        relative = self._relative_poses()
        inv, _ = invert_pose(ekf.pose.astype(float))
        out = []
        for i, (_, _, mapped, at) in enumerate(self._scans):
            if at < fix.suspect_since:
                continue
            for lid in mapped:
                if not ekf.has_landmark(lid):
                    continue
                win = self._window(ekf, len(self._scans) - i, relative, only={lid})  # its sightings since
                nu, cov, _ = win.residuals(fix.pose)
                here = _chi2(nu, cov)
                moved = compose_poses(fix.pose, compose_poses(inv, np.r_[win.m[0], 0.0])[0])[0][:2]
                win.m[:] = moved
                nu, cov, _ = win.residuals(fix.pose)
                if _chi2(nu, cov) < here:
                    out.append(lid)
        return out

    def _verdict(self, action: str, fix: Fix | None = None) -> Verdict:
        self._waited = 0
        return Verdict(action, fix)

    def _solve(self, win: _Window | None) -> Fix | None:
        if win is None:
            return None
        k = len(win.ids)
        distinct = len(set(win.ids.tolist()))
        dof = 2 * k - 3
        if distinct < self.min_landmarks or dof < 1:
            return None
        gate = chi2_quantile(self.gate_prob, dof)
        passing = []
        for x0 in self._seeds(win):
            fit = self._gauss_newton(win, x0)
            if fit is not None and fit[1] <= gate:
                passing.append(fit)
        if not passing:
            return None
        passing.sort(key=lambda f: f[1])
        x, chi2, cov = passing[0]
        for other, _, _ in passing[1:]:
            if nees(pose_error(other, x), cov) > chi2_quantile(self.gate_prob, 3):
                return None  # two places fit: ambiguous
        return Fix(np.r_[x[:2], wrap_angle(x[2])], cov, chi2, dof, distinct)

    def _seeds(self, win: _Window, count: int = 8) -> list[np.ndarray]:
        """Starting poses: at each heading of a grid, the position each sighting implies (from
        its landmark back along its ray and the odometry), their weighted mean; the headings
        where those positions agree best (local minima of their weighted spread)."""
        theta = 2.0 * math.pi * np.arange(self.headings) / self.headings
        r, b = win.z[:, 0], win.z[:, 1]
        d = win.d
        d_cov, m_cov = win.marginals()
        ray = theta[:, None] + d[None, :, 2] + b[None, :]  # (headings, k)
        c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
        px = win.m[None, :, 0] - r * np.cos(ray) - (c * d[None, :, 0] - s * d[None, :, 1])
        py = win.m[None, :, 1] - r * np.sin(ray) - (s * d[None, :, 0] + c * d[None, :, 1])
        spread = (win.r_var[0::2] + r * r * win.r_var[1::2] + 0.5 * np.trace(m_cov, axis1=1, axis2=2)
                  + 0.5 * (d_cov[:, 0, 0] + d_cov[:, 1, 1]) + (r * r + np.sum(d[:, :2] ** 2, 1)) * d_cov[:, 2, 2])
        w = 1.0 / spread
        mx, my = (px * w).sum(1) / w.sum(), (py * w).sum(1) / w.sum()
        cost = (((px - mx[:, None]) ** 2 + (py - my[:, None]) ** 2) * w).sum(1)
        n = self.headings
        minima = [i for i in range(n) if cost[i] <= cost[i - 1] and cost[i] <= cost[(i + 1) % n]]
        minima.sort(key=lambda i: cost[i])
        return [np.array([mx[i], my[i], theta[i]]) for i in minima[:count]]

    @staticmethod
    def _gauss_newton(win: _Window, x, iterations: int = 20):
        """The pose that fits the window's sightings best from ``x``: (pose, chi2, covariance)."""
        x = x.astype(float).copy()
        for _ in range(iterations):
            nu, cov, jx = win.residuals(x)
            cw = np.linalg.solve(cov, np.column_stack([jx, nu]))
            step = np.linalg.solve(jx.T @ cw[:, :3], jx.T @ cw[:, 3])
            x += step
            if not np.all(np.isfinite(x)):
                return None
            if abs(step[0]) + abs(step[1]) < 1e-6 and abs(step[2]) < 1e-7:
                break
        nu, cov, jx = win.residuals(x)
        cw = np.linalg.solve(cov, np.column_stack([jx, nu]))
        info = jx.T @ cw[:, :3]
        chi2 = float(nu @ cw[:, 3])
        if not (np.all(np.isfinite(info)) and math.isfinite(chi2)) or np.linalg.cond(info) > 1e12:
            return None
        return x, chi2, np.linalg.inv(info)


@dataclass
class Upkeep:
    """What :meth:`MapUpkeep.after_scan` did to the filter."""

    remapped: list[int]  # landmarks taken out of the map, to be mapped afresh from their next sighting
    fix: Fix | None = None  # where the robot was put, if it was relocalised
    waiting: list[int] | None = None  # landmarks kept for now: the robot looks lost and is not found yet
    carried: list[int] = field(default_factory=list)  # landmarks mapped from the lost pose, moved with the robot


class MapUpkeep:
    """Known association: keeps the map right when sightings keep being rejected. A landmark
    rejected ``remap_after`` scans in a row (:class:`slamcore.mapping.RejectionStreaks`) is
    re-mapped if the filter's pose agrees with the other landmarks seen meanwhile; if it does
    not, the robot is lost, and with ``window`` (at least 2 scans, EKF only; 0: off) it is
    relocalised against the map instead (:class:`Relocaliser`)."""

    def __init__(self, remap_after: int, window: int = 0, config: FilterConfig | None = None):
        """``config``: the filter's noise and gate, needed with a ``window``."""
        self.streaks = RejectionStreaks(remap_after)
        self._rejected_since: dict[int, int] = {}  # landmark -> the scan its unbroken rejections began at
        self.relocaliser = None
        if window:
            cfg = config
            self.relocaliser = Relocaliser(window, cfg.v_std, cfg.omega_std,
                                           0.999 if cfg.gate_prob is None else cfg.gate_prob, cfg.pose_noise_std)
        self.odometry_sink = self.relocaliser.odometry_sink if self.relocaliser is not None else None

    def odometry(self, v: float, omega: float, dt: float, v_std=None, omega_std=None) -> None:
        """One odometry step the filter predicted with (stds None: the config's)."""
        if self.odometry_sink is not None:
            self.odometry_sink((v, omega, dt, v_std, omega_std))

    def after_scan(self, filt, observations: list[Observation], result: UpdateResult,
                   r_var: float, b_var: float) -> Upkeep:
        """After the filter's update with a scan: re-map, relocalise or wait (changes ``filt``)."""
        reloc = self.relocaliser
        if reloc is not None:
            reloc.scan(observations, r_var, b_var, result.new_landmarks)
            for lid in result.accepted:
                self._rejected_since.pop(lid, None)
            for lid in result.rejected:
                self._rejected_since.setdefault(lid, reloc.scans_seen)
        due = self.streaks.due(result)
        if not due:
            return Upkeep([])
        if reloc is None:
            verdict = Verdict("remap")
        else:
            verdict = reloc.assess(filt, due, self.streaks.after, min(self._rejected_since[lid] for lid in due))
        if verdict.action == "relocalise":
            carried = reloc.mapped_from_lost_pose(filt, verdict.fix)
            lost = filt.pose.copy()
            filt.relocalise(verdict.fix.pose, verdict.fix.cov)
            for lid in carried:
                filt.reanchor_landmark(lid, lost, r_var, b_var)
            reloc.clear()
            self.streaks.clear()
            self._rejected_since.clear()
            return Upkeep([], verdict.fix, carried=carried)
        if verdict.action == "wait":
            return Upkeep([], waiting=due)
        for lid in due:
            filt.remove_landmark(lid)
            self._rejected_since.pop(lid, None)
        return Upkeep(due)
