"""A causal batch solve to re-anchor the filter on: the smoother (:func:`slamcore.smoother.smooth`)
over every control and sighting the filter has taken so far, started from the last solve's poses
(the filter's own for the steps since) and the filter's map. Where the filter had to repair its
map (a re-mapped landmark, a relocalised robot) its estimate was wrong for a while; the solve over
the same data is not (MRCLAM: docs/real-data.md), and :meth:`EkfSlam.reanchor` takes its pose,
map and their joint covariance.

World frame, SI units, radians; pure and deterministic.
"""

import math

import numpy as np

from slamcore.ekf import EkfSlam, Observation
from slamcore.smoother import Controls, Sightings, SmoothedRun, smooth


class CausalSolve:
    """The filter's inputs as the smoother takes them: one node per odometry step (starting from
    the filter's pose after it), the sightings at the node of their scan."""

    def __init__(self, initial_pose, initial_pose_std, pose_noise_std=None, gate_prob: float | None = 0.999):
        self.initial_pose = tuple(float(x) for x in initial_pose)
        self.initial_pose_std = tuple(initial_pose_std)
        self.pose_noise_std = pose_noise_std
        self.gate_prob = gate_prob
        self._controls: list[tuple[float, float, float, float, float]] = []  # v, omega, dt and their stds
        self._poses: list = [self.initial_pose]  # (x, y, theta) per node: the last solve's, then the filter's
        self._sightings: list[tuple[int, int, float, float, float, float]] = []  # node, id, r, b, r_std, b_std
        self._trusted: list[bool] = []  # the filter fused it (or mapped its landmark from it)

    def odometry(self, v: float, omega: float, dt: float, v_std: float, omega_std: float, pose) -> None:
        """One odometry step as the smoother takes it (the message's turn rate and stds) and the
        filter's pose after it."""
        self._controls.append((v, omega, dt, v_std, omega_std))
        x, y, th = (float(p) for p in pose)
        self._poses.append((x, y, th))

    def scan(self, observations: list[Observation], r_var: float, b_var: float, accepted) -> None:
        """One scan's sightings (known association), at the node of the latest odometry step;
        those of ``accepted`` (the gate's, and the landmarks the scan mapped) are solved with first,
        the others once the solve's own gate takes them (:func:`slamcore.smoother.smooth`)."""
        node, good = len(self._controls), set(accepted)
        for ob in observations:
            rv, bv = ob.variances(r_var, b_var)
            self._sightings.append((node, ob.landmark_id, ob.range, ob.bearing, math.sqrt(rv), math.sqrt(bv)))
            self._trusted.append(ob.landmark_id in good)

    def solve_into(self, ekf: EkfSlam) -> SmoothedRun | None:
        """Solve over everything so far, from the last solve's poses (the filter's since; the
        filter's alone before a first solve) and the filter's map (sightings of landmarks it no
        longer maps are left out), and re-anchor ``ekf`` on the answer; None (and ``ekf``
        unchanged) with no odometry or no sighting of a mapped landmark yet. Started where the
        last one ended, a solve on a long run takes a few iterations instead of dozens."""
        mapped = dict(zip(ekf.landmark_ids, map(tuple, ekf.landmark_means.tolist())))
        rows = [(s, t) for s, t in zip(self._sightings, self._trusted) if s[1] in mapped]
        if not self._controls or not rows:
            return None
        c = np.array(self._controls, dtype=float)
        s = np.array([r for r, _ in rows], dtype=float)
        ids = s[:, 1].astype(int)
        res = smooth(self.initial_pose, self.initial_pose_std, Controls(c[:, 0], c[:, 1], c[:, 2], c[:, 3], c[:, 4]),
                     Sightings(s[:, 0].astype(int), ids, s[:, 2], s[:, 3], s[:, 4], s[:, 5]),
                     np.array(self._poses), {i: mapped[i] for i in sorted(set(ids.tolist()))},
                     self.pose_noise_std, self.gate_prob, np.array([t for _, t in rows]))
        ekf.reanchor(res.poses[-1], res.landmark_ids, res.landmarks, res.end_cov)
        self._poses = res.poses.tolist()  # the next solve starts from this one
        return res
