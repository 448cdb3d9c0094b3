"""FastSLAM 2.0 (Montemerlo, Thrun, Koller and Wegbreit, 2003): the particle side of the seed's
Bayes-filter recursion, for the same unicycle and range-bearing models as :mod:`slamcore.ekf`.

Each particle is a robot pose with a map of independent 2x2 landmark EKFs (stored copy-on-write
in a :class:`~slamcore.forest.LandmarkForest`). Everything is vectorised over particles.

- **Delayed sampling.** Odometry moves each particle's pose mean through the motion model and
  grows its own 3x3 pose covariance (linearised at that particle); the pose is sampled only when
  a scan needs a concrete pose, so a run of odometry steps between scans costs one draw.
- **The proposal folds in the scan** (what makes it 2.0): the pose is drawn from the Gaussian
  of the pose prior updated with all of the scan's sightings of mapped landmarks,
  ``Sigma = (Sigma_p^-1 + sum H_x^T Q^-1 H_x)^-1``, ``mu = mu_p + Sigma sum H_x^T Q^-1 nu``, with
  ``Q = H_m Sigma_m H_m^T + R``, computed in a form that holds for a singular ``Sigma_p``.
- **Importance weights** in log space: the likelihood of the scan under the prior,
  ``N(nu; 0, Q + H_x Sigma_p H_x^T)``, for the sightings fused.
- **Resampling** (low variance) only when the effective sample size falls below
  ``resample_threshold`` times the particle count.
- **Association.** Known ids first. For unknown ids each particle associates on its own (maximum
  likelihood, gated; beyond a wider gate an observation founds a new landmark), and founds,
  promotes and deletes landmarks by the same counting rules as :mod:`slamcore.mapping`.

All randomness comes from one generator seeded at construction: same inputs, same outputs.
"""

import math
from dataclasses import dataclass

import numpy as np

from slamcore.angles import wrap_angles
from slamcore.consistency import chi2_quantile
from slamcore.ekf import FilterConfig, Observation, UpdateResult, merge_updates, split_scan
from slamcore.forest import LandmarkForest
from slamcore.models import motion_increment, motion_jacobians, range_bearing_jacobian


@dataclass(frozen=True)
class ParticleConfig:
    """What the particle filter adds to :class:`FilterConfig`."""

    particles: int = 100
    seed: int = 0
    resample_threshold: float = 0.5  # resample when ESS < this x particles


@dataclass(frozen=True, kw_only=True)
class UnknownAssociation:
    """Per-particle association for observations without ids (as :class:`slamcore.mapping.MapPolicy`;
    the sensor's range and field of view have no default)."""

    min_range: float
    max_range: float
    fov: float
    gate_prob: float = 0.999
    new_landmark_gate_prob: float = 0.9999999
    promote_after: int = 3
    delete_after: int = 3
    max_landmarks: int = 5_000  # slots some particle holds: observations founding more are refused


LOG_2PI = math.log(2.0 * math.pi)


def _inv2(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse and log-determinant of a stack of 2x2 matrices (..., 2, 2)."""
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    inv = np.empty_like(a)
    inv[..., 0, 0] = a[..., 1, 1] / det
    inv[..., 1, 1] = a[..., 0, 0] / det
    inv[..., 0, 1] = -a[..., 0, 1] / det
    inv[..., 1, 0] = -a[..., 1, 0] / det
    return inv, np.log(det)


def _matvec(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``a @ v`` for stacks of matrices (..., m, n) and vectors (..., n)."""
    return (a @ v[..., None])[..., 0]


def _maha2(m: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """``nu^T m^-1 nu`` for stacks of symmetric 2x2 matrices (..., 2, 2) and 2-vectors (..., 2)."""
    a, b, d = m[..., 0, 0], m[..., 0, 1], m[..., 1, 1]
    x, y = nu[..., 0], nu[..., 1]
    return (d * x * x - 2.0 * b * x * y + a * y * y) / (a * d - b * b)


def _diagonal_blocks(m: np.ndarray, k: int) -> np.ndarray:
    """The k 2x2 diagonal blocks (P, k, 2, 2) of a stack of (P, 2k, 2k) matrices."""
    diag = np.arange(k)
    return np.moveaxis(m.reshape(len(m), k, 2, k, 2)[:, diag, :, diag, :], 0, 1)


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def _sqrt_psd(cov: np.ndarray) -> np.ndarray:
    """A square root ``L`` (``L L^T = cov``) of each positive semi-definite matrix of a stack;
    exact zero for a zero covariance (a noise-free particle is not perturbed)."""
    w, v = np.linalg.eigh(cov)
    return v * np.sqrt(np.clip(w, 0.0, None))[..., None, :]


class _Sightings:
    """Predicted sightings of one landmark per (particle, observation) pair, at given poses."""

    def __init__(self, poses: np.ndarray, lm_mean: np.ndarray, z: np.ndarray):
        """``poses`` (P, 3); ``lm_mean`` (P, k, 2); ``z`` (k, 2) observed (range, bearing)."""
        d = lm_mean - poses[:, None, :2]
        shape = d.shape[:2]
        self.hm = range_bearing_jacobian(d.reshape(-1, 2)).reshape(*shape, 2, 2)
        zhat_b = np.arctan2(d[..., 1], d[..., 0]) - poses[:, None, 2]
        self.nu = np.empty(d.shape)
        self.nu[..., 0] = z[:, 0] - np.hypot(d[..., 0], d[..., 1])
        self.nu[..., 1] = wrap_angles(z[:, 1] - zhat_b)

    def subset(self, cols: np.ndarray) -> "_Sightings":
        out = object.__new__(_Sightings)
        out.hm, out.nu = self.hm[:, cols], self.nu[:, cols]
        return out

    def pose_jacobian(self) -> np.ndarray:
        """(P, k, 2, 3): ``[-H_m | (0, -1)]``."""
        hx = np.zeros((*self.hm.shape[:2], 2, 3))
        hx[..., :2] = -self.hm
        hx[..., 1, 2] = -1.0
        return hx


class _Prediction:
    """The landmarks ``slots`` (P, k) of every particle as gathered from the maps (records,
    means, covariances), their predicted sightings from the particles' poses, and
    ``Q = H_m Sigma_m H_m^T + R`` for observations ``z`` (k, 2) with noise ``r`` (k, 2, 2)."""

    def __init__(self, filt: "FastSlam2", slots, z, r, gathered=None):
        self.slots, self.z, self.r = slots, z, r
        if gathered is None:
            rec = filt.maps.find(slots)
            at = np.maximum(rec, 0)
            gathered = rec, filt.maps.mean[at], filt.maps.cov[at]
        self.rec, self.mean, self.cov = gathered
        self.sight = _Sightings(filt.poses, self.mean, z)
        self.q = self.sight.hm @ self.cov @ np.swapaxes(self.sight.hm, -1, -2) + r
        p, k = slots.shape
        self.flat_h = self.sight.pose_jacobian().reshape(p, 2 * k, 3)  # stacked H_x
        self.pose_part = self.flat_h @ filt.pose_covs @ np.swapaxes(self.flat_h, 1, 2)  # H_x Sigma_p H_x^T

    def subset(self, cols: np.ndarray) -> "_Prediction":
        """Only the observations ``cols`` (a boolean mask over k)."""
        out = object.__new__(_Prediction)
        out.slots, out.z, out.r = self.slots[:, cols], self.z[cols], self.r[cols]
        out.rec, out.mean, out.cov = self.rec[:, cols], self.mean[:, cols], self.cov[:, cols]
        out.sight = self.sight.subset(cols)
        out.q = self.q[:, cols]
        rows = np.repeat(cols, 2)
        out.flat_h = self.flat_h[:, rows]
        out.pose_part = self.pose_part[:, rows][:, :, rows]
        return out

    def of(self, parents: np.ndarray) -> "_Prediction":
        """The gathered landmarks as the resampled particles (children of ``parents``) hold them;
        the sightings are not carried over (they are taken again at the drawn poses)."""
        out = object.__new__(_Prediction)
        out.slots, out.z, out.r = self.slots[parents], self.z, self.r
        out.rec, out.mean, out.cov = self.rec[parents], self.mean[parents], self.cov[parents]
        out.sight = out.q = out.flat_h = out.pose_part = None
        return out


class FastSlam2:
    """FastSLAM 2.0 over ``particles`` particles starting at ``initial_pose`` (all with the
    prior covariance of ``config.initial_pose_std``, sampled at the first scan)."""

    def __init__(self, config: FilterConfig, particles: ParticleConfig = ParticleConfig(),
                 initial_pose=(0.0, 0.0, 0.0), unknown: UnknownAssociation | None = None):
        if particles.particles < 1:
            raise ValueError("particles must be >= 1")
        self.config = config
        self.pconfig = particles
        self.unknown = unknown
        p = particles.particles
        self.rng = np.random.Generator(np.random.PCG64(particles.seed))
        self.poses = np.tile(np.asarray(initial_pose, dtype=float), (p, 1))
        self.pose_covs = np.tile(np.diag(np.square(config.initial_pose_std)), (p, 1, 1))
        self.log_weights = np.full(p, -math.log(p))
        self.maps = LandmarkForest(p)
        self._slot: dict[int, int] = {}  # known association: landmark id -> slot (same in every particle)
        self._ids: list[int | None] = []  # landmark id of each slot (None: removed)
        self._held = np.zeros(0, dtype=np.int64)  # unknown ids: slots some particle may still hold (sorted)
        self._lead = 0
        self.resamples = 0
        self.last_ess = float(p)
        self.resampled = False
        self.deleted = 0
        self.refused = 0  # unknown ids: observations that would have founded a landmark past the limit

    # -- the belief -------------------------------------------------------------------------------
    @property
    def particles(self) -> int:
        return len(self.poses)

    @property
    def weights(self) -> np.ndarray:
        return np.exp(self.log_weights)

    @property
    def ess(self) -> float:
        """Effective sample size 1 / sum w^2 of the normalised weights, in [1, particles] (where
        rounding of equal weights would put it a few ulps above)."""
        w = self.weights
        return float(min(len(w), 1.0 / np.dot(w, w)))

    @property
    def best(self) -> int:
        """The particle of largest weight (after a resampling: the first copy of the heaviest)."""
        return self._lead

    @property
    def pose(self) -> np.ndarray:
        """Weighted mean pose, heading averaged on the circle."""
        w = self.weights
        th = self.poses[:, 2]
        return np.array([w @ self.poses[:, 0], w @ self.poses[:, 1],
                         math.atan2(w @ np.sin(th), w @ np.cos(th))])

    @property
    def pose_cov(self) -> np.ndarray:
        """Covariance of the particle mixture: mean of the particles' own pose covariances
        plus the spread of their poses (heading differences wrapped)."""
        w = self.weights
        d = self.poses - self.pose
        d[:, 2] = wrap_angles(d[:, 2])
        cov = (d * w[:, None]).T @ d + np.tensordot(w, self.pose_covs, 1)
        return _sym(cov)

    @property
    def landmark_ids(self) -> list[int]:
        """Known association: every landmark id in slot order. Unknown: the best particle's
        promoted landmarks (ids are slots)."""
        if self.unknown is None:
            return [i for i in self._ids if i is not None]
        return self._promoted_slots(self.best).tolist()

    def landmarks(self) -> tuple[list[int], np.ndarray, np.ndarray]:
        """The published map: ids, means (N, 2) and covariances (N, 2, 2).

        Known association: the moments of the particle mixture (weighted mean; mean covariance
        plus the spread of the means), the marginal of the belief as the pose estimate is.
        Unknown association: the best particle's promoted landmarks, since particles may hold
        different maps (a weighted mean of different data associations is no map at all)."""
        if self.unknown is None:
            slots = [s for s, i in enumerate(self._ids) if i is not None]
            n = len(slots)
            if n == 0:
                return [], np.zeros((0, 2)), np.zeros((0, 2, 2))
            rec = self.maps.find(np.broadcast_to(slots, (self.particles, n)))
            mean, cov = self.maps.mean[rec], self.maps.cov[rec]  # (P, N, 2), (P, N, 2, 2)
            w = self.weights
            avg = np.einsum("p,pni->ni", w, mean)
            d = mean - avg
            spread = np.einsum("p,pni,pnj->nij", w, d, d)
            return [self._ids[s] for s in slots], avg, _sym(spread + np.einsum("p,pnij->nij", w, cov))
        best = self.best
        slots = self._promoted_slots(best)
        rec = self.maps.find(slots[None, :], np.array([best]))[0]
        return slots.tolist(), self.maps.mean[rec].copy(), self.maps.cov[rec].copy()

    def state(self) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """Mean (3 + 2N) and covariance of [pose, published landmarks]: the mixture's moments
        over the particles that hold every published landmark (all of them with known ids)."""
        ids, lm_mean, _ = self.landmarks()
        slots = np.array(ids if self.unknown is not None else [self._slot[i] for i in ids], dtype=np.int64)
        p = self.particles
        rec = self.maps.find(np.broadcast_to(slots, (p, len(slots))))
        hold = np.all(rec >= 0, axis=1)
        w = self.weights * hold
        w /= w.sum()
        x = np.concatenate([self.poses, self.maps.mean[rec].reshape(p, -1)], axis=1)
        mean = np.concatenate([self.pose, lm_mean.ravel()])
        d = x - mean
        d[:, 2] = wrap_angles(d[:, 2])
        cov = np.einsum("p,pi,pj->ij", w, d, d)
        cov[:3, :3] += np.einsum("p,pij->ij", w, self.pose_covs)
        within = np.einsum("p,pnij->nij", w, self.maps.cov[rec])
        for j in range(len(slots)):
            cov[3 + 2 * j:5 + 2 * j, 3 + 2 * j:5 + 2 * j] += within[j]
        return mean, _sym(cov), ids

    def has_landmark(self, landmark_id: int) -> bool:
        """Known ids: whether the landmark is mapped."""
        return landmark_id in self._slot

    def remove_landmark(self, landmark_id: int) -> None:
        """Known ids: forget a landmark in every particle; its next sighting founds it afresh."""
        slot = self._slot.pop(landmark_id)
        self._ids[slot] = None
        self.maps.remove(np.arange(self.particles), np.full(self.particles, slot))

    # -- predict ----------------------------------------------------------------------------------
    def predict(self, v: float, omega: float, dt: float, v_std=None, omega_std=None) -> None:
        """Move every particle's pose mean along the exact arc and grow its pose covariance."""
        cfg = self.config
        v_std = cfg.v_std if v_std is None else v_std
        omega_std = cfg.omega_std if omega_std is None else omega_std
        old = self.poses
        fx, fu = motion_jacobians(old, v, omega, dt)  # stacks (P, 3, 3), (P, 3, 2)
        dx, dy, dth = motion_increment(float(v), float(omega), float(dt))
        c, s = np.cos(old[:, 2]), np.sin(old[:, 2])
        poses = np.stack([old[:, 0] + c * dx - s * dy, old[:, 1] + s * dx + c * dy,
                          wrap_angles(old[:, 2] + dth)], axis=1)
        q = (fu * np.array([v_std * v_std, omega_std * omega_std])) @ np.swapaxes(fu, 1, 2)
        if cfg.pose_noise_std is not None:
            q[:, np.arange(3), np.arange(3)] += np.square(cfg.pose_noise_std)
        covs = _sym(fx @ self.pose_covs @ np.swapaxes(fx, 1, 2) + q)
        if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(covs))):
            raise np.linalg.LinAlgError("the predicted poses are not finite")  # before anything changes
        self.poses, self.pose_covs = poses, covs

    # -- update with known ids --------------------------------------------------------------------
    def update(self, observations, range_std=None, bearing_std=None) -> UpdateResult:
        """Fuse one scan whose observations carry landmark ids (:class:`Observation`).

        Sightings of mapped landmarks weigh the particles and shape their proposal; an
        observation is rejected (for every particle) if it falls outside the gate in particles
        holding at least half the weight. Then the particles are resampled if the ESS is low,
        the poses drawn, and the landmarks updated at the drawn poses. A new id founds a landmark
        in every particle; a second sighting of it in the same scan is fused after that."""
        cfg = self.config
        r_var = (cfg.range_std if range_std is None else range_std) ** 2
        b_var = (cfg.bearing_std if bearing_std is None else bearing_std) ** 2
        scan = split_scan(observations, self._slot)
        known, fresh, after = scan.known, scan.fresh, scan.after
        self.resampled = False
        result = UpdateResult(np.zeros(0), np.zeros((0, 0)), 0.0, 0)
        proposal = None
        if known:
            z, r = _table(known, r_var, b_var)
            slots = np.broadcast_to([self._slot[ob.landmark_id] for ob in known], (self.particles, len(known)))
            pred = _Prediction(self, slots, z, r)
            ok = self._gate(pred)
            result.accepted = [ob.landmark_id for ob, good in zip(known, ok) if good]
            result.rejected = [ob.landmark_id for ob, good in zip(known, ok) if not good]
            result.rejected_observations = [n for n, good in zip(scan.known_at, ok) if not good]
            if ok.any():
                pred = pred if ok.all() else pred.subset(ok)
                use = np.ones(pred.slots.shape, dtype=bool)
                proposal, (result.innovation, result.S) = self._propose(pred, use)
                result.nis, result.dof = _nis(result.innovation, result.S), len(result.innovation)
        if proposal is not None or fresh:
            mean, cov = proposal if proposal is not None else (self.poses, self.pose_covs)
            parents = self._resample()
            if parents is not None:
                mean, cov = mean[parents], cov[parents]
                if proposal is not None:
                    pred = pred.of(parents)
            self._draw(mean, cov)
            if proposal is not None:
                self._update_landmarks(pred, use)
        if fresh:
            z, r = _table(fresh, r_var, b_var)
            new_slots = np.arange(len(self._ids), len(self._ids) + len(fresh))
            for ob, slot in zip(fresh, new_slots):
                self._slot[ob.landmark_id] = int(slot)
                self._ids.append(ob.landmark_id)
            found = np.ones((self.particles, len(fresh)), dtype=bool)
            self._found(np.broadcast_to(new_slots, found.shape), found, z, r)
            result.new_landmarks += [ob.landmark_id for ob in fresh]
        if after:  # the poses are drawn: these weigh the particles and update their landmarks
            z, r = _table(after, r_var, b_var)
            slots = np.broadcast_to([self._slot[ob.landmark_id] for ob in after], (self.particles, len(after)))
            use = np.ones(slots.shape, dtype=bool)
            pred = _Prediction(self, slots, z, r)
            _, (nu, S) = self._propose(pred, use)
            self._update_landmarks(pred, use)
            result = merge_updates(result, UpdateResult(nu, S, _nis(nu, S), len(nu),
                                                        [ob.landmark_id for ob in after]))
        self.last_ess = self.ess
        return result

    # -- the steps ----------------------------------------------------------------------------------
    def _gate(self, pred: "_Prediction") -> np.ndarray:
        """Observation j passes if it is inside the gate of the mixture's predictive distribution
        of its sighting: the weighted mean innovation against the weighted mean of the particles'
        ``Q + H_x Sigma_p H_x^T`` plus the spread of their innovations. The spread is where the
        pose uncertainty of drawn particles lives: a per-particle gate would see none of it and
        refuse sightings after a long blind stretch, exactly when they are needed."""
        nu = pred.sight.nu
        marg = pred.q + _diagonal_blocks(pred.pose_part, pred.q.shape[1])
        w = self.weights
        nu_bar = np.tensordot(w, nu, 1)  # (k, 2)
        dev = nu - nu_bar
        s_bar = np.tensordot(w, marg, 1) + np.einsum("p,pki,pkj->kij", w, dev, dev)
        return _maha2(s_bar, nu_bar) <= self.config.gate_threshold

    def _propose(self, pred: "_Prediction", use: np.ndarray):
        """The FastSLAM 2.0 proposal and weights for the sightings ``use`` (P, k) of a
        prediction. Reweights the particles; returns the proposal (means (P, 3), covariances
        (P, 3, 3)) and the stacked innovation with its covariance for the NIS."""
        sight, q = pred.sight, pred.q
        p, k = use.shape
        q_inv, q_logdet = _inv2(q)
        q_inv = q_inv * use[..., None, None]  # sightings not used weigh nothing
        qn = _matvec(q_inv, sight.nu)  # Q^-1 nu (P, k, 2)
        ht = np.swapaxes(pred.flat_h, 1, 2)  # (P, 3, 2k)
        info = ht @ (q_inv @ pred.flat_h.reshape(p, k, 2, 3)).reshape(p, 2 * k, 3)  # sum H_x^T Q^-1 H_x
        pull = _matvec(ht, qn.reshape(p, 2 * k))  # sum H_x^T Q^-1 nu
        prior = self.pose_covs
        m = np.eye(3) + prior @ info
        prop_cov = _sym(np.linalg.solve(m, prior))  # (I + Sigma_p A)^-1 Sigma_p
        shift = _matvec(prop_cov, pull)
        prop_mean = self.poses + shift
        moments = self._innovation_moments(pred, use)  # under the weights before this scan
        # log N(nu; 0, Q + H_x Sigma_p H_x^T): Woodbury and the matrix determinant lemma
        maha = np.sum(sight.nu * qn, axis=(1, 2)) - np.sum(pull * shift, axis=1)
        logdet = np.sum((q_logdet + 2 * LOG_2PI) * use, axis=1) + np.linalg.slogdet(m)[1]
        self._reweight(-0.5 * (maha + logdet))
        return (prop_mean, prop_cov), moments

    def _update_landmarks(self, pred: "_Prediction", use: np.ndarray) -> None:
        """Each particle's sighted landmarks (as gathered by ``pred``), EKF-updated at its pose."""
        mean, cov, r = pred.mean, pred.cov, pred.r
        sight = _Sightings(self.poses, mean, pred.z)
        hm = sight.hm
        hs = hm @ cov  # H_m Sigma_m; the gain is (H_m Sigma_m)^T S^-1
        s_inv, _ = _inv2(hs @ np.swapaxes(hm, -1, -2) + r)
        hs_t = np.swapaxes(hs, -1, -2)
        new_mean = mean + _matvec(hs_t, _matvec(s_inv, sight.nu))
        new_cov = _sym(cov - hs_t @ (s_inv @ hs))
        pi, ki = np.nonzero(use)
        hit = pred.rec[pi, ki]
        self.maps.write(pi, pred.slots[pi, ki], new_mean[pi, ki], new_cov[pi, ki], self.maps.seen[hit] + 1,
                        self.maps.missed[hit])

    def _innovation_moments(self, pred: "_Prediction", use) -> tuple[np.ndarray, np.ndarray]:
        """The stacked innovation and its covariance for the NIS: with every particle fusing the
        same sightings (known ids), the moments of the mixture's predictive distribution; else
        (per-particle association) the best particle's own."""
        p, k = use.shape
        lik = pred.pose_part.copy()
        diag = np.arange(k)
        lik.reshape(p, k, 2, k, 2)[:, diag, :, diag, :] += np.moveaxis(pred.q, 1, 0)  # the 2x2 blocks of Q
        flat_nu = pred.sight.nu.reshape(p, 2 * k)
        if not use.all():
            b = self.best
            cols = np.repeat(use[b], 2)
            return flat_nu[b, cols], lik[b][np.ix_(cols, cols)]
        w = self.weights
        mean = w @ flat_nu
        dev = flat_nu - mean
        return mean, _sym(np.tensordot(w, lik, 1) + (dev * w[:, None]).T @ dev)

    def _draw(self, mean: np.ndarray, cov: np.ndarray) -> None:
        """Each particle's pose drawn from N(mean, cov); its pending covariance is spent."""
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
            raise np.linalg.LinAlgError("a particle's pose is not finite")
        eps = self.rng.standard_normal(mean.shape)
        self.poses = mean + _matvec(_sqrt_psd(cov), eps)
        self.poses[:, 2] = wrap_angles(self.poses[:, 2])
        self.pose_covs = np.zeros_like(self.pose_covs)

    def _found(self, slots: np.ndarray, found: np.ndarray, z: np.ndarray, r: np.ndarray) -> None:
        """Initialise landmark ``slots[p, j]`` from observation j at particle p's pose where ``found``."""
        pi, ji = np.nonzero(found)
        th = self.poses[pi, 2] + z[ji, 1]
        c, s = np.cos(th), np.sin(th)
        rng = z[ji, 0]
        mean = self.poses[pi, :2] + np.stack([rng * c, rng * s], axis=1)
        gz = np.empty((len(pi), 2, 2))
        gz[:, 0, 0], gz[:, 0, 1], gz[:, 1, 0], gz[:, 1, 1] = c, -rng * s, s, rng * c
        cov = _sym(gz @ r[ji] @ np.swapaxes(gz, 1, 2))
        ones = np.ones(len(pi), dtype=np.int64)
        self.maps.write(pi, slots[pi, ji], mean, cov, ones, 0 * ones)

    def _reweight(self, log_likelihood: np.ndarray) -> None:
        """Multiply the weights by the likelihoods (in log space) and normalise. A non-finite
        likelihood (a numerically broken landmark or pose covariance) is refused before any state
        changes, as a LinAlgError (the estimator counts the scan as not fused)."""
        if not np.all(np.isfinite(log_likelihood)):
            raise np.linalg.LinAlgError("a particle's likelihood is not finite")
        lw = self.log_weights + log_likelihood
        top = lw.max()
        self.log_weights = lw - (top + math.log(np.exp(lw - top).sum()))
        self._lead = int(np.argmax(self.log_weights))

    def _resample(self) -> np.ndarray | None:
        """Low-variance resampling if the ESS is below the threshold; returns each new particle's
        parent (None: not resampled). The best particle's first copy stays the best."""
        self.last_ess = self.ess
        p = self.particles
        if self.last_ess >= self.pconfig.resample_threshold * p:
            return None
        cum = np.cumsum(self.weights)
        cum[-1] = 1.0
        parents = np.searchsorted(cum, (self.rng.random() + np.arange(p)) / p, side="right")
        parents = np.minimum(parents, p - 1)
        self.poses = self.poses[parents]
        self.pose_covs = self.pose_covs[parents]
        self.maps.resample(parents)
        self.log_weights = np.full(p, -math.log(p))
        self._lead = int(np.searchsorted(parents, self._lead))  # parents are sorted; the lead has copies
        self.resamples += 1
        self.resampled = True
        return parents

    # -- unknown ids ------------------------------------------------------------------------------
    def update_unknown(self, z, range_std: float, bearing_std: float) -> tuple[UpdateResult, list, int]:
        """Fuse a scan of (range, bearing) pairs without ids, with these 1-sigma noises; each
        particle associates on its own. Returns the result, the landmark slot the best particle
        gave each observation (None: not matched or a landmark not yet promoted) and how many it
        ignored (ambiguous)."""
        policy = self.unknown
        r_var, b_var = range_std * range_std, bearing_std * bearing_std
        if policy is None:
            raise ValueError("this filter was built for known association")
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        k, p = len(z), self.particles
        r = np.broadcast_to(np.diag([r_var, b_var]), (k, 2, 2))
        self.resampled = False
        n = len(self._ids)  # slots ever used
        choice, new = self._associate(z, r_var, b_var)
        use = choice >= 0
        result = UpdateResult(np.zeros(0), np.zeros((0, 0)), 0.0, 0)
        proposal = None
        if use.any():
            pred = _Prediction(self, np.where(use, choice, 0), z, r)
            proposal, (result.innovation, result.S) = self._propose(pred, use)
            result.nis, result.dof = _nis(result.innovation, result.S), len(result.innovation)
        # an observation no landmark explains (new or ignored) weighs as a sighting on the
        # new-landmark gate, so particles are compared on every observation of the scan
        unexplained = (~use).sum(axis=1)
        if k and unexplained.any():
            log_p0 = -0.5 * (chi2_quantile(policy.new_landmark_gate_prob) + math.log(r_var * b_var) + 2 * LOG_2PI)
            self._reweight(log_p0 * unexplained)
        if use.any() or new.any():
            mean, cov = proposal if proposal is not None else (self.poses, self.pose_covs)
            parents = self._resample()
            if parents is not None:
                mean, cov, choice, use, new = (a[parents] for a in (mean, cov, choice, use, new))
                if proposal is not None:
                    pred = pred.of(parents)
            self._draw(mean, cov)
            if proposal is not None:
                self._update_landmarks(pred, use)
        # observation j founds slot n + j' (one slot per founding observation, shared by the
        # particles that found it there)
        founding = np.flatnonzero(new.any(axis=0))
        room = max(policy.max_landmarks - len(self._held), 0)
        if len(founding) > room:
            self.refused += len(founding) - room
            new[:, founding[room:]] = False  # left unexplained
            founding = founding[:room]
        fresh_slot = np.full(k, -1, dtype=np.int64)
        fresh_slot[founding] = n + np.arange(len(founding))
        self._count_misses(use, choice)
        if len(founding):
            self._ids += list(range(n, n + len(founding)))
            self._held = np.concatenate([self._held, fresh_slot[founding]])
            self._found(np.broadcast_to(fresh_slot, (p, k)), new, z, r)
        self.last_ess = self.ess
        lead = self.best
        promoted = set(self._promoted_slots(lead).tolist())
        assoc = []
        for j in range(k):
            slot = int(choice[lead, j]) if use[lead, j] else int(fresh_slot[j]) if new[lead, j] else None
            assoc.append(slot if slot in promoted else None)
        result.accepted = [int(choice[lead, j]) for j in range(k) if use[lead, j]]
        result.new_landmarks = [int(fresh_slot[j]) for j in range(k) if new[lead, j]]
        return result, assoc, int(np.sum(~use[lead] & ~new[lead]))

    def _associate(self, z: np.ndarray, r_var: float, b_var: float) -> tuple[np.ndarray, np.ndarray]:
        """Per particle and observation: the slot of the landmark of largest likelihood inside
        the gate (-1: none), and whether the observation lies outside the new-landmark gate of
        every landmark (it founds one). One observation per landmark and particle: the closest
        keeps it, the others are left unexplained (ignored)."""
        policy = self.unknown
        cand = self._held
        k, p, n = len(z), self.particles, len(cand)
        choice = np.full((p, k), -1, dtype=np.int64)
        if n == 0 or k == 0:
            return choice, np.ones((p, k), dtype=bool)
        rec = self.maps.find(np.broadcast_to(cand, (p, n)))
        have = rec >= 0
        at = np.maximum(rec, 0)
        mean, cov = self.maps.mean[at], self.maps.cov[at]
        d = mean - self.poses[:, None, :2]  # (P, n, 2)
        hm = range_bearing_jacobian(d.reshape(-1, 2)).reshape(p, n, 2, 2)
        hx = np.zeros((p, n, 2, 3))
        hx[..., :2] = -hm
        hx[..., 1, 2] = -1.0
        marg = (hm @ cov @ np.swapaxes(hm, -1, -2) + hx @ self.pose_covs[:, None] @ np.swapaxes(hx, -1, -2)
                + np.diag([r_var, b_var]))
        inv, logdet = _inv2(marg)
        nu = np.empty((p, k, n, 2))
        nu[..., 0] = z[None, :, 0, None] - np.hypot(d[..., 0], d[..., 1])[:, None, :]
        bearing = np.arctan2(d[..., 1], d[..., 0]) - self.poses[:, None, 2]
        nu[..., 1] = wrap_angles(z[None, :, 1, None] - bearing[:, None, :])
        d2 = np.where(have[:, None, :], np.einsum("pkni,pnij,pknj->pkn", nu, inv, nu), np.inf)
        best = np.argmin(d2 + logdet[:, None, :], axis=2)  # largest likelihood
        best_d2 = np.take_along_axis(d2, best[..., None], axis=2)[..., 0]
        matched = best_d2 <= chi2_quantile(policy.gate_prob)
        new = best_d2 > chi2_quantile(policy.new_landmark_gate_prob)
        order = np.argsort(np.where(matched, best_d2, np.inf), axis=1, kind="stable")
        rows = np.arange(p)
        taken = np.zeros((p, n + 1), dtype=bool)
        for j in range(k):
            obs = order[:, j]
            lm = np.where(matched[rows, obs], best[rows, obs], n)
            clash = taken[rows, lm] & (lm < n)
            matched[rows[clash], obs[clash]] = False
            taken[rows, lm] = True
        choice[matched] = cand[best[matched]]
        return choice, new

    def _count_misses(self, use: np.ndarray, choice: np.ndarray) -> None:
        """Provisional landmarks (seen fewer than ``promote_after`` times) predicted in view but
        not seen count a miss, and are deleted at ``delete_after``; slots no particle holds any
        more stop being candidates."""
        policy = self.unknown
        cand = self._held
        n = len(cand)
        if n == 0:
            return
        p = self.particles
        rec = self.maps.find(np.broadcast_to(cand, (p, n)))
        live = rec >= 0
        at = np.maximum(rec, 0)
        d = self.maps.mean[at] - self.poses[:, None, :2]
        dist = np.hypot(d[..., 0], d[..., 1])
        in_view = ((policy.min_range <= dist) & (dist <= policy.max_range)
                   & (np.abs(wrap_angles(np.arctan2(d[..., 1], d[..., 0]) - self.poses[:, None, 2])) <= policy.fov / 2))
        seen_now = np.zeros((p, n), dtype=bool)
        pi, ji = np.nonzero(use)
        seen_now[pi, np.searchsorted(cand, choice[pi, ji])] = True
        missed = live & in_view & ~seen_now & (self.maps.seen[at] < policy.promote_after)
        misses = self.maps.missed[at] + missed
        gone = missed & (misses >= policy.delete_after)
        kept = missed & ~gone
        self.deleted += int(gone.sum())
        pi, ci = np.nonzero(kept)
        r = rec[pi, ci]
        self.maps.write(pi, cand[ci], self.maps.mean[r], self.maps.cov[r], self.maps.seen[r], misses[pi, ci])
        pi, ci = np.nonzero(gone)
        self.maps.remove(pi, cand[ci])
        self._held = cand[(live & ~gone).any(axis=0)]

    def _promoted_slots(self, particle: int) -> np.ndarray:
        """Slots holding a landmark in ``particle``'s map (unknown ids: only promoted ones)."""
        n = len(self._ids)
        rec = self.maps.find(np.arange(n)[None, :], np.array([particle]))[0]
        held = rec >= 0
        if self.unknown is not None:
            held &= self.maps.seen[np.maximum(rec, 0)] >= self.unknown.promote_after
        return np.flatnonzero(held)

def _nis(nu: np.ndarray, s: np.ndarray) -> float:
    return float(nu @ np.linalg.solve(s, nu)) if len(nu) else 0.0


def _table(obs: list[Observation], r_var: float, b_var: float) -> tuple[np.ndarray, np.ndarray]:
    """Observed (range, bearing) (k, 2) and their noise covariances (k, 2, 2)."""
    z = np.array([(ob.range, ob.bearing) for ob in obs], dtype=float).reshape(-1, 2)
    r = np.zeros((len(obs), 2, 2))
    for j, ob in enumerate(obs):
        r[j, 0, 0], r[j, 1, 1] = ob.variances(r_var, b_var)
    return z, r

