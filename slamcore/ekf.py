"""EKF-SLAM over the augmented state ``[x, y, theta, m1x, m1y, ...]`` (world frame, SI, radians),
or ``[x, y, theta, b, m1x, m1y, ...]`` with a turn-rate bias ``b`` of the odometry as a state
(:attr:`FilterConfig.turn_bias_std`): the robot block is then 4 states, the landmarks follow it.

The covariance lives in a preallocated buffer that grows by doubling; every operation works in
place on its leading ``n x n`` block:

- predict changes the pose block and defers the robot-landmark block (O(1); the product of the
  motion Jacobians is applied to it once, before the next read);
- a scan's observations of known landmarks are stacked into one update whose Jacobian touches only
  the columns involved; the covariance correction is one in-place symmetric rank-k BLAS update
  (``dsyrk``, O(k n^2), no n x n temporaries). Only the lower triangle of P is stored and updated,
  so P is symmetric by construction; :attr:`EkfSlam.cov` returns the full symmetric matrix;
- a landmark seen for the first time is initialised from the inverse observation model with its
  full cross-covariance to the robot and to every other landmark, from the post-update estimate,
  and that observation is not fused again;
- the right-invariant EKF (:attr:`FilterConfig.invariant`) adds one in-place rank-2 update per
  scan (``dsyr2k``): the covariance carried to the corrected estimate;
- with first-estimate Jacobians the published covariance (:meth:`EkfSlam.slam_state`,
  :meth:`EkfSlam.map_covariances`) is carried the same way from the first estimates to the
  current ones, once, on the way out; the filter keeps its own.

The gauge is fixed by the prior on the initial pose (seed section 6).
"""

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.linalg.lapack import dpotrf as _dpotrf
from scipy.linalg.lapack import dtrtri as _dtrtri

from slamcore.angles import wrap_angle
from slamcore.blas import syr2k_lower, syrk_lower
from slamcore.consistency import chi2_quantile
from slamcore.models import (
    check_noise_windows,
    inverse_observation,
    motion,
    motion_jacobian_entries,
    observe,
    process_noise,
    propagate_pose_covariance,
    range_bearing_entries,
    short_window_noise,
)


@dataclass(frozen=True)
class FilterConfig:
    """Noise and gating of the filter (1-sigma values, SI units and radians).

    ``pose_noise_std`` is an additive per-predict (x, y, theta) noise (the seed's Q_pose) or None;
    ``gate_prob`` is the chi-square probability of the individual-compatibility gate (None: off).
    ``first_estimate_jacobians`` linearises as the FEJ-EKF does (Huang, Mourikis and Roumeliotis,
    2008): the motion Jacobian at the pose predicted before the last update and the observation
    Jacobian at each landmark's first estimate. The standard EKF's Jacobians at the updated
    estimates make the global position and heading look observable, so its heading variance
    shrinks without information and the filter grows overconfident over long runs; FEJ keeps
    them unobservable, as they are. Off is the seed's filter.
    ``observability_constrained`` (with ``first_estimate_jacobians``) is the OC-EKF (Huang,
    Mourikis and Roumeliotis, 2010): the propagation and landmark initialisation as FEJ's, but the
    observation Jacobian taken at the current estimates and projected onto the nearest (Frobenius)
    Jacobian that keeps the unobservable directions unobservable. FEJ's Jacobian at a landmark's
    first estimate is wrong in direction and scale when the robot passes close to a landmark that
    was first seen poorly; the OC-EKF's is not.
    ``turn_bias_std`` (rad/s) adds a state ``b`` with that prior 1-sigma about 0: the robot turns
    at ``omega + b`` for every odometry ``omega``, so a turn-rate error that persists (unequal
    wheels, a calibration from another day) is estimated from the sightings instead of being
    covered by white noise; ``turn_bias_walk`` (rad/s per sqrt(s)) lets it drift. None: no state.
    ``invariant`` is the right-invariant EKF (Barrau and Bonnabel, 2017; not with
    ``first_estimate_jacobians``): the state's error taken in the group of the robot's and
    landmarks' rigid motions, where the propagation of the error does not depend on the
    estimate and the observation's Jacobian to the heading is zero, so the global position and
    heading stay unobservable with every Jacobian at the current estimate. Written here in the
    standard coordinates: the standard EKF's predict and update, the correction applied as a
    rigid motion, and after it the covariance carried to the corrected estimate
    (:meth:`EkfSlam._transport`). No first estimates: right at short range, where FEJ is not.
    ``odometry_noise_windows`` ((window s, v ratio, omega ratio), by increasing window; empty:
    off) is for odometry whose error is correlated in time, so that its sigma fitted over short
    windows is smaller than over long ones: each step's sigma (the longest window's, which the
    ratios are relative to) is scaled to the error expected over the time since the last
    accepted sighting (:func:`slamcore.models.short_window_noise`), so close sightings are
    weighed against the small short-term error. What the full sigma would have added beyond it
    since then is kept as a robot-block covariance (through the same propagation, so that adding
    it gives exactly the filter whose every step took the larger of the two); when the gate
    refuses at least half of a scan's sightings of mapped landmarks, the scan is gated again with
    it added: a slip or a turn the short-term noise does not cover falls back on the full noise
    instead of on the gate.
    ``max_spread_to_range`` (None: off, the seed's filter) leaves a sighting of a mapped landmark
    unfused when the spread of the landmark's position relative to the robot (the square root of
    the trace of its 2x2 covariance) exceeds that many times its predicted range: the robot may be
    on the far side of the landmark, so the direction to it is unknown, and the linearised model
    would take the bearing to pin the landmark to within range x bearing sigma (0.2 mm at 1 cm)
    when it is centimetres off. Such sightings are listed in ``UpdateResult.too_close`` and
    counted in ``too_close``; the gate never sees them, so they count as neither accepted nor
    rejected.
    """

    v_std: float = 0.1
    omega_std: float = 0.05
    pose_noise_std: tuple[float, float, float] | None = None
    range_std: float = 0.1
    bearing_std: float = 0.02
    gate_prob: float | None = 0.999
    joseph: bool = False
    initial_pose_std: tuple[float, float, float] = (1e-3, 1e-3, 1e-3)
    first_estimate_jacobians: bool = False
    observability_constrained: bool = False
    constrain_when_first_estimate_off: float = 0.0
    turn_bias_std: float | None = None
    turn_bias_walk: float = 0.0
    invariant: bool = False
    odometry_noise_windows: tuple[tuple[float, float, float], ...] = ()
    max_spread_to_range: float | None = None

    @property
    def robot_states(self) -> int:
        """Size of the robot block: the pose, and the turn-rate bias if estimated."""
        return 3 if self.turn_bias_std is None else 4

    @property
    def gate_threshold(self) -> float:
        """Chi-square quantile with 2 dof at ``gate_prob`` (infinite with the gate off)."""
        return math.inf if self.gate_prob is None else chi2_quantile(self.gate_prob)


class Observation(NamedTuple):
    """One range-bearing observation of the landmark with the given (any int) id; its own
    1-sigma noise, if given, overrides the scan's. (A named tuple: a scan makes one per sighting,
    and a frozen dataclass costs 1.7 us to build where this costs 0.7.)"""

    range: float
    bearing: float
    landmark_id: int
    range_std: float | None = None
    bearing_std: float | None = None

    def variances(self, r_var: float, b_var: float) -> tuple[float, float]:
        return (r_var if self.range_std is None else self.range_std ** 2,
                b_var if self.bearing_std is None else self.bearing_std ** 2)


@dataclass
class ScanSplit:
    """A scan's observations by what a filter does with them: sightings of mapped landmarks
    (``known``), first sightings of new ids (``fresh``, one per id) and further sightings of those
    new ids in the same scan (``after``), with the indices of ``known`` and ``after`` in the scan."""

    known: list = field(default_factory=list)
    known_at: list[int] = field(default_factory=list)
    fresh: list = field(default_factory=list)
    after: list = field(default_factory=list)
    after_at: list[int] = field(default_factory=list)


def split_scan(observations, mapped) -> ScanSplit:
    """Split a scan of :class:`Observation` by whether ``mapped`` (a container of ids) holds each id."""
    out = ScanSplit()
    fresh_ids = set()
    for n, ob in enumerate(observations):
        if ob.landmark_id in mapped:
            out.known.append(ob)
            out.known_at.append(n)
        elif ob.landmark_id in fresh_ids:
            out.after.append(ob)
            out.after_at.append(n)
        else:
            fresh_ids.add(ob.landmark_id)
            out.fresh.append(ob)
    return out


@dataclass(frozen=True)
class PreparedPredict:
    """A predict step computed on one version of the state (see :meth:`EkfSlam.prepare_predict`)."""

    pose: np.ndarray  # (3,) the new pose
    pose_cov: np.ndarray  # (3, 3) its covariance
    motion: np.ndarray  # (r, r) the robot block's Jacobian, which the landmark-robot covariance goes through
    version: int
    robot_cov: np.ndarray | None = None  # (r, r) the robot block's covariance when r > 3 (else pose_cov)
    since_sighting: float = math.inf  # with odometry_noise_windows: seconds since the last accepted sighting
    fallback: np.ndarray | None = None  # (r, r) what the full odometry noise would have added since then


@dataclass
class UpdateResult:
    """What one scan update did: stacked innovation, its covariance S, NIS and the ids involved."""

    innovation: np.ndarray
    S: np.ndarray
    nis: float
    dof: int
    accepted: list[int] = field(default_factory=list)
    rejected: list[int] = field(default_factory=list)  # landmark ids of the sightings the gate refused
    new_landmarks: list[int] = field(default_factory=list)
    rejected_observations: list[int] = field(default_factory=list)  # their indices in the scan given
    too_close: list[int] = field(default_factory=list)  # indices in the scan left unfused: max_spread_to_range


SMALL_STATE = 128  # states up to which :meth:`_Covariance.columns` reads whole columns
_ROWS = np.arange(SMALL_STATE)


class _Workspace:
    """Memory kept for one of a step's temporaries that grow with the state (the columns read,
    the gain factor): above glibc's mmap threshold (128 KB) a fresh array is fresh pages, and
    faulting them in costs about 2 us a page here, some 0.3 ms a step at 1000 landmarks."""

    SMALL = 16384  # entries (128 KB) below which a fresh array comes from the heap: None is returned

    def __init__(self):
        self._buf = np.empty(0)

    def __reduce__(self):  # a copy or a checkpoint of the filter holds none of it
        return _Workspace, ()

    def get(self, rows: int, cols: int) -> np.ndarray | None:
        """A C-contiguous (rows, cols) view of the kept memory (valid until the next ``get``), or
        None where a fresh array costs less."""
        size = rows * cols
        if size < self.SMALL:
            return None
        if self._buf.size < size:
            self._buf = np.empty(max(size, 2 * self._buf.size))
        return self._buf[:size].reshape(rows, cols)


class _Covariance:
    """The state covariance in a capacity-sized buffer, of which only the lower triangle of the
    leading n x n block is valid (the upper one is stale): the in-place rank-k updates touch only
    that triangle, and every read here mirrors it. The one place that knows this layout.

    Predicts are O(1): the landmark-pose cross covariance after predicts with motion Jacobians
    F1 .. Fk is ``cross F1^T .. Fk^T = cross (Fk .. F1)^T``, so the product of the Jacobians is
    kept (``_motion``) and applied to the n x r block once, before anything reads or changes it
    (r: the robot block, 3 or 4 states)."""

    def __init__(self, size: int, robot: int = 3):
        self.buf = np.zeros((size, size))
        self.r = robot
        self._motion: np.ndarray | None = None  # Fk .. F1 not yet applied to rows r.. of columns 0..r-1
        self._settled = _Workspace()

    @property
    def capacity(self) -> int:
        return self.buf.shape[0]

    def _settle(self, n: int) -> None:
        """Apply the pending motion to the landmark-pose cross covariance."""
        if self._motion is not None:
            r = self.r
            cross = self.buf[r:n, :r]
            cross[...] = np.matmul(cross, self._motion.T, out=self._settled.get(n - r, r))
            self._motion = None

    def full(self, n: int) -> np.ndarray:
        """The symmetric n x n matrix (a new array)."""
        self._settle(n)
        low = np.tril(self.buf[:n, :n])
        return low + np.tril(low, -1).T

    def block(self, s: int, size: int) -> np.ndarray:
        """The symmetric diagonal block ``[s:s+size, s:s+size]`` (a new array): the pose block
        (s = 0, size 3) or a landmark's (not touched by the pending motion)."""
        blk = self.buf[s : s + size, s : s + size].copy()
        for i in range(1, size):
            blk[:i, i] = blk[i, :i]
        return blk

    def columns(self, n: int, cols: np.ndarray, into: _Workspace | None = None) -> np.ndarray:
        """Full columns ``cols`` (n x len(cols); above SMALL_STATE states a transposed view of a
        new array, or of ``into``'s memory): rows above a column come from its row (read whole:
        contiguous), rows at or below it from the column itself (read strided: one cache line per
        entry, so only the half that is needed is read)."""
        self._settle(n)
        P = self.buf
        if n <= SMALL_STATE:  # two gathers and a select cost less than a copy per column here
            return np.where(_ROWS[:n, None] >= cols, P[:n].take(cols, axis=1), P.take(cols, axis=0)[:, :n].T)
        out = into.get(len(cols), n) if into is not None else None
        # the columns as rows, so that each strided read is written contiguously
        rows = P[cols, :n] if out is None else np.take(P[:, :n], cols, axis=0, out=out, mode="clip")
        for j, c in enumerate(cols.tolist()):
            rows[j, c:] = P[c:n, c]
        return rows.T

    def landmark_entries(self, n: int) -> np.ndarray:
        """(N, 3) [cxx, cxy, cyy] of the 2x2 blocks after the robot block."""
        s = np.arange(self.r, n, 2)
        P = self.buf
        return np.stack([P[s, s], P[s + 1, s], P[s + 1, s + 1]], axis=1)

    def set_pose(self, n: int, robot_cov: np.ndarray, motion: np.ndarray) -> None:
        """A predict: the new robot block, and the cross covariance to the landmarks (rows r..n)
        multiplied on the right by ``motion^T`` (applied when next needed)."""
        r = self.r
        self.buf[:r, :r] = robot_cov
        if n > r:
            self._motion = motion.copy() if self._motion is None else motion @ self._motion

    def reset_pose(self, n: int, pose_cov: np.ndarray) -> None:
        """A new pose block, uncorrelated with the rest of the state (a turn-rate bias keeps its
        own variance and its correlation with the landmarks: the pending motion never changes
        those)."""
        self._motion = None
        self.buf[:3, :3] = pose_cov
        self.buf[3:n, :3] = 0.0

    def reset(self, n: int, P: np.ndarray) -> None:
        """A whole new n x n covariance (symmetric)."""
        self._motion = None
        self.buf[:n, :n] = P

    def append(self, n: int, rows: np.ndarray, block: np.ndarray) -> None:
        """Two new rows at index n: their covariance with the first n (2 x n) and their own block."""
        self._settle(n)
        self.buf[n : n + 2, :n] = rows
        self.buf[n : n + 2, n : n + 2] = block

    def remove(self, s: int, n: int) -> None:
        """Drop rows and columns s, s+1 of the n x n block (later ones move down)."""
        self._settle(n)
        P = self.buf
        P[s:n - 2, :n] = P[s + 2:n, :n]
        P[:n - 2, s:n - 2] = P[:n - 2, s + 2:n]

    def grow(self, size: int, n: int) -> None:
        """A larger buffer holding the same n x n block."""
        self._settle(n)
        P = np.zeros((size, size))
        P[:n, :n] = self.buf[:n, :n]
        self.buf = P

    def add_outer(self, n: int, a: np.ndarray, alpha: float) -> None:
        """``P += alpha a a^T`` in place."""
        self._settle(n)
        syrk_lower(self.buf, n, a, alpha)

    def add_symmetric_outer(self, n: int, a: np.ndarray, b: np.ndarray, alpha: float) -> None:
        """``P += alpha (a b^T + b a^T)`` in place."""
        self._settle(n)
        syr2k_lower(self.buf, n, a, b, alpha)


class EkfSlam:
    """EKF-SLAM with known data association; landmark ids are arbitrary ints mapped to slots."""

    def __init__(self, config: FilterConfig, initial_pose=(0.0, 0.0, 0.0), capacity: int = 32):
        self.config = config
        r = config.robot_states
        size = r + 2 * max(0, capacity)
        self._mean = np.zeros(size)
        self._P = _Covariance(size, r)
        self._read, self._gain = _Workspace(), _Workspace()  # a scan update's columns of P and its L
        self._n = r
        self._mean[:3] = initial_pose
        self._mean[2] = wrap_angle(self._mean[2])
        self._P.buf[np.diag_indices(3)] = np.square(config.initial_pose_std)
        if config.invariant and (config.first_estimate_jacobians or config.observability_constrained):
            raise ValueError("invariant is its own linearisation: not with first_estimate_jacobians")
        if config.turn_bias_std is not None:
            if not (math.isfinite(config.turn_bias_std) and config.turn_bias_std > 0
                    and math.isfinite(config.turn_bias_walk) and config.turn_bias_walk >= 0):
                raise ValueError("turn_bias_std must be positive and turn_bias_walk non-negative")
            self._P.buf[3, 3] = config.turn_bias_std ** 2
        self._ids: list[int] = []
        self._slot: dict[int, int] = {}
        self._version = 0  # bumped by every change of the state
        # first-estimate Jacobians: each landmark's first estimate (in its slot) and the position
        # of the last predict, before any update since
        self._first = np.zeros(size)
        self._predicted_xy = self._mean[:2].copy()
        check_noise_windows(config.odometry_noise_windows)
        self._since_sighting = math.inf  # seconds of odometry since the last accepted sighting
        self._fallback: np.ndarray | None = None  # (r, r): see FilterConfig.odometry_noise_windows
        self.fallbacks = 0  # scans gated again with the full odometry noise
        self.too_close = 0  # sightings left unfused by max_spread_to_range
        if config.max_spread_to_range is not None and not (math.isfinite(config.max_spread_to_range)
                                                           and config.max_spread_to_range > 0):
            raise ValueError("max_spread_to_range must be positive (None: off)")

    @classmethod
    def from_prior(cls, config: FilterConfig, mean, cov, landmark_ids) -> "EkfSlam":
        """A filter that starts from a given Gaussian over pose and landmarks (in slot order)."""
        mean = np.asarray(mean, dtype=float)
        cov = np.asarray(cov, dtype=float)
        ids = [int(i) for i in landmark_ids]
        r = config.robot_states
        n = r + 2 * len(ids)
        if mean.shape != (n,) or cov.shape != (n, n):
            raise ValueError(f"prior of {len(ids)} landmarks needs mean ({n},) and cov ({n},{n})")
        ekf = cls(config, mean[:3], capacity=len(ids))
        ekf._n = n
        ekf._mean[:n] = mean
        ekf._mean[2] = wrap_angle(mean[2])
        ekf._P.buf[:n, :n] = cov
        ekf._first[:n] = ekf._mean[:n]
        ekf._predicted_xy = ekf._mean[:2].copy()
        ekf._ids = ids
        ekf._slot = {lid: r + 2 * k for k, lid in enumerate(ids)}
        if len(ekf._slot) != len(ids):
            raise ValueError("duplicate landmark id in prior")
        return ekf

    # -- state access -----------------------------------------------------------------------
    @property
    def n(self) -> int:
        """State dimension r + 2N (r: :attr:`FilterConfig.robot_states`)."""
        return self._n

    @property
    def turn_bias(self) -> float:
        """The estimated turn-rate bias (rad/s; 0.0 without that state)."""
        return float(self._mean[3]) if self._P.r == 4 else 0.0

    def turn_rate(self, omega: float) -> float:
        """An odometry turn rate as the robot is believed to turn: ``omega + b`` with the
        turn-rate bias state, else ``omega`` itself."""
        return omega + float(self._mean[3]) if self._P.r == 4 else omega

    @property
    def landmark_means(self) -> np.ndarray:
        """(N, 2) landmark positions in slot order (a new array)."""
        return self._mean[self._P.r : self._n].reshape(-1, 2).copy()

    def slam_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of ``[x, y, theta, m1x, m1y, ...]`` as published: the state
        without the turn-rate bias, which is only the robot's, and the covariance of its error at
        the current estimates (:meth:`_lever_arm_shift`; new arrays)."""
        mean, cov = self.mean.copy(), self.cov
        d = self._lever_arm_shift()
        if d is not None:  # M P M^T with M = I + d e_theta^T: P + d u^T + u d^T, u = P e_theta + P_tt d / 2
            outer = np.outer(d, cov[:, 2] + 0.5 * cov[2, 2] * d)
            cov += outer
            cov += outer.T
        if self._P.r == 4:
            keep = np.r_[0:3, 4:self._n]
            return mean[keep], cov[np.ix_(keep, keep)]
        return mean, cov

    @property
    def mean(self) -> np.ndarray:
        """The state mean (a view; do not modify)."""
        return self._mean[: self._n]

    @property
    def cov(self) -> np.ndarray:
        """The full symmetric state covariance (a new n x n array, built from the lower triangle)."""
        return self._P.full(self._n)

    @property
    def pose(self) -> np.ndarray:
        return self._mean[:3]

    @property
    def pose_cov(self) -> np.ndarray:
        """Covariance (3, 3) of the pose."""
        return self._block(0, 3)

    @property
    def landmark_ids(self) -> list[int]:
        """Landmark ids in slot order."""
        return list(self._ids)

    def has_landmark(self, landmark_id: int) -> bool:
        return landmark_id in self._slot

    def landmark(self, landmark_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Mean (2,) and covariance (2, 2) of one landmark: the filter's own (published:
        :meth:`map_covariances`)."""
        s = self._slot[landmark_id]
        return self._mean[s : s + 2].copy(), self._block(s, 2)

    def landmarks_joint(self, landmark_ids) -> tuple[np.ndarray, np.ndarray]:
        """Means (k, 2) and joint covariance (2k, 2k) of the given landmarks, in that order."""
        slots = np.array([self._slot[i] + j for i in landmark_ids for j in (0, 1)], dtype=int)
        cov = self._P.columns(self._n, slots)[slots]
        return self._mean[slots].reshape(-1, 2).copy(), cov

    def _block(self, s: int, size: int) -> np.ndarray:
        return self._P.block(s, size)

    def robot_columns(self) -> np.ndarray:
        """Full columns of P for the pose: n x 3."""
        return self._columns([])

    def columns_for(self, slots) -> np.ndarray:
        """Full columns of P for the pose and the given landmark slots: n x (3 + 2 len(slots))."""
        return self._columns(list(slots))

    def remove_landmark(self, landmark_id: int) -> None:
        """Drop a landmark from the state (its rows and columns; later slots move down)."""
        s = self._slot.pop(landmark_id)
        self._version += 1
        n = self._n
        mean = self._mean
        mean[s:n - 2] = mean[s + 2:n]
        self._first[s:n - 2] = self._first[s + 2:n]
        self._P.remove(s, n)
        self._n = n - 2
        self._ids.remove(landmark_id)
        for lid, slot in self._slot.items():
            if slot > s:
                self._slot[lid] = slot - 2

    def relocalise(self, pose, pose_cov) -> None:
        """Put the robot at ``pose`` with covariance ``pose_cov``, fixed against the map from
        outside the filter (slamcore.relocalise), and drop its correlation with the map, which
        belonged to the pose it had lost; the map stays as it is."""
        pose = np.asarray(pose, dtype=float)
        pose_cov = np.asarray(pose_cov, dtype=float)
        if pose.shape != (3,) or pose_cov.shape != (3, 3) or not (np.all(np.isfinite(pose))
                                                                    and np.all(np.isfinite(pose_cov))):
            raise ValueError("relocalise needs a finite pose (3,) and covariance (3, 3)")
        self._version += 1
        n = self._n
        self._P.reset_pose(n, 0.5 * (pose_cov + pose_cov.T))
        self._fallback = None
        self._mean[:2] = pose[:2]
        self._mean[2] = wrap_angle(pose[2])
        self._predicted_xy[:] = pose[:2]

    def reanchor(self, pose, landmark_ids, landmarks, cov) -> None:
        """Take the pose and the landmarks ``landmark_ids`` (with positions ``landmarks``, (L, 2))
        from an estimate made outside the filter with all the data so far (a causal batch solve),
        with their joint covariance ``cov`` (3 + 2L square, pose first, landmarks in that order).
        Landmarks the estimate lacks and the turn-rate bias keep their mean and variance and lose
        their correlations; FEJ's first estimates become the new means (the covariance is
        linearised there)."""
        pose = np.asarray(pose, dtype=float)
        landmarks = np.asarray(landmarks, dtype=float).reshape(-1, 2)
        cov = np.asarray(cov, dtype=float)
        m = 3 + 2 * len(landmarks)
        if (pose.shape != (3,) or len(landmark_ids) != len(landmarks) or cov.shape != (m, m)
                or not (np.all(np.isfinite(pose)) and np.all(np.isfinite(landmarks)) and np.all(np.isfinite(cov)))):
            raise ValueError("reanchor needs a finite pose (3,), landmarks (L, 2) and their covariance (3 + 2L square)")
        n = self._n
        index = np.full(n, -1)  # each state's row in ``cov``
        index[:3] = [0, 1, 2]
        for j, lid in enumerate(landmark_ids):
            s = self._slot.get(int(lid))
            if s is not None:
                index[s:s + 2] = [3 + 2 * j, 4 + 2 * j]
                self._mean[s:s + 2] = landmarks[j]
        kept = np.flatnonzero(index < 0)
        variances = self._P.full(n).diagonal()[kept]
        taken = np.flatnonzero(index >= 0)
        P = np.zeros((n, n))
        P[np.ix_(taken, taken)] = 0.5 * (cov + cov.T)[np.ix_(index[taken], index[taken])]
        P[kept, kept] = variances
        self._version += 1
        self._P.reset(n, P)
        self._fallback = None
        self._mean[:2] = pose[:2]
        self._mean[2] = wrap_angle(pose[2])
        self._first[:n] = self._mean[:n]
        self._predicted_xy[:] = pose[:2]

    def reanchor_landmark(self, landmark_id: int, lost_pose, r_var: float, b_var: float) -> None:
        """Map a landmark afresh from the current pose where it was relative to ``lost_pose``
        (a pose since found wrong, which it was mapped from), as from one sighting of it."""
        r, b = observe(lost_pose, self.landmark(landmark_id)[0]).tolist()
        self.remove_landmark(landmark_id)
        self._add_landmark(Observation(r, b, landmark_id), r_var, b_var)

    def landmark_covariances(self) -> np.ndarray:
        """(N, 3) array of [cxx, cxy, cyy] of every landmark, in slot order: the filter's own."""
        return self._P.landmark_entries(self._n)

    def map_covariances(self) -> np.ndarray:
        """(N, 3) array of [cxx, cxy, cyy] of every landmark as published: the diagonal blocks of
        :meth:`slam_state`'s covariance."""
        c = self._P.landmark_entries(self._n)
        d = self._lever_arm_shift()
        if d is None:
            return c
        r, n = self._P.r, self._n
        d0, d1 = d[r:n:2], d[r + 1:n:2]
        col = self._P.columns(n, np.array([2]))[:, 0]
        c0, c1, ptt = col[r:n:2], col[r + 1:n:2], col[2]
        c[:, 0] += 2.0 * d0 * c0 + ptt * d0 * d0
        c[:, 1] += d0 * c1 + d1 * c0 + ptt * d0 * d1
        c[:, 2] += 2.0 * d1 * c1 + ptt * d1 * d1
        return c

    def _lever_arm_shift(self) -> np.ndarray | None:
        """With first-estimate Jacobians, how far each landmark's lever arm about the origin has
        moved from its first estimate's (``J (m - m_first)``, J the rotation by 90 degrees; zero on
        the robot's rows), else None. The filter's covariance is the one of its error linearised
        at the first estimates: a heading error of the whole map turns each landmark about the
        origin by its first estimate's lever arm. The published estimate is the current one, whose
        error turns each by its own, so the published covariance is ``M P M^T`` with
        ``M = I + d e_theta^T`` (the right-invariant EKF's transport, once, from the first
        estimates to the current ones). It leaves the filter as it is: its gate and gain keep P."""
        if not self.config.first_estimate_jacobians:
            return None
        r, n = self._P.r, self._n
        moved = self._mean[r:n] - self._first[r:n]
        d = np.zeros(n)
        d[r:n:2] = -moved[1::2]
        d[r + 1:n:2] = moved[0::2]
        return d

    def _columns(self, slots) -> np.ndarray:
        """Full columns of P for the pose and the given landmark slots: n x (3 + 2 len(slots))."""
        return self._P.columns(self._n, np.array([0, 1, 2, *(x for s in slots for x in (s, s + 1))]))

    # -- predict ------------------------------------------------------------------------------
    def predict(self, v: float, omega: float, dt: float, v_std=None, omega_std=None) -> None:
        """Propagate the pose through the unicycle model; O(1): the pose block changes, and the
        robot-landmark covariance is brought up to date once, when next needed.

        ``v_std``/``omega_std`` override the configured control noise for this step (per message).
        """
        self.apply_predict(self.prepare_predict(v, omega, dt, v_std, omega_std))

    def prepare_predict(self, v: float, omega: float, dt: float, v_std=None, omega_std=None) -> "PreparedPredict":
        """The result of :meth:`predict` on the current state, computed without applying it.

        A caller that knows the next step before it may take it (an odometry message waiting
        for the scans' watermark) prepares it while idle and applies it when its turn comes.
        """
        cfg = self.config
        pose = self._mean[:3]
        omega = self.turn_rate(omega)
        new_pose = motion(pose, v, omega, dt)
        a, b, *u = motion_jacobian_entries(float(pose[2]), v, omega, dt)
        if cfg.first_estimate_jacobians:
            a = float(self._predicted_xy[1] - new_pose[1])
            b = float(new_pose[0] - self._predicted_xy[0])
        sv = cfg.v_std if v_std is None else v_std
        sw = cfg.omega_std if omega_std is None else omega_std
        extra = None
        if cfg.odometry_noise_windows:
            qv, qw = short_window_noise(cfg.odometry_noise_windows, self._since_sighting)
            extra = (sv * sv * max(0.0, 1.0 - qv), sw * sw * max(0.0, 1.0 - qw))
            sv, sw = sv * math.sqrt(qv), sw * math.sqrt(qw)
        robot_cov = None
        if self._P.r == 4:
            robot_cov, F = self._predict_with_bias(a, b, u, dt, sv, sw)
            pose_cov = robot_cov[:3, :3].copy()
            total = float(robot_cov.sum())
        else:
            pose_var = None if cfg.pose_noise_std is None else [s * s for s in cfg.pose_noise_std]
            prr = propagate_pose_covariance(self._P.buf[:3, :3].tolist(), a, b, u, dt, sv * sv, sw * sw, pose_var)
            pose_cov, F = np.array(prr), np.array([[1.0, 0.0, a], [0.0, 1.0, b], [0.0, 0.0, 1.0]])
            total = sum(prr[0]) + sum(prr[1]) + sum(prr[2])
        if not math.isfinite(sum(new_pose.tolist()) + total):  # a NaN or infinity anywhere makes the sum one
            raise np.linalg.LinAlgError("the predicted state is not finite")
        if extra is None:
            return PreparedPredict(new_pose, pose_cov, F, self._version, robot_cov)
        # the difference to the full noise goes through the same Jacobian as the covariance
        fallback = None if self._fallback is None else F @ self._fallback @ F.T
        if extra[0] > 0.0 or extra[1] > 0.0:
            fu = np.zeros((self._P.r, 2))
            fu[:3] = [[u[0], u[1]], [u[2], u[3]], [0.0, dt]]
            added = (fu * extra) @ fu.T
            fallback = added if fallback is None else fallback + added
        return PreparedPredict(new_pose, pose_cov, F, self._version, robot_cov, self._since_sighting + dt, fallback)

    def _predict_with_bias(self, a, b, u, dt, v_std, omega_std) -> tuple[np.ndarray, np.ndarray]:
        """The predicted covariance of the 4-state robot block [x, y, theta, b] and its Jacobian:
        the bias enters as the turn rate does (its Jacobian is F_u's omega column), and it drifts
        by ``turn_bias_walk``."""
        u00, u01, u10, u11 = u
        F = np.array([[1.0, 0.0, a, u01], [0.0, 1.0, b, u11], [0.0, 0.0, 1.0, dt], [0.0, 0.0, 0.0, 1.0]])
        P = self._P.block(0, 4)
        Q = np.zeros((4, 4))
        Q[:3, :3] = process_noise(np.array([[u00, u01], [u10, u11], [0.0, dt]]), v_std, omega_std,
                                  self.config.pose_noise_std)
        Q[3, 3] = self.config.turn_bias_walk ** 2 * dt
        robot_cov = F @ P @ F.T + Q
        return 0.5 * (robot_cov + robot_cov.T), F

    def apply_predict(self, prepared: "PreparedPredict") -> None:
        """Apply a prepared predict; refused if the state changed since it was prepared."""
        if prepared.version != self._version:
            raise ValueError("prepared predict is stale: the state changed since it was prepared")
        n = self._n
        self._version += 1
        self._mean[:3] = prepared.pose
        self._predicted_xy[:] = prepared.pose[:2]
        self._P.set_pose(n, prepared.pose_cov if prepared.robot_cov is None else prepared.robot_cov, prepared.motion)
        if self.config.odometry_noise_windows:
            self._since_sighting, self._fallback = prepared.since_sighting, prepared.fallback

    # -- update ---------------------------------------------------------------------------------
    def update(self, observations, range_std=None, bearing_std=None) -> UpdateResult:
        """Fuse one scan: a stacked, gated update with the known landmarks, then new landmarks.

        A landmark id seen for the first time is initialised from its first observation in the
        scan; further observations of it in the same scan are fused after it exists.
        """
        cfg = self.config
        self._version += 1
        r_var = (cfg.range_std if range_std is None else range_std) ** 2
        b_var = (cfg.bearing_std if bearing_std is None else bearing_std) ** 2
        scan = split_scan(observations, self._slot)
        result = self._stacked_update(scan.known, r_var, b_var, scan.known_at)
        if result.accepted and self.config.odometry_noise_windows:
            self._since_sighting, self._fallback = 0.0, None
        for ob in scan.fresh:
            self._add_landmark(ob, r_var, b_var)
            result.new_landmarks.append(ob.landmark_id)
        if scan.after:
            second = self._stacked_update(scan.after, r_var, b_var, scan.after_at)
            result = merge_updates(result, second)
        self.too_close += len(result.too_close)
        return result

    def _stacked_update(self, obs, r_var: float, b_var: float, scan_index: list[int]) -> UpdateResult:
        """One stacked, gated update with sightings ``obs`` of mapped landmarks (``scan_index``:
        their indices in the scan). A scan is a few sightings, so the per-sighting work (the
        Jacobian rows, innovations and the gate) is done on floats and only the products with
        the covariance in NumPy and BLAS."""
        if not obs:
            return UpdateResult(np.zeros(0), np.zeros((0, 0)), 0.0, 0)
        n = self._n
        mean = self._mean
        cfg = self.config
        slot_of = self._slot
        obs_slots = [slot_of[ob.landmark_id] for ob in obs]
        slots = sorted(set(obs_slots))
        cols = [0, 1, 2]
        for s in slots:
            cols += (s, s + 1)
        col_of = {s: 3 + 2 * j for j, s in enumerate(slots)}
        cols_arr = np.array(cols)
        c, k = len(cols), len(obs)
        x = mean[cols_arr].tolist()
        xr, yr, th = x[0], x[1], x[2]
        oc_project = cfg.observability_constrained
        fej = cfg.first_estimate_jacobians and not oc_project
        first = self._first[cols_arr].tolist() if cfg.first_estimate_jacobians or oc_project else None
        px, py = self._predicted_xy.tolist()
        near_ratio = cfg.constrain_when_first_estimate_off if fej else 0.0
        h_at, h = [], []  # the nonzero entries of the stacked Jacobian (2k x c, row-major) and their values
        nu, R, near, ranges = [], [], [], []
        for j, (ob, s) in enumerate(zip(obs, obs_slots)):
            col = col_of[s]
            lx, ly = x[col], x[col + 1]
            r, j00, j01, j10, j11 = range_bearing_entries(lx - xr, ly - yr)
            ranges.append(r)
            nu += (ob.range - r, wrap_angle(ob.bearing - wrap_angle(math.atan2(ly - yr, lx - xr) - th)))
            if fej:  # at the landmark's first estimate, the robot where the propagation was linearised
                fx_, fy_ = first[col], first[col + 1]
                if near_ratio and math.hypot(lx - fx_, ly - fy_) > near_ratio * math.hypot(lx - xr, ly - yr):
                    near.append(j)  # keeps the current estimates' Jacobian, projected below
                else:
                    _, j00, j01, j10, j11 = range_bearing_entries(fx_ - px, fy_ - py)
            r0, r1 = 2 * j * c, (2 * j + 1) * c
            h_at += (r0, r0 + 1, r0 + col, r0 + col + 1, r1, r1 + 1, r1 + 2, r1 + col, r1 + col + 1)
            h += (-j00, -j01, j00, j01, -j10, -j11, -1.0, j10, j11)
            R += ob.variances(r_var, b_var)
        Hc = np.zeros((2 * k, c))
        Hc.reshape(-1)[h_at] = h
        if oc_project or near:
            at = list(range(k)) if oc_project else near
            rows = [i for j in at for i in (2 * j, 2 * j + 1)]
            oc = np.array([col_of[obs_slots[j]] for j in at])
            sub = Hc[rows]
            fa = np.array(first)
            _constrain_observability(sub, oc, self._predicted_xy, fa[oc], fa[oc + 1])
            Hc[rows] = sub
        Pc = self._P.columns(n, cols_arr, self._read)  # n x c, the columns of P in the order of cols
        Pcc = Pc[cols_arr]
        all_obs, all_index, too_close = obs, scan_index, []
        if cfg.max_spread_to_range is not None:
            var, ratio = Pcc.diagonal().tolist(), cfg.max_spread_to_range
            robot, far = var[0] + var[1], []
            for s, r in zip(obs_slots, ranges):
                col = col_of[s]
                lm = var[col] + var[col + 1]
                if robot >= 0.0 and lm >= 0.0 and math.sqrt(robot) + math.sqrt(lm) <= ratio * r:
                    far.append(True)  # the spread of landmark less robot is at most the sum of theirs
                else:
                    spread = robot + lm - 2.0 * float(Pcc[col, 0] + Pcc[col + 1, 1])
                    far.append(not spread > (ratio * r) ** 2)  # one that is not a number: the update refuses it
            if not all(far):
                too_close = [i for i, ok in zip(scan_index, far) if not ok]
                keep = [j for j, ok in enumerate(far) if ok]
                if not keep:
                    return UpdateResult(np.zeros(0), np.zeros((0, 0)), 0.0, 0, too_close=too_close)
                rows = [i for j in keep for i in (2 * j, 2 * j + 1)]
                Hc, nu, R = Hc[rows], [nu[i] for i in rows], [R[i] for i in rows]
                obs, scan_index = [obs[j] for j in keep], [scan_index[j] for j in keep]
                k = len(obs)
        S = Hc @ Pcc @ Hc.T
        S.reshape(-1)[:: 2 * k + 1] += R

        # individual compatibility gate: Mahalanobis distance in each 2x2 diagonal block of S
        Sl = S.tolist()
        gate = cfg.gate_threshold
        ok = []
        for j in range(k):
            i = 2 * j
            a, b, d = Sl[i][i], Sl[i][i + 1], Sl[i + 1][i + 1]
            v0, v1 = nu[i], nu[i + 1]
            ok.append((d * v0 * v0 - 2.0 * b * v0 * v1 + a * v1 * v1) / (a * d - b * b) <= gate)
        accepted = [ob.landmark_id for ob, good in zip(obs, ok) if good]
        rejected = [ob.landmark_id for ob, good in zip(obs, ok) if not good]
        refused = [i for i, good in zip(scan_index, ok) if not good]
        if self._fallback is not None and len(rejected) >= max(1, len(accepted)):
            # the short-term odometry noise does not explain this scan: gate it again with the full noise
            r = self._P.r
            self._P.buf[:r, :r] += self._fallback
            self._fallback = None
            self.fallbacks += 1
            return self._stacked_update(all_obs, r_var, b_var, all_index)
        if not accepted:
            return UpdateResult(np.zeros(0), np.zeros((0, 0)), 0.0, 0, [], rejected, rejected_observations=refused,
                                too_close=too_close)
        if rejected:
            keep = [i for j, good in enumerate(ok) if good for i in (2 * j, 2 * j + 1)]
            Hc, nu, S = Hc[keep], [nu[i] for i in keep], S[np.ix_(keep, keep)]
        nu = np.array(nu)
        chol_inv = _inverse_cholesky(S)  # C^-1 (lower), S = C C^T
        white = chol_inv @ nu
        nis = float(white @ white)
        HtC = Hc.T @ chol_inv.T
        # L = P H^T C^-T (n x m, C-contiguous; one pass over Pc): K S K^T = L L^T
        L = np.matmul(Pc, HtC, out=self._gain.get(n, HtC.shape[1]))
        step = L @ white
        if not math.isfinite(float(step @ step) + nis):  # any entry of L that is not finite makes one of step so
            raise np.linalg.LinAlgError("the update is not finite")  # before anything changes
        if cfg.invariant:
            moved = self._retract(step)
        else:
            mean[:n] += step
        mean[2] = wrap_angle(mean[2])
        if cfg.joseph:
            # (I-KH) P (I-KH)^T + K R K^T = P - K PHt^T - PHt K^T + K S K^T
            #                             = P + W K^T + K W^T  with W = K S / 2 - PHt.
            K = L @ chol_inv  # P H^T S^-1
            W = 0.5 * (K @ S) - Pc @ Hc.T
            self._P.add_symmetric_outer(n, W, K, 1.0)
        else:
            self._P.add_outer(n, L, -1.0)
        if cfg.invariant:
            self._transport(moved)
        return UpdateResult(nu, S, nis, len(nu), accepted, rejected, rejected_observations=refused, too_close=too_close)

    def _retract(self, step: np.ndarray) -> np.ndarray:
        """Apply an update's correction ``step`` (standard coordinates) as the right-invariant
        EKF does: the rotation by the heading correction about the origin and the rest as the
        translation of every position with it; returns the change of each position (robot,
        then landmarks: k x 2)."""
        mean, n, r = self._mean, self._n, self._P.r
        phi = float(step[2])
        pos = np.concatenate([mean[:2], mean[r:n]]).reshape(-1, 2)
        rho = np.concatenate([step[:2], step[r:n]]).reshape(-1, 2)
        rho[:, 0] += phi * pos[:, 1]  # less the part of the step that is the rotation's
        rho[:, 1] -= phi * pos[:, 0]
        c, s = math.cos(phi), math.sin(phi)
        if abs(phi) > 1e-9:
            a, b = s / phi, (1.0 - c) / phi
        else:
            a, b = 1.0, 0.5 * phi
        new = pos @ np.array([[c, s], [-s, c]]) + rho @ np.array([[a, b], [-b, a]])
        mean[2:r] += step[2:r]  # the heading, and the turn-rate bias
        mean[:2] = new[0]
        mean[r:n] = new[1:].ravel()
        return new - pos

    def _transport(self, moved: np.ndarray) -> None:
        """Carry the covariance to the corrected estimate: the heading error moves every
        position by its lever arm about the origin, which changed with the positions, so
        ``P <- M P M^T`` with ``M = I + d e_theta^T`` (d: the change of each lever arm)."""
        n, r = self._n, self._P.r
        d = np.zeros(n)
        arm = np.stack([-moved[:, 1], moved[:, 0]], axis=1)
        d[:2] = arm[0]
        d[r:n] = arm[1:].ravel()
        col = self._P.columns(n, np.array([2]))[:, 0]
        self._P.add_symmetric_outer(n, d[:, None].copy(), (col + 0.5 * col[2] * d)[:, None], 1.0)

    # -- augmentation -------------------------------------------------------------------------
    def _add_landmark(self, ob: Observation, r_var: float, b_var: float) -> None:
        n = self._n
        self._reserve(n + 2)
        pose = self._mean[:3]
        m, gx, gz = inverse_observation(pose, (ob.range, ob.bearing))
        if self.config.first_estimate_jacobians:
            # the lever arm from the position the update was linearised at, so the landmark
            # joins the unobservable directions the robot is in
            gx[0, 2] = self._predicted_xy[1] - m[1]
            gx[1, 2] = m[0] - self._predicted_xy[0]
        robot = self._columns([])  # n x 3
        mm = gx @ robot[:3] @ gx.T + (gz * np.array(ob.variances(r_var, b_var))) @ gz.T
        if not (np.all(np.isfinite(m)) and np.all(np.isfinite(mm))):
            raise np.linalg.LinAlgError(f"landmark {ob.landmark_id} would not be finite")
        self._P.append(n, gx @ robot.T, 0.5 * (mm + mm.T))
        self._mean[n : n + 2] = m
        self._first[n : n + 2] = m
        self._slot[ob.landmark_id] = n
        self._ids.append(ob.landmark_id)
        self._n = n + 2

    def _reserve(self, size: int) -> None:
        cap = self._P.capacity
        if size <= cap:
            return
        new_cap = max(size, 2 * cap - 3)
        n = self._n
        self._P.grow(new_cap, n)
        mean = np.zeros(new_cap)
        mean[:n] = self._mean[:n]
        first = np.zeros(new_cap)
        first[:n] = self._first[:n]
        self._mean, self._first = mean, first


def _constrain_observability(H: np.ndarray, oc: np.ndarray, robot_xy, lx: np.ndarray, ly: np.ndarray) -> None:
    """The OC-EKF's observation Jacobian, in place: each observation's 2x5 block (robot x, y,
    theta and its landmark's x, y) replaced by its nearest block ``B (I - N (N^T N)^-1 N^T)`` that
    annihilates the unobservable directions ``N``: the two translations and the rotation about the
    origin, with the robot at ``robot_xy`` (where the propagation was linearised) and the landmark
    at its first estimate (lx, ly), as FEJ's propagation and initialisation keep them."""
    k = len(oc)
    rows = 2 * np.arange(k)
    N = np.zeros((k, 5, 3))
    N[:, 0, 0] = N[:, 1, 1] = N[:, 3, 0] = N[:, 4, 1] = N[:, 2, 2] = 1.0
    N[:, 0, 2], N[:, 1, 2] = -robot_xy[1], robot_xy[0]
    N[:, 3, 2], N[:, 4, 2] = -ly, lx
    B = np.empty((k, 2, 5))
    for r in range(2):
        B[:, r, :3] = H[rows + r, :3]
        B[:, r, 3] = H[rows + r, oc]
        B[:, r, 4] = H[rows + r, oc + 1]
    Nt = N.transpose(0, 2, 1)
    BN = B @ N  # (k, 2, 3)
    B -= BN @ np.linalg.solve(Nt @ N, Nt)
    for r in range(2):
        H[rows + r, :3] = B[:, r, :3]
        H[rows + r, oc] = B[:, r, 3]
        H[rows + r, oc + 1] = B[:, r, 4]


def _inverse_cholesky(S: np.ndarray) -> np.ndarray:
    """``C^-1`` for the lower Cholesky factor ``C`` of ``S`` (LAPACK directly: NumPy's wrappers
    cost more than the factorisation at scan sizes)."""
    chol, info = _dpotrf(S, lower=1, clean=1)
    if info == 0:
        inv, info = _dtrtri(chol, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError("innovation covariance is not positive definite")
    return inv


def merge_updates(a: UpdateResult, b: UpdateResult) -> UpdateResult:
    """Two updates of one scan as one result (stacked innovations, block-diagonal S)."""
    m = len(a.innovation) + len(b.innovation)
    S = np.zeros((m, m))
    S[: len(a.innovation), : len(a.innovation)] = a.S
    S[len(a.innovation) :, len(a.innovation) :] = b.S
    return UpdateResult(
        np.concatenate([a.innovation, b.innovation]),
        S,
        a.nis + b.nis,
        a.dof + b.dof,
        a.accepted + b.accepted,
        a.rejected + b.rejected,
        a.new_landmarks + b.new_landmarks,
        a.rejected_observations + b.rejected_observations,
        a.too_close + b.too_close,
    )
