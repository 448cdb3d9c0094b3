"""Full SLAM smoothing: the whole trajectory and the map re-estimated from all of a run's inputs.

The EKF is causal: its pose at time t uses only the data up to t, and every update stays
linearised where the estimate was then. After a long blind stretch the landmarks it mapped carry
the heading error of those poses, and a later loop closure corrects them only along the old
Jacobians. This is the batch relative of EKF-SLAM (GraphSLAM in Thrun, Burgard and Fox): a
maximum a-posteriori estimate of every pose and landmark at once, by Levenberg-Marquardt over

- a prior on the first pose,
- one odometry factor per control, ``x_k = f(x_{k-1}, u_k)`` with the filter's own process
  noise (control noise through ``F_u``, plus the optional additive pose noise),
- one range-bearing factor per sighting,

relinearised at every iteration, each step a sparse LU of the whole (symmetric positive definite)
system. The pose chain is block tridiagonal, so the marginal covariances of every pose and
landmark come out exactly from a banded Cholesky of the poses and a Schur complement on the
landmarks (linear in the trajectory length).

Most nodes see nothing: between two scans there are tens of controls. By default the problem is
solved on keyframes (the nodes with sightings), the odometry between them composed into one
factor each with its exactly propagated covariance; the nodes between are then the odometry
chain's conditional mean given the two keyframes around them. The keyframes' marginals come from
the keyframe problem's system at its solution, and each node between has the chain's conditional
covariance given its two keyframes plus their joint covariance carried through the bridge.

Sightings whose residual exceeds the chi-square gate at the solution are outliers: they are left
out and the problem solved again, until the set stops changing.
"""

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_solve_banded, cholesky, cholesky_banded, solve_triangular
from scipy.sparse import bmat, coo_matrix, csr_matrix, issparse
from scipy.sparse.linalg import splu

from slamcore.angles import wrap_angles
from slamcore.consistency import chi2_quantile
from slamcore.models import (
    motion_increment,
    motion_jacobian_entries,
    propagate_pose_covariance,
    range_bearing_jacobian,
)

# Per-step floor of the odometry noise: a unicycle step's control noise is rank 2 (no sideways
# motion at all, nothing at all while stopped), which an information matrix cannot invert.
# ``SLIP`` of the along-track sigma is allowed sideways (wheels do slip), and ``MIN_STD``
# (a micrometre, a microradian) bounds the information of the near-zero-length steps that splitting
# odometry at sighting times creates. Without the sideways term the problem is so ill-conditioned
# that Levenberg-Marquardt stalls far from the minimum (MRCLAM robot 5: 0.157 m instead of 0.080);
# at 0.1 and 0.3 the results agree to 2 mm.
SLIP = 0.1
MIN_STD = 1e-6
# A landmark whose every sighting is gated out would leave the system singular: each landmark has
# a prior this wide (a kilometre) at its starting estimate, which changes nothing else measurably.
LANDMARK_PRIOR_STD = 1e3
# Keyframes: every node with sightings, and at least every this many controls. A composed factor
# is the odometry linearised once, at its own mean; over a long blind stretch that bends under the
# solution, that costs accuracy (MRCLAM 6 robot 2: 4 mm of aligned ATE with no extra keyframes,
# none at 100 controls, 1.5 s of driving).
KEYFRAME_EVERY = 100
SPARSE_STEP_ABOVE = 64  # landmark coordinates beyond which a step is a sparse LU (see solve_step)


@dataclass(frozen=True)
class Controls:
    """N controls in input order; each moves the robot from pose node k to node k + 1."""

    v: np.ndarray
    omega: np.ndarray
    dt: np.ndarray
    v_std: np.ndarray
    omega_std: np.ndarray


@dataclass(frozen=True)
class Sightings:
    """M range-bearing sightings: each from pose node ``node`` of landmark ``landmark_id``."""

    node: np.ndarray
    landmark_id: np.ndarray
    range: np.ndarray
    bearing: np.ndarray
    range_std: np.ndarray
    bearing_std: np.ndarray


@dataclass
class SmoothedRun:
    poses: np.ndarray  # (N + 1, 3)
    pose_covs: np.ndarray  # (N + 1, 3, 3) marginal covariances
    landmark_ids: list[int]
    landmarks: np.ndarray  # (L, 2)
    landmark_covs: np.ndarray  # (L, 2, 2) marginal covariances
    outliers: np.ndarray  # (M,) bool: sightings left out
    chi2: np.ndarray  # (M,) normalised squared residual of each sighting at the solution
    end_cov: np.ndarray  # (3 + 2L, 3 + 2L) joint covariance of the last pose and the landmarks, in that order
    iterations: int
    converged: bool  # False: an iteration limit was hit, no step lowered the cost, or the gated set kept changing
    cost: float  # final sum of squared normalised residuals (inliers)
    initial_cost: float  # of the initial guess, with every sighting


def _t(m: np.ndarray) -> np.ndarray:
    """Transpose of each matrix of a stack."""
    return np.transpose(m, (0, 2, 1))


def _apply(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Each matrix of a stack times its vector: (n, i, j) x (n, j) -> (n, i)."""
    return (m @ v[:, :, None])[:, :, 0]


def step_covariance(controls: Controls, pose_noise_std=None) -> np.ndarray:
    """Covariance (N, 3, 3) of each control's step, in the frame of the pose it starts from (so it
    does not depend on the estimate): the control noise through ``F_u`` (the filter's
    :func:`slamcore.models.propagate_pose_covariance` from a zero covariance), the floor above
    and the optional additive pose noise (taken as the same in every direction)."""
    c = controls
    _, _, *fu = motion_jacobian_entries(0.0, c.v, c.omega, c.dt)
    pose_var = None if pose_noise_std is None else np.square(np.asarray(pose_noise_std, dtype=float))
    q = np.array(propagate_pose_covariance([[0.0] * 3] * 3, 0.0, 0.0, fu, c.dt, c.v_std ** 2, c.omega_std ** 2,
                                           pose_var), dtype=float)
    xy = np.square(SLIP * c.v_std * c.dt) + MIN_STD ** 2
    q[0, 0] += xy
    q[1, 1] += xy
    q[2, 2] += MIN_STD ** 2
    return np.moveaxis(q, -1, 0)


def odometry_information(controls: Controls, pose_noise_std=None, step_cov: np.ndarray | None = None) -> np.ndarray:
    """Inverse covariance (N, 3, 3) of each odometry residual (``step_cov``, by default
    :func:`step_covariance`)."""
    return _inverse_spd(step_covariance(controls, pose_noise_std) if step_cov is None else step_cov)


def _inverse_spd(m: np.ndarray) -> np.ndarray:
    """Inverses of symmetric positive definite 3 x 3 matrices (n, 3, 3), through their Cholesky
    factors written out entry by entry (stable, and many times faster than a stacked LAPACK call)."""
    a = _entries(m)
    l00 = np.sqrt(a[0, 0])
    l10, l20 = a[1, 0] / l00, a[2, 0] / l00
    l11 = np.sqrt(a[1, 1] - l10 * l10)
    l21 = (a[2, 1] - l20 * l10) / l11
    l22 = np.sqrt(a[2, 2] - l20 * l20 - l21 * l21)
    i00, i11, i22 = 1.0 / l00, 1.0 / l11, 1.0 / l22  # L^-1, lower triangular
    i10 = -l10 * i00 * i11
    i21 = -l21 * i11 * i22
    i20 = -(l20 * i00 + l21 * i10) * i22
    d01, d02, d12 = i10 * i11 + i20 * i21, i20 * i22, i21 * i22  # m^-1 = L^-T L^-1
    out = np.array([[i00 * i00 + i10 * i10 + i20 * i20, d01, d02], [d01, i11 * i11 + i21 * i21, d12],
                    [d02, d12, i22 * i22]])
    return np.moveaxis(out, -1, 0)


def keyframe_odometry(controls: Controls, keys: np.ndarray, pose_noise_std=None) -> tuple[np.ndarray, np.ndarray]:
    """The controls between consecutive key nodes ``keys`` (increasing pose-node indices, the
    first 0 and the last N) composed into one relative pose each, in the frame of the key node
    it starts from, with its covariance propagated exactly (to first order, as the filter does
    step by step): returns increments (K-1, 3) and covariances (K-1, 3, 3)."""
    return _Chain(controls, keys, pose_noise_std).factors()


def keyframe_nodes(n_nodes: int, sighting_nodes: np.ndarray) -> np.ndarray:
    """The nodes the keyframe problem solves for (sorted): the first and the last, every node
    with a sighting, and one every ``KEYFRAME_EVERY`` controls."""
    keys = np.unique(np.concatenate([[0, n_nodes - 1], sighting_nodes])).astype(int)
    if KEYFRAME_EVERY:
        keys = np.unique(np.concatenate([keys, np.arange(0, n_nodes, KEYFRAME_EVERY)]))
    return keys


class _Chain:
    """The odometry between key nodes, to first order. With node j's pose relative to its
    segment's start key a, (p_j, theta_j), a step i's noise Q_i reaches node j through ``G_i =
    [[R(theta_i), J (p_j - p_(i+1))], [0, 0, 1]]`` (J: a quarter turn), so the covariance of
    nodes j and k (both after step i) is sum_i G_i(j) Q_i G_i(k)^T. Writing G_i(j) = M_i + u_j
    e_3^T with u_j = (J p_j, 0), that is three running sums per segment (of M Q M^T, M Q e_3 and
    Q_33), all vectorised over the steps. Per-step quantities are kept as (3, 3, steps) and (3,
    steps) arrays (:func:`_entries`), one vector operation per matrix entry: stacked 3 x 3
    products in NumPy cost several times as much."""

    def __init__(self, controls: Controls, keys: np.ndarray, pose_noise_std=None, at: np.ndarray | None = None,
                 step_cov: np.ndarray | None = None):
        """The chain linearised along its own dead reckoning from each key, or ``at`` the given
        poses of every node (N+1, 3), where a full problem's odometry factors would be;
        ``step_cov``: :func:`step_covariance` of the controls, if already at hand."""
        self.keys = np.asarray(keys, dtype=int)
        q = _entries(step_covariance(controls, pose_noise_std) if step_cov is None else step_cov)
        if at is None:
            at = dead_reckoning(np.stack(motion_increment(controls.v, controls.omega, controls.dt), 1))
        before, self.after = segment_poses(np.asarray(at, dtype=float), self.keys)
        self.after[:, 2] = wrap_angles(self.after[:, 2])
        th, px, py = before[:, 2], self.after[:, 0], self.after[:, 1]
        c, s, zero = np.cos(th), np.sin(th), np.zeros(len(th))
        mq = _mul(np.array([[c, -s, py], [s, c, -px], [zero, zero, zero + 1.0]]), q)  # M Q; M's last row is e_3
        mqm = np.array([[mq[i, 0] * c - mq[i, 1] * s + mq[i, 2] * py, mq[i, 0] * s + mq[i, 1] * c - mq[i, 2] * px,
                         mq[i, 2]] for i in range(3)])  # (M Q) M^T
        self.seg = np.repeat(np.arange(len(self.keys) - 1), np.diff(self.keys))  # the segment of each step
        self.s1, self.s2, self.s3 = (self._segment_sums(x) for x in (mqm, mq[:, 2], q[2, 2]))
        self.u = np.array([-py, px, zero])  # u_j of each step's end node
        self.last = self.keys[1:] - 1  # each segment's last step, whose end is the segment's end key
        self.u_end = self.u[:, self.last][:, self.seg]  # u of each step's segment end key

    def _segment_sums(self, x: np.ndarray) -> np.ndarray:
        """Running sums of x (..., steps) over each segment's steps up to and including each step:
        one running sum, less each segment's total at the next one's start, so that it stays at
        a segment's size (a difference of two sums over the whole run loses digits that the
        stiff directions of a standing robot's steps need)."""
        x = x.copy()
        x[..., self.keys[1:-1]] -= np.add.reduceat(x, self.keys[:-1], axis=-1)[..., :-1]
        return np.cumsum(x, axis=-1)

    def _covariances(self, steps: np.ndarray | None = None, end: bool = False) -> np.ndarray:
        """For the nodes at the end of ``steps`` (default all) (3, 3, len(steps)): the covariance
        of each with itself, or (``end``) with its segment's end key, in the segment's start frame."""
        steps = slice(None) if steps is None else steps
        s1, s2, s3, uj = self.s1[..., steps], self.s2[:, steps], self.s3[steps], self.u[:, steps]
        uk = self.u_end[:, steps] if end else uj
        return s1 + s2[:, None] * uk[None] + uj[:, None] * (s2 + s3 * uk)[None]

    def _end_covariances(self) -> np.ndarray:
        """Each segment's end key's covariance (segments, 3, 3), in the segment's start frame."""
        own = np.moveaxis(self._covariances(self.last), -1, 0)
        return 0.5 * (own + _t(own))

    def factors(self) -> tuple[np.ndarray, np.ndarray]:
        """Each segment composed into one factor: its end key's relative pose and covariance."""
        return self.after[self.last], self._end_covariances()

    def _given_keys(self, key_poses: np.ndarray):
        """The end key's relative pose per segment (observed in its start key's frame), the
        inverse of its covariance in the chain, and each node's relative pose (N, 3) given both
        keys (the chain's conditional mean: the dead reckoning plus C_jb C_bb^-1 times the end's
        mismatch)."""
        a, b = key_poses[:-1], key_poses[1:]
        ca, sa = np.cos(a[:, 2]), np.sin(a[:, 2])
        d = b[:, :2] - a[:, :2]
        observed = np.stack([ca * d[:, 0] + sa * d[:, 1], -sa * d[:, 0] + ca * d[:, 1], b[:, 2] - a[:, 2]], 1)
        miss = observed - self.after[self.last]
        miss[:, 2] = wrap_angles(miss[:, 2])
        end_inv = np.linalg.inv(self._end_covariances())
        w = _apply(end_inv, miss)[self.seg].T  # C_bb^-1 miss, per step (3, N)
        # C_jb w, with C_jb = s1 + s2 u_b^T + u_j (s2 + s3 u_b)^T
        s1, s2, s3, uj = self.s1, self.s2, self.s3, self.u
        ub_w = np.einsum("in,in->n", self.u_end, w)
        shift = np.einsum("ikn,kn->in", s1, w) + s2 * ub_w + uj * (np.einsum("in,in->n", s2, w) + s3 * ub_w)
        return observed, end_inv, self.after + shift.T

    def bridge(self, key_poses: np.ndarray) -> np.ndarray:
        """Every node's pose (N+1, 3) given the key poses: the mean of the odometry chain between
        each two keys conditioned on both (to first order): the odometry integrated from the
        start key, plus its covariance with the end key times the end's mismatch."""
        keys, seg = self.keys, self.seg
        rel = self._given_keys(key_poses)[-1]
        start = key_poses[seg]
        c, s = np.cos(start[:, 2]), np.sin(start[:, 2])
        out = np.empty((len(seg) + 1, 3))
        out[0] = key_poses[0]
        out[1:] = np.stack([start[:, 0] + c * rel[:, 0] - s * rel[:, 1], start[:, 1] + s * rel[:, 0] + c * rel[:, 1],
                            wrap_angles(start[:, 2] + rel[:, 2])], 1)
        out[keys] = key_poses
        return out

    def marginals(self, key_poses: np.ndarray, key_covs: np.ndarray, key_cross: np.ndarray) -> np.ndarray:
        """Every node's marginal covariance (N+1, 3, 3) from the keys' (``key_covs``, and
        ``key_cross`` [k] = Cov(key k, key k+1)).

        A node between keys a and b is the bridge x_j = a (+) rel_j(a, b): its covariance is the
        chain's conditional covariance given both, C_j - D_j B^-1 D_j^T (C_j its own, D_j its
        covariance with b's relative pose, B b's), rotated into the world, plus M K M^T with K
        the keys' joint covariance and M = [L_j + R G O_a, R G O_b] the bridge's Jacobian (R =
        R(theta_a), L_j the lever of a (+) rel at fixed rel, G = D_j B^-1, O_a and O_b the
        Jacobians of b's relative pose). With L_j = R L'_j R^T, L'_j = I + l_j e_3^T and l_j =
        J rel_j, that is R (C_j + D_j W D_j^T + L'_j K'_aa L'_j^T + L'_j V D_j^T + (L'_j V
        D_j^T)^T) R^T, where per segment W = B^-1 (O K O^T) B^-1 - B^-1, V = R^T (K_aa O_a^T +
        K_ab O_b^T) B^-1 and K'_aa = R^T K_aa R: a few 3 x 3 products per node."""
        keys, seg = self.keys, self.seg
        observed, end_inv, rel = self._given_keys(key_poses)
        th = key_poses[:-1, 2]
        c, s = np.cos(th), np.sin(th)
        zero, one = np.zeros(len(th)), np.ones(len(th))
        ra = np.stack([np.stack([c, -s, zero], 1), np.stack([s, c, zero], 1), np.stack([zero, zero, one], 1)], 1)
        ox, oy = observed[:, 0], observed[:, 1]
        # d observed / d a and d observed / d b (observed: b in a's frame), per segment
        obs_a = np.stack([np.stack([-c, -s, oy], 1), np.stack([s, -c, -ox], 1), np.stack([zero, zero, -one], 1)], 1)
        obs_b = _t(ra)
        kaa, kbb, kab = key_covs[:-1], key_covs[1:], key_cross
        koa = kaa @ _t(obs_a) + kab @ _t(obs_b)  # [K_aa K_ab] O^T
        oko = obs_a @ koa + obs_b @ (_t(kab) @ _t(obs_a) + kbb @ _t(obs_b))  # O K O^T
        w = end_inv @ oko @ end_inv - end_inv
        v = _t(ra) @ koa @ end_inv
        k_aa = _t(ra) @ kaa @ ra
        # per node after a step: C_j + D W D^T + L' K'_aa L'^T + L' V D^T + (L' V D^T)^T
        with_end = self._covariances(end=True)
        w, v, k_aa = (_entries(x)[..., seg] for x in (w, v, k_aa))
        lev = np.array([-rel[:, 1], rel[:, 0], np.zeros(len(seg))])  # l = J rel
        lvd = _mul(v, with_end, transpose_b=True)
        lvd[:2] += lev[:2, None] * lvd[2][None]
        k3 = k_aa[:, 2]
        lkl = k_aa + lev[:, None] * (k3 + k_aa[2, 2] * lev)[None] + k3[:, None] * lev[None]  # L' K'_aa L'^T
        inner = self._covariances() + _mul(_mul(with_end, w), with_end, transpose_b=True) + 2.0 * lvd + lkl
        inner = 0.5 * (inner + inner.transpose(1, 0, 2))  # lvd's part: L' V D^T + (L' V D^T)^T
        out = np.empty((len(seg) + 1, 3, 3))
        out[0] = key_covs[0]
        out[1:] = np.moveaxis(_rotated(inner, c[seg], s[seg]), -1, 0)
        out[keys] = key_covs
        return out


def _rotated(m: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """R m R^T for symmetric (3, 3, n) m and R = blockdiag([[c, -s], [s, c]], 1), entry by entry."""
    (a, b, e), (_, d, f), (_, _, g) = m
    ra0, ra1 = c * a - s * b, c * b - s * d  # first row of R m's upper left block
    rb0, rb1 = s * a + c * b, s * b + c * d  # its second row
    x01, x02, x12 = ra0 * s + ra1 * c, c * e - s * f, s * e + c * f
    return np.array([[ra0 * c - ra1 * s, x01, x02], [x01, rb0 * s + rb1 * c, x12], [x02, x12, g]])


def _entries(m: np.ndarray) -> np.ndarray:
    """Stacked matrices (n, 3, 3) as (3, 3, n): each entry a contiguous vector."""
    return np.ascontiguousarray(np.moveaxis(m, 0, -1))


def _mul(a: np.ndarray, b: np.ndarray, transpose_b: bool = False) -> np.ndarray:
    """Products a_k b_k (or a_k b_k^T) of (3, 3, n) stacks, entry by entry."""
    bt = b.transpose(1, 0, 2) if transpose_b else b
    return np.array([[a[i, 0] * bt[0, k] + a[i, 1] * bt[1, k] + a[i, 2] * bt[2, k] for k in range(3)]
                     for i in range(3)])


def dead_reckoning(increments: np.ndarray) -> np.ndarray:
    """The poses (N+1, 3) the increments (N, 3) compose to from the origin (headings not wrapped)."""
    dx, dy, dth = increments.T
    heading = np.concatenate([[0.0], np.cumsum(dth)])
    c, s = np.cos(heading[:-1]), np.sin(heading[:-1])
    pos = np.concatenate([np.zeros((1, 2)), np.cumsum(np.stack([c * dx - s * dy, s * dx + c * dy], 1), 0)])
    return np.concatenate([pos, heading[:, None]], 1)


def segment_poses(poses: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each step, the poses (N, 3) of the node it starts from and of the node it ends at, in
    the frame of the key its segment starts from (headings not wrapped), given every node's pose."""
    start = poses[keys[np.repeat(np.arange(len(keys) - 1), np.diff(keys))]]  # each step's segment start
    ca, sa = np.cos(start[:, 2]), np.sin(start[:, 2])

    def local(nodes):
        d = poses[nodes, :2] - start[:, :2]
        return np.stack([ca * d[:, 0] + sa * d[:, 1], -sa * d[:, 0] + ca * d[:, 1], poses[nodes, 2] - start[:, 2]], 1)

    steps = np.arange(len(poses) - 1)
    return local(steps), local(steps + 1)


class Problem:
    """Residuals, cost and the Gauss-Newton system of one smoothing problem."""

    def __init__(self, prior_pose, prior_std, controls: Controls | None, sightings: Sightings, landmark_ids,
                 landmark_prior, increments: np.ndarray | None = None):
        """Odometry factors from ``controls`` (one per control), or given as relative poses
        ``increments`` (N, 3) in the frame of the pose each starts from (keyframe factors)."""
        self.prior = np.asarray(prior_pose, dtype=float)
        self.prior_w = 1.0 / np.square(np.asarray(prior_std, dtype=float))
        self.u = controls
        self.increments = (np.stack(motion_increment(controls.v, controls.omega, controls.dt), 1)
                           if increments is None else np.asarray(increments, dtype=float))
        self.ids = list(landmark_ids)
        self.lm_prior = np.array(landmark_prior, dtype=float).reshape(-1, 2)
        self.lm_prior_w = LANDMARK_PRIOR_STD ** -2
        slot = {lid: i for i, lid in enumerate(self.ids)}
        self.z = sightings
        self.lm = np.array([slot[int(i)] for i in sightings.landmark_id], dtype=int)
        self.rw = np.stack([1.0 / sightings.range_std ** 2, 1.0 / sightings.bearing_std ** 2], axis=1)
        self.n = len(self.increments) + 1
        self.active = np.ones(len(self.lm), dtype=bool)
        self.huber: float | None = None  # chi-square where the Huber loss turns linear, or None

    # -- residuals ---------------------------------------------------------------------------
    def _prior(self, poses):
        e = poses[0] - self.prior
        e[2] = wrap_angles(e[2:3])[0]
        return e

    def _odometry(self, poses):
        """Residuals of ``x_k`` against ``f(x_{k-1}, u_k)`` in the frame of ``x_{k-1}``, with
        what their Jacobians need: (N, 3) residuals, cos and sin of the start heading, the step."""
        prev = poses[:-1]
        c, s = np.cos(prev[:, 2]), np.sin(prev[:, 2])
        step = poses[1:, :2] - prev[:, :2]
        dx, dy, dth = self.increments.T
        e = np.stack([c * step[:, 0] + s * step[:, 1] - dx,
                      -s * step[:, 0] + c * step[:, 1] - dy,
                      wrap_angles(poses[1:, 2] - prev[:, 2] - dth)], axis=1)
        return e, c, s, step

    def _observation(self, poses, landmarks):
        p = poses[self.z.node]
        d = landmarks[self.lm] - p[:, :2]
        q = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
        r = np.sqrt(q)
        e = np.stack([r - self.z.range, wrap_angles(np.arctan2(d[:, 1], d[:, 0]) - p[:, 2] - self.z.bearing)], 1)
        return e, d, q, r

    def sighting_chi2(self, poses, landmarks) -> np.ndarray:
        e, *_ = self._observation(poses, landmarks)
        return np.einsum("ij,ij->i", e * self.rw, e)

    def cost(self, poses, landmarks, w_odom) -> float:
        e0 = self._prior(poses)
        eo, *_ = self._odometry(poses)
        chi = self.sighting_chi2(poses, landmarks)
        chi = chi[self.active]
        if self.huber is not None:
            k2 = self.huber
            chi = np.where(chi <= k2, chi, 2.0 * np.sqrt(k2 * chi) - k2)
        el = landmarks - self.lm_prior
        return float(e0 @ (self.prior_w * e0) + np.sum(eo * _apply(w_odom, eo)) + chi.sum()
                     + self.lm_prior_w * np.sum(el * el))

    # -- normal equations --------------------------------------------------------------------
    def system(self, poses, landmarks, w_odom):
        """H = [[A, B], [B^T, C]] (A block tridiagonal over poses) and the gradient side (b_p, b_l)."""
        n, nl = self.n, len(self.ids)
        eo, c, s, step = self._odometry(poses)
        diag = np.zeros((n, 3, 3))
        bp = np.zeros((n, 3))
        diag[0] += np.diag(self.prior_w)
        bp[0] -= self.prior_w * self._prior(poses)
        m = len(c)
        j_next = np.zeros((m, 3, 3))  # d e / d x_k
        j_next[:, 0, 0], j_next[:, 0, 1], j_next[:, 1, 0], j_next[:, 1, 1] = c, s, -s, c
        j_next[:, 2, 2] = 1.0
        j_prev = -j_next  # d e / d x_{k-1}, plus the rotation of the frame with its heading
        j_prev[:, 0, 2] = -s * step[:, 0] + c * step[:, 1]
        j_prev[:, 1, 2] = -c * step[:, 0] - s * step[:, 1]
        wn = w_odom @ j_next
        wp = w_odom @ j_prev
        diag[1:] += _t(j_next) @ wn
        diag[:-1] += _t(j_prev) @ wp
        upper = _t(j_prev) @ wn  # A[k-1, k]
        we = _apply(w_odom, eo)
        bp[1:] -= _apply(_t(j_next), we)
        bp[:-1] -= _apply(_t(j_prev), we)
        # sightings
        act = self.active
        e, d, q, r = self._observation(poses, landmarks)
        e, d, q, r = e[act], d[act], q[act], r[act]
        node, lm, rw = self.z.node[act], self.lm[act], self.rw[act]
        if self.huber is not None:  # iteratively reweighted: the Huber weight at this residual
            chi = np.einsum("ij,ij->i", e * rw, e)
            rw = rw * np.minimum(1.0, np.sqrt(self.huber / np.maximum(chi, 1e-300)))[:, None]
        k = len(node)
        hm = range_bearing_jacobian(d)
        hx = np.zeros((k, 2, 3))
        hx[:, :, :2] = -hm
        hx[:, 1, 2] = -1.0
        rhx = rw[:, :, None] * hx
        rhm = rw[:, :, None] * hm
        np.add.at(diag, node, _t(hx) @ rhx)
        np.add.at(bp, node, -_apply(_t(hx), rw * e))
        C = np.zeros((nl, 2, nl, 2))
        cblocks = np.zeros((nl, 2, 2))
        cblocks[:, 0, 0] = cblocks[:, 1, 1] = self.lm_prior_w
        np.add.at(cblocks, lm, _t(hm) @ rhm)
        C[np.arange(nl), :, np.arange(nl), :] = cblocks
        bl = -self.lm_prior_w * (landmarks - self.lm_prior)
        np.add.at(bl, lm, -_apply(_t(hm), rw * e))
        # B is sparse (a sighting couples one pose and one landmark): kept so, its products are too
        rows = (3 * node)[:, None, None] + np.arange(3)[None, :, None] + np.zeros((1, 1, 2), dtype=int)
        cols = (2 * lm)[:, None, None] + np.zeros((1, 3, 1), dtype=int) + np.arange(2)[None, None, :]
        B = csr_matrix(((_t(hx) @ rhm).ravel(), (rows.ravel(), cols.ravel())), shape=(3 * n, 2 * nl))
        return diag, upper, bp, B, C.reshape(2 * nl, 2 * nl), bl


def _banded(diag: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Lower banded storage (6 rows) of the block tridiagonal matrix with these 3x3 blocks."""
    n = len(diag)
    ab = np.zeros((6, 3 * n))
    for i in range(3):
        for j in range(i + 1):
            ab[i - j, 3 * np.arange(n) + j] = diag[:, i, j]
    # A[k+1, k] = upper[k]^T: element (3(k+1) + i, 3k + j) = upper[k][j, i]
    for i in range(3):
        for j in range(3):
            ab[3 + i - j, 3 * np.arange(n - 1) + j] = upper[:, j, i]
    return ab


def solve_step(diag, upper, bp, B, C, bl) -> tuple[np.ndarray, np.ndarray]:
    """The Gauss-Newton step (poses (n, 3), landmarks (L, 2)). The Schur complement of
    :func:`solve_normal_equations` solves A Y = B for as many right-hand sides as there are
    landmark coordinates: the fastest way with few landmarks (MRCLAM: 30), and what dominates
    each iteration with many (Victoria Park: 302). Beyond ``SPARSE_STEP_ABOVE`` coordinates the
    step is a sparse LU of the whole system instead, whose cost follows the sightings."""
    n, m = len(diag), C.shape[0]
    if m <= SPARSE_STEP_ABOVE:
        dp, dl, _ = solve_normal_equations(diag, upper, bp, B, C, bl)
        return dp, dl
    r = np.arange(n)
    blk = (3 * r)[:, None, None] + np.zeros((1, 3, 3), dtype=int)
    i3, j3 = np.arange(3)[None, :, None], np.arange(3)[None, None, :]
    nxt = blk[:-1] + 3
    rows = np.concatenate([(blk + i3).ravel(), (blk[:-1] + i3).ravel(), (nxt + j3).ravel()])
    cols = np.concatenate([(blk + j3).ravel(), (nxt + j3).ravel(), (blk[:-1] + i3).ravel()])
    vals = np.concatenate([diag.ravel(), upper.ravel(), upper.ravel()])
    A = coo_matrix((vals, (rows, cols)), shape=(3 * n, 3 * n))
    H = bmat([[A, B], [B.T, csr_matrix(C)]], format="csc") if m else A.tocsc()
    # symmetric positive definite: minimum degree on its pattern, pivots on the diagonal
    lu = splu(H, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    x = lu.solve(np.concatenate([bp.ravel(), bl.ravel()]))
    return x[:3 * n].reshape(-1, 3), x[3 * n:].reshape(-1, 2)


def solve_normal_equations(diag, upper, bp, B, C, bl):
    """The Gauss-Newton step by the Schur complement on the landmarks; also what the marginals need."""
    chol = cholesky_banded(_banded(diag, upper), lower=True, check_finite=False)
    Bd = B.toarray() if issparse(B) else B
    Y = cho_solve_banded((chol, True), Bd, check_finite=False) if B.shape[1] else Bd  # A^-1 B (dense)
    y = cho_solve_banded((chol, True), bp.ravel(), check_finite=False)
    S = C - B.T @ Y  # sparse times dense: the cost of the sightings, not of poses x landmarks
    dl = np.linalg.solve(S, bl.ravel() - B.T @ y) if len(S) else np.zeros(0)
    dp = y - Y @ dl
    return dp.reshape(-1, 3), dl.reshape(-1, 2), (chol, Y, S)


def marginal_covariances(diag, upper, chol, Y, S, cross: bool = False):
    """Marginal covariances: pose blocks of H^-1 and the landmark blocks (S^-1); with ``cross``
    also the blocks H^-1[k, k+1] of consecutive poses (n - 1, 3, 3), after the other two."""
    n = len(diag)
    # diagonal blocks of the banded Cholesky factor: L_kk L_kk^T = D_k of block elimination
    lkk = np.zeros((n, 3, 3))
    for i in range(3):
        for j in range(i + 1):
            lkk[:, i, j] = chol[i - j, 3 * np.arange(n) + j]
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    linv = np.linalg.solve(lkk, eye)
    dinv = np.transpose(linv, (0, 2, 1)) @ linv
    gain = dinv[:-1] @ upper  # D_k^-1 A[k, k+1]
    sigma = np.empty((n, 3, 3))
    sigma[-1] = dinv[-1]
    for k in range(n - 2, -1, -1):
        sigma[k] = dinv[k] + gain[k] @ sigma[k + 1] @ gain[k].T
    between = -gain @ sigma[1:] if cross else None  # A^-1[k, k+1] = -D_k^-1 A[k, k+1] A^-1[k+1, k+1]
    if len(S):
        # Y S^-1 Y^T = W W^T with W = Y Ls^-T (S = Ls Ls^T): one triangular solve, half the work
        # of forming Y S^-1, and each pose's block is then a product of its 3 rows of W
        ls = cholesky(S, lower=True, check_finite=False)
        W = solve_triangular(ls, Y.T, lower=True, check_finite=False).T.reshape(n, 3, -1)
        sigma += W @ _t(W)
        if cross:
            between += W[:-1] @ _t(W[1:])
        g = solve_triangular(ls, np.eye(len(S)), lower=True, check_finite=False).T  # Ls^-T: S^-1 = g g^T
        rows = g.reshape(-1, 2, len(S))  # two rows of g per landmark
        lm_covs = rows @ _t(rows)
    else:
        lm_covs = np.zeros((0, 2, 2))
    sigma = 0.5 * (sigma + np.transpose(sigma, (0, 2, 1)))
    return (sigma, lm_covs, between) if cross else (sigma, lm_covs)


def _end_covariance(last_cov: np.ndarray, Y: np.ndarray, S: np.ndarray) -> np.ndarray:
    """The joint covariance of the last pose and the landmarks from the Schur complement at the
    solution (H = [[A, B], [B^T, C]], Y = A^-1 B, S = C - B^T Y): the landmarks' block is S^-1,
    theirs with the last pose -Y_last S^-1, and the pose's own its marginal ``last_cov``."""
    m = len(S)
    out = np.zeros((3 + m, 3 + m))
    out[:3, :3] = last_cov
    if m:
        s_inv = np.linalg.inv(S)
        s_inv = 0.5 * (s_inv + s_inv.T)
        cross = -Y[-3:] @ s_inv
        out[:3, 3:], out[3:, :3], out[3:, 3:] = cross, cross.T, s_inv
    return out


def smooth(prior_pose, prior_std, controls: Controls, sightings: Sightings, init_poses, init_landmarks: dict,
           pose_noise_std=None, gate_prob: float | None = 0.999, trusted=None, max_iterations: int = 100,
           max_gate_rounds: int = 5, on_iteration=None, keyframes: bool = True,
           relative_decrease: float = 1e-6) -> SmoothedRun:
    """The MAP trajectory and map, from ``init_poses`` (N + 1, 3) and ``init_landmarks`` {id: xy}
    (every sighted id must be there), with marginal covariances. ``trusted`` (M,) marks the
    sightings to solve with first (for example those the filter's gate accepted; default all);
    the gate then decides on every sighting at each solution. ``on_iteration(count, cost)``, if
    given, is called after every iteration (for progress). Each Levenberg-Marquardt run stops
    once a step lowers the cost by at most ``relative_decrease`` of it.

    With ``keyframes`` the problem is first solved on the nodes that have sightings (and the first
    and last), the odometry between them composed into one factor each (:func:`keyframe_odometry`):
    the same information about those nodes to first order, in a problem as many times smaller as
    there are controls per scan. The other nodes are then the odometry chain's conditional mean
    given the solved key nodes around them, and their marginals the chain's conditional
    covariance plus the two key nodes' joint marginal carried through that mean
    (:meth:`_Chain.marginals`)."""
    ids = sorted(init_landmarks)
    landmarks = np.array([init_landmarks[i] for i in ids], dtype=float).reshape(-1, 2)
    prob = Problem(prior_pose, prior_std, controls, sightings, ids, landmarks)
    if trusted is not None:
        prob.active = np.asarray(trusted, dtype=bool).copy()
    poses = np.array(init_poses, dtype=float)
    step_cov = step_covariance(controls, pose_noise_std)
    w_odom = odometry_information(controls, step_cov=step_cov)
    initial_cost = prob.cost(poses, landmarks, w_odom)
    gate = chi2_quantile(gate_prob) if gate_prob is not None else math.inf
    iterations = 0

    def count(cost: float) -> None:
        nonlocal iterations
        iterations += 1
        if on_iteration is not None:
            on_iteration(iterations, cost)

    if keyframes and prob.n > 2:
        keys = keyframe_nodes(prob.n, sightings.node)
        chain = _Chain(controls, keys, step_cov=step_cov)
        increments, cov = chain.factors()
        key_sightings = Sightings(np.searchsorted(keys, sightings.node), sightings.landmark_id, sightings.range,
                                  sightings.bearing, sightings.range_std, sightings.bearing_std)
        key_prob = Problem(prior_pose, prior_std, None, key_sightings, ids, landmarks, increments)
        key_prob.active = prob.active.copy()
        key_poses, landmarks, converged = _solve_gated(key_prob, poses[keys], landmarks, np.linalg.inv(cov), gate,
                                                       max_iterations, max_gate_rounds, count, relative_decrease)
        poses = chain.bridge(key_poses)
        prob.active = key_prob.active
        # the marginals where the full problem's would be taken: the chain linearised at the solution
        at_solution = _Chain(controls, keys, at=poses, step_cov=step_cov)
        diag, upper, bp, B, C, bl = key_prob.system(key_poses, landmarks, np.linalg.inv(at_solution.factors()[1]))
        *_, (chol, Y, S) = solve_normal_equations(diag, upper, bp, B, C, bl)
        key_covs, lm_covs, key_cross = marginal_covariances(diag, upper, chol, Y, S, cross=True)
        pose_covs = at_solution.marginals(key_poses, key_covs, key_cross)
        end_cov = _end_covariance(key_covs[-1], Y, S)  # the last node is a key node
    else:
        poses, landmarks, converged = _solve_gated(prob, poses, landmarks, w_odom, gate, max_iterations,
                                                   max_gate_rounds, count, relative_decrease)
        diag, upper, bp, B, C, bl = prob.system(poses, landmarks, w_odom)
        *_, (chol, Y, S) = solve_normal_equations(diag, upper, bp, B, C, bl)
        pose_covs, lm_covs = marginal_covariances(diag, upper, chol, Y, S)
        end_cov = _end_covariance(pose_covs[-1], Y, S)
    return SmoothedRun(poses, pose_covs, ids, landmarks, lm_covs, ~prob.active,
                       prob.sighting_chi2(poses, landmarks), end_cov, iterations, converged,
                       prob.cost(poses, landmarks, w_odom), initial_cost)


def _solve_gated(prob: Problem, poses, landmarks, w_odom, gate: float, max_iterations: int,
                 max_gate_rounds: int, count, relative_decrease: float):
    """Levenberg-Marquardt with the gate: first with a Huber loss from the gate on,
    so the outliers among the sightings solved with cannot hold the solution away from the
    inliers; then with the sightings inside the gate and the plain loss, until that set stops
    changing. Leaves ``prob.active`` the set solved with; returns poses, landmarks, converged."""
    if math.isfinite(gate):
        prob.huber = gate
        poses, landmarks, _ = _levenberg_marquardt(prob, poses, landmarks, w_odom, max_iterations, count,
                                                   relative_decrease)
    prob.huber = None
    active = prob.sighting_chi2(poses, landmarks) <= gate
    for _ in range(max_gate_rounds):
        prob.active = active
        poses, landmarks, converged = _levenberg_marquardt(prob, poses, landmarks, w_odom, max_iterations, count,
                                                           relative_decrease)
        active = prob.sighting_chi2(poses, landmarks) <= gate
        if np.array_equal(active, prob.active):
            return poses, landmarks, converged
    return poses, landmarks, False  # the gated set was still changing; prob.active is the one solved with


def _levenberg_marquardt(prob: Problem, poses, landmarks, w_odom, max_iterations: int, count,
                         relative_decrease: float):
    """Levenberg-Marquardt from (poses, landmarks): the solution and whether it converged;
    ``count(cost)`` after each iteration. It has converged when a step moves no coordinate by
    1e-4 or lowers the cost by at most ``relative_decrease`` of it.

    The damping scales each diagonal entry (Marquardt), and the entries of a robot standing still
    are 1e12 and more (MIN_STD): so it starts where a step is Gauss-Newton's and grows only when
    a step fails. Started at 1e-6, it held such stretches in place and the solve crawled
    (MRCLAM 6 robot 4: 21 iterations, 7 from here; GTSAM on the same problem: 5)."""
    lam = 1e-12
    cost = prob.cost(poses, landmarks, w_odom)
    it = 0
    idx = np.arange(3)
    while it < max_iterations:
        it += 1
        diag, upper, bp, B, C, bl = prob.system(poses, landmarks, w_odom)
        while True:
            damped = diag.copy()
            damped[:, idx, idx] *= 1.0 + lam
            Cd = C.copy()
            Cd[np.diag_indices_from(Cd)] *= 1.0 + lam
            dp, dl = solve_step(damped, upper, bp, B, Cd, bl)
            new_poses = poses + dp
            new_poses[:, 2] = wrap_angles(new_poses[:, 2])
            new_lms = landmarks + dl
            new_cost = prob.cost(new_poses, new_lms, w_odom)
            if new_cost <= cost:
                break
            lam *= 10.0
            if lam > 1e12:
                return poses, landmarks, False
        step = max(np.abs(dp).max(initial=0.0), np.abs(dl).max(initial=0.0))
        decrease = cost - new_cost
        poses, landmarks, cost = new_poses, new_lms, new_cost
        lam = max(lam / 10.0, 1e-12)
        count(cost)
        if step < 1e-4 or decrease <= relative_decrease * max(cost, 1.0):
            return poses, landmarks, True
    return poses, landmarks, False
