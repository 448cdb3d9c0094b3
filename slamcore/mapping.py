"""Map management for unknown data association: associate a scan, update the filter, found new
landmarks, promote a provisional one once it has been seen ``promote_after`` times, and delete it
if it was predicted visible but not seen ``delete_after`` times before that, or not promoted within
``provisional_lifetime`` scans (an M-of-N track confirmation, so clutter does not grow the map).
World frame, SI units, radians; deterministic.

For known association, :class:`RejectionStreaks` names the landmarks the map has wrong.
"""

from dataclasses import dataclass

import numpy as np

from slamcore.angles import wrap_angles
from slamcore.association import IGNORED, NEW, jcbb, nearest_neighbour, predict_all
from slamcore.ekf import EkfSlam, Observation, UpdateResult


@dataclass(frozen=True, kw_only=True)
class MapPolicy:
    """The sensor's ranges and field of view (what it should see: misses count against
    provisional landmarks) have no default: a wrong one would delete real landmarks silently."""

    min_range: float
    max_range: float
    fov: float
    association: str = "jcbb"  # "nn" or "jcbb"
    gate_prob: float = 0.999
    new_landmark_gate_prob: float = 0.9999999
    promote_after: int = 3
    delete_after: int = 3
    provisional_lifetime: int = 10  # scans a provisional landmark has to get promoted
    max_landmarks: int = 5_000  # in the state, provisional included: new ones beyond are refused


class ManagedMap:
    """Owns the landmark ids of an :class:`EkfSlam` whose observations carry no ids."""

    def __init__(self, ekf: EkfSlam, policy: MapPolicy):
        if policy.association not in ("nn", "jcbb"):
            raise ValueError(f"unknown association policy {policy.association!r}")
        self.ekf = ekf
        self.policy = policy
        self.next_id = 0
        self.sightings: dict[int, int] = {}
        self.misses: dict[int, int] = {}
        self.age: dict[int, int] = {}
        self.promoted: set[int] = set()
        self.deleted = 0
        self.refused = 0  # observations that would have founded a landmark past max_landmarks

    @property
    def landmark_ids(self) -> list[int]:
        """Promoted (published) landmark ids in slot order."""
        return [i for i in self.ekf.landmark_ids if i in self.promoted]

    def update(self, z, range_std: float, bearing_std: float) -> tuple[UpdateResult, list, int]:
        """Fuse one scan of (range, bearing) pairs with these 1-sigma noises (as
        :meth:`EkfSlam.update`); returns the update result, the landmark id given to each
        observation (None: ignored or rejected) and the number ignored."""
        p = self.policy
        r_var, b_var = range_std * range_std, bearing_std * bearing_std
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        pred = predict_all(self.ekf, r_var, b_var)
        if p.association == "nn":
            labels = nearest_neighbour(pred, z, p.gate_prob, p.new_landmark_gate_prob)
        else:
            labels = jcbb(pred, z, p.gate_prob, p.new_landmark_gate_prob, r_var, b_var)
        obs, assoc, ignored = [], [], 0
        room = p.max_landmarks - len(self.ekf.landmark_ids)
        for (r, b), label in zip(z.tolist(), labels):
            if label == NEW and room <= 0:
                self.refused += 1
                label = IGNORED
            if label == IGNORED:
                assoc.append(None)
                ignored += 1
                continue
            if label == NEW:
                room -= 1
                label = self.next_id
                self.next_id += 1
                self.sightings[label] = 0
                self.misses[label] = 0
                self.age[label] = 0
            obs.append(Observation(r, b, label))
            assoc.append(label)
        res = self.ekf.update(obs, range_std, bearing_std)
        rejected = set(res.rejected)
        assoc = [None if a in rejected else a for a in assoc]
        self._manage(set(res.accepted) | set(res.new_landmarks) | {obs[i].landmark_id for i in res.too_close})
        return res, assoc, ignored

    def _manage(self, seen: set[int]) -> None:
        p = self.policy
        pose = self.ekf.pose
        for lid in [i for i in self.ekf.landmark_ids if i not in self.promoted]:
            self.age[lid] += 1
            if lid in seen:  # misses are not reset: promote_after hits before delete_after misses
                self.sightings[lid] += 1
                if self.sightings[lid] >= p.promote_after:
                    self.promoted.add(lid)
                    del self.sightings[lid], self.misses[lid], self.age[lid]
                    continue
            else:
                m, _ = self.ekf.landmark(lid)
                d = m - pose[:2]
                bearing = float(wrap_angles(np.arctan2(d[1], d[0]) - pose[2]))
                if p.min_range <= np.hypot(*d) < p.max_range and abs(bearing) <= 0.5 * p.fov:
                    self.misses[lid] += 1
            if self.misses[lid] >= p.delete_after or self.age[lid] > p.provisional_lifetime:
                self.ekf.remove_landmark(lid)
                del self.sightings[lid], self.misses[lid], self.age[lid]
                self.deleted += 1


class RejectionStreaks:
    """Known association: which landmarks the map has wrong. A sighting the gate rejects once may
    be a bad reading; a fixed, identified landmark whose sightings are rejected ``after`` scans in
    a row is misplaced in the map (mapped from a badly drifted pose, say, where linearising
    could not carry later corrections over to it). Such a landmark is due to leave the map, so
    that its next sighting maps it afresh from the pose as it is now known."""

    def __init__(self, after: int):
        if after < 1:
            raise ValueError("after must be at least 1")
        self.after = after
        self.streak: dict[int, int] = {}

    def clear(self) -> None:
        """Forget every streak (the sightings were rejected for the pose, not the landmarks)."""
        self.streak.clear()

    def due(self, result: UpdateResult) -> list[int]:
        """Count one scan's outcome; the ids now due for re-mapping (their streaks restart)."""
        for lid in result.accepted:
            self.streak[lid] = 0
        due = []
        for lid in result.rejected:
            n = self.streak.get(lid, 0) + 1
            if n >= self.after:
                due.append(lid)
                n = 0
            self.streak[lid] = n
        return due
