"""Data association for range-bearing observations with unknown landmark ids.

All in the world frame, SI units, radians. For every observation i and mapped landmark j the
innovation nu_ij = z_i - h(x, m_j) (bearing wrapped) and its covariance
S_j = H_j P H_j^T + R give the Mahalanobis distance d2_ij. Policies:

- nearest neighbour: each observation takes its closest landmark inside the individual gate;
  two observations never share a landmark (the closer one wins, ties by observation order).
- JCBB (joint compatibility branch and bound, Neira & Tardos 2001): the hypothesis with the most
  pairings whose *joint* NIS passes the chi-square gate of its dimension, ties by lower joint NIS;
  only individually compatible pairs are branched on, and branches that cannot beat the best
  are cut.

Observations that match nothing are NEW if they are outside a wider gate of every landmark
(a new landmark), else IGNORED (ambiguous). Everything is deterministic: ties break by order.
"""

import math
from dataclasses import dataclass

import numpy as np

from slamcore.angles import wrap_angles
from slamcore.consistency import chi2_quantile
from slamcore.models import range_bearing_jacobian

NEW = "new"
IGNORED = "ignored"


@dataclass(frozen=True)
class Predictions:
    """Predicted observations of all mapped landmarks and what is needed to gate against them."""

    ids: list[int]
    zhat: np.ndarray  # N x 2
    H: np.ndarray  # N x 2 x 5 (robot 3 columns, landmark 2 columns)
    S: np.ndarray  # N x 2 x 2
    cols: np.ndarray  # N x 2 state columns of each landmark
    ekf: object


def predict_all(ekf, r_var: float, b_var: float) -> Predictions:
    ids = ekf.landmark_ids
    n_lm = len(ids)
    if n_lm == 0:
        return Predictions([], np.zeros((0, 2)), np.zeros((0, 2, 5)), np.zeros((0, 2, 2)), np.zeros((0, 2), int), ekf)
    pose = ekf.pose
    lm = ekf.landmark_means
    d = lm - pose[:2]
    zhat = np.stack([np.hypot(d[:, 0], d[:, 1]), wrap_angles(np.arctan2(d[:, 1], d[:, 0]) - pose[2])], axis=1)
    hm = range_bearing_jacobian(d)
    H = np.zeros((n_lm, 2, 5))
    H[:, :, :2] = -hm
    H[:, 1, 2] = -1.0
    H[:, :, 3:] = hm
    # per-landmark joint covariance of (robot, landmark): [[Prr, Prl], [Plr, Pll]]
    slots = ekf.n - 2 * n_lm + 2 * np.arange(n_lm)  # the landmarks follow the robot block
    Prr = ekf.pose_cov
    robot_cols = ekf.robot_columns()  # n x 3
    Plr = np.stack([robot_cols[slots], robot_cols[slots + 1]], axis=1)  # N x 2 x 3
    c = ekf.landmark_covariances()
    Pll = np.stack([np.stack([c[:, 0], c[:, 1]], 1), np.stack([c[:, 1], c[:, 2]], 1)], axis=1)
    J = np.zeros((n_lm, 5, 5))
    J[:, :3, :3] = Prr
    J[:, 3:, :3] = Plr
    J[:, :3, 3:] = np.transpose(Plr, (0, 2, 1))
    J[:, 3:, 3:] = Pll
    S = H @ J @ np.transpose(H, (0, 2, 1))
    S[:, 0, 0] += r_var
    S[:, 1, 1] += b_var
    return Predictions(ids, zhat, H, S, np.stack([slots, slots + 1], axis=1), ekf)


def mahalanobis(pred: Predictions, z: np.ndarray) -> np.ndarray:
    """d2[i, j] of observation i against landmark j (k x N)."""
    if len(pred.ids) == 0 or len(z) == 0:
        return np.full((len(z), len(pred.ids)), np.inf)
    nu = z[:, None, :] - pred.zhat[None, :, :]
    nu[:, :, 1] = wrap_angles(nu[:, :, 1])
    Sinv = np.linalg.inv(pred.S)
    return np.einsum("kna,nab,knb->kn", nu, Sinv, nu)


def _unmatched(d2_row: np.ndarray, new_threshold: float) -> str:
    return NEW if not np.any(d2_row <= new_threshold) else IGNORED


def nearest_neighbour(pred: Predictions, z: np.ndarray, gate_prob: float, new_gate_prob: float) -> list:
    """Per observation: a landmark id, NEW or IGNORED."""
    d2 = mahalanobis(pred, z)
    gate = chi2_quantile(gate_prob)
    out: list = [None] * len(z)
    pairs = sorted((float(d2[i, j]), i, j) for i in range(len(z)) for j in range(len(pred.ids)) if d2[i, j] <= gate)
    used_obs, used_lm = set(), set()
    for _, i, j in pairs:
        if i in used_obs or j in used_lm:
            continue
        used_obs.add(i)
        used_lm.add(j)
        out[i] = pred.ids[j]
    new_gate = chi2_quantile(new_gate_prob)
    for i in range(len(z)):
        if out[i] is None:
            out[i] = _unmatched(d2[i], new_gate)
    return out


class _Joint:
    """Joint NIS of hypotheses from the stacked Jacobian over robot + candidate landmarks."""

    def __init__(self, pred: Predictions, z: np.ndarray, candidates: list[int], r_var: float, b_var: float):
        self.z = z
        self.pred = pred
        self.index = {j: 3 + 2 * k for k, j in enumerate(candidates)}
        slots = [int(pred.cols[j, 0]) for j in candidates]
        cols = [0, 1, 2] + [s + d for s in slots for d in (0, 1)]
        self.C = pred.ekf.columns_for(slots)[np.array(cols)] if candidates else pred.ekf.pose_cov
        self.rb = (r_var, b_var)
        self._thresholds: dict[int, float] = {}

    def nis(self, hyp: list[tuple[int, int]]) -> float:
        m = len(hyp)
        H = np.zeros((2 * m, self.C.shape[0]))
        nu = np.empty(2 * m)
        for row, (i, j) in enumerate(hyp):
            Hj = self.pred.H[j]
            H[2 * row:2 * row + 2, :3] = Hj[:, :3]
            c = self.index[j]
            H[2 * row:2 * row + 2, c:c + 2] = Hj[:, 3:]
            nu[2 * row:2 * row + 2] = self.z[i] - self.pred.zhat[j]
        nu[1::2] = wrap_angles(nu[1::2])
        S = H @ self.C @ H.T
        S[np.diag_indices(2 * m)] += np.tile(self.rb, m)
        return float(nu @ np.linalg.solve(S, nu))

    def threshold(self, m: int, prob: float) -> float:
        t = self._thresholds.get(m)
        if t is None:
            t = self._thresholds[m] = chi2_quantile(prob, 2 * m)
        return t


def jcbb(pred: Predictions, z: np.ndarray, gate_prob: float, new_gate_prob: float, r_var: float, b_var: float,
         max_nodes: int = 100_000) -> list:
    """Per observation: a landmark id, NEW or IGNORED, from the best jointly compatible hypothesis."""
    k = len(z)
    d2 = mahalanobis(pred, z)
    gate = chi2_quantile(gate_prob)
    cands = [sorted((j for j in range(len(pred.ids)) if d2[i, j] <= gate), key=lambda j: (d2[i, j], j))
             for i in range(k)]
    involved = sorted({j for c in cands for j in c})
    joint = _Joint(pred, z, involved, r_var, b_var)
    best = {"pairs": 0, "nis": math.inf, "hyp": [None] * k}
    nodes = 0
    remaining_possible = [sum(1 for c in cands[i:] if c) for i in range(k + 1)]

    def rec(i: int, hyp: list, pairs: list, used: set) -> None:
        nonlocal nodes
        nodes += 1
        if nodes > max_nodes:
            return
        if i == k:
            nis = joint.nis(pairs) if pairs else 0.0
            if len(pairs) > best["pairs"] or (len(pairs) == best["pairs"] and nis < best["nis"]):
                best.update(pairs=len(pairs), nis=nis, hyp=list(hyp))
            return
        for j in cands[i]:
            if j in used:
                continue
            trial = pairs + [(i, j)]
            if joint.nis(trial) <= joint.threshold(len(trial), gate_prob):
                hyp.append(j)
                used.add(j)
                rec(i + 1, hyp, trial, used)
                used.discard(j)
                hyp.pop()
        # ">=": a hypothesis that can only tie the best on pairings may still beat it on joint
        # NIS, so it is explored too (with ">", the first of equals won: order decided)
        if len(pairs) + remaining_possible[i + 1] >= best["pairs"]:
            hyp.append(None)
            rec(i + 1, hyp, pairs, used)
            hyp.pop()

    rec(0, [], [], set())
    new_gate = chi2_quantile(new_gate_prob)
    return [pred.ids[j] if j is not None else _unmatched(d2[i], new_gate) for i, j in enumerate(best["hyp"])]
