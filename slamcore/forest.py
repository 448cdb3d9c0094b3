"""Landmark maps of many particles, shared copy-on-write: one persistent tree per particle.

Each particle's map is a complete ``FANOUT``-ary tree of depth ``depth`` whose leaf positions are
landmark slots (slot ``s`` is reached by its base-``FANOUT`` digits, most significant first; wide
nodes keep the tree shallow, as in persistent vectors) and whose leaves point at records in a
shared pool (a 2-vector mean and a 2x2 covariance each, and counts of sightings and of misses).
An update writes new records and copies only the root-to-leaf paths it changes (O(log N) nodes
per changed landmark per particle); resampling copies root indices only (O(1) per particle), so
particles drawn from one parent share every subtree neither has changed since. All operations
are vectorised over particles. Unreachable nodes and records are collected when a pool fills.
"""

import numpy as np

EMPTY = -1  # a missing child or leaf: no landmark in that slot
BITS = 4
FANOUT = 1 << BITS  # children per node


class LandmarkForest:
    """Copy-on-write landmark maps of ``particles`` particles, all empty at first."""

    def __init__(self, particles: int, capacity: int = 1024):
        self.depth = 1
        self.roots = np.full(particles, EMPTY, dtype=np.int64)
        self._child = np.full((capacity, FANOUT), EMPTY, dtype=np.int64)
        self._nodes = 0
        self.mean = np.zeros((capacity, 2))
        self.cov = np.zeros((capacity, 2, 2))
        self.seen = np.zeros(capacity, dtype=np.int64)
        self.missed = np.zeros(capacity, dtype=np.int64)
        self._records = 0

    @property
    def particles(self) -> int:
        return len(self.roots)

    @property
    def slots(self) -> int:
        """Slots the trees can hold now (they deepen as higher slots are written)."""
        return 1 << (BITS * self.depth)

    def resample(self, parents: np.ndarray) -> None:
        """Particle ``i`` takes the map of particle ``parents[i]`` (shared, not copied)."""
        self.roots = self.roots[parents]

    # -- reading --------------------------------------------------------------------------------
    def find(self, slots: np.ndarray, particles: np.ndarray | None = None) -> np.ndarray:
        """Record index (or EMPTY) of landmark ``slots[i, j]`` of particle ``particles[i]``
        (default: every particle, one row each); ``slots`` (m, k) -> (m, k)."""
        slots = np.asarray(slots, dtype=np.int64)
        roots = self.roots if particles is None else self.roots[particles]
        node = np.broadcast_to(roots[:, None], slots.shape).copy()
        node[slots >= self.slots] = EMPTY
        for level in range(self.depth):
            digit = (slots >> (BITS * (self.depth - 1 - level))) & (FANOUT - 1)
            live = node >= 0
            node = np.where(live, self._child[np.where(live, node, 0), digit], EMPTY)
        return node

    # -- writing --------------------------------------------------------------------------------
    def write(self, particle: np.ndarray, slot: np.ndarray, mean: np.ndarray, cov: np.ndarray,
              seen: np.ndarray, missed: np.ndarray) -> None:
        """Set slot ``slot[i]`` of particle ``particle[i]`` to a new record (``mean[i]``,
        ``cov[i]``, ``seen[i]``, ``missed[i]``), copying the paths that change. A (particle,
        slot) pair given twice keeps the last."""
        self._assign(particle, slot, (mean, cov, seen, missed))

    def remove(self, particle: np.ndarray, slot: np.ndarray) -> None:
        """Empty slot ``slot[i]`` of particle ``particle[i]``."""
        self._assign(particle, slot, None)

    def _assign(self, particle, slot, records) -> None:
        particle = np.asarray(particle, dtype=np.int64)
        slot = np.asarray(slot, dtype=np.int64)
        if len(slot) == 0:
            return
        while int(slot.max()) >= self.slots:
            self._deepen()
        depth = self.depth
        # leaf keys (particle, slot) as one integer; deduplicated keeping the last occurrence
        key = (particle << (BITS * depth)) | slot
        leaf_key, first_of_reversed = np.unique(key[::-1], return_index=True)
        pick = len(key) - 1 - first_of_reversed
        # the nodes to copy: one per (particle, prefix) at each level
        levels = [np.unique(leaf_key >> (BITS * (depth - level))) for level in range(depth)]
        self._reserve(sum(len(k) for k in levels), len(pick) if records is not None else 0)
        if records is None:
            leaf_record = np.full(len(pick), EMPTY, dtype=np.int64)
        else:
            leaf_record = np.arange(self._records, self._records + len(pick))
            self._records += len(pick)
            for store, values in zip((self.mean, self.cov, self.seen, self.missed), records):
                store[leaf_record] = np.asarray(values)[pick]
        fresh_parent = None
        for level, keys in enumerate(levels):
            fresh = np.arange(self._nodes, self._nodes + len(keys))
            self._nodes += len(keys)
            if level == 0:
                old = self.roots[keys]
                self.roots[keys] = fresh
            else:
                parent = fresh_parent[np.searchsorted(levels[level - 1], keys >> BITS)]
                digit = keys & (FANOUT - 1)
                old = self._child[parent, digit]
                self._child[parent, digit] = fresh
            live = old >= 0
            self._child[fresh] = EMPTY
            self._child[fresh[live]] = self._child[old[live]]
            fresh_parent = fresh
        parent = fresh_parent[np.searchsorted(levels[-1], leaf_key >> BITS)]
        self._child[parent, leaf_key & (FANOUT - 1)] = leaf_record

    # -- storage --------------------------------------------------------------------------------
    def _deepen(self) -> None:
        """FANOUT times the slots: every tree becomes the first subtree of a new root."""
        self._reserve(self.particles, 0)
        fresh = np.arange(self._nodes, self._nodes + self.particles)
        self._nodes += self.particles
        self._child[fresh] = EMPTY
        self._child[fresh, 0] = self.roots
        self.roots = fresh
        self.depth += 1

    def _reserve(self, nodes: int, records: int) -> None:
        """Room for ``nodes`` more nodes and ``records`` more records: collects the unreachable
        ones first if a pool is full, and grows a pool still more than half full after that."""
        if self._nodes + nodes <= len(self._child) and self._records + records <= len(self.mean):
            return
        self.collect()
        if self._nodes + nodes > len(self._child) // 2:
            grown = np.full((2 * (self._nodes + nodes), FANOUT), EMPTY, dtype=np.int64)
            grown[: self._nodes] = self._child[: self._nodes]
            self._child = grown
        if self._records + records > len(self.mean) // 2:
            size = 2 * (self._records + records)
            for name in ("mean", "cov", "seen", "missed"):
                old = getattr(self, name)
                new = np.zeros((size, *old.shape[1:]), dtype=old.dtype)
                new[: self._records] = old[: self._records]
                setattr(self, name, new)

    def collect(self) -> None:
        """Drop the nodes and records no particle's tree reaches any more (renumbering the rest)."""
        level = np.unique(self.roots[self.roots >= 0])
        reached = [level]
        for _ in range(self.depth - 1):
            children = self._child[level].ravel()
            level = np.unique(children[children >= 0])
            reached.append(level)
        leaves = self._child[level].ravel()
        records = np.unique(leaves[leaves >= 0])
        nodes = np.concatenate(reached)
        remap = np.full(self._nodes, EMPTY, dtype=np.int64)
        remap[nodes] = np.arange(len(nodes))
        record_remap = np.full(self._records, EMPTY, dtype=np.int64)
        record_remap[records] = np.arange(len(records))
        child = self._child[nodes]
        inner = len(nodes) - len(level)  # nodes above the last level point at nodes
        top, bottom = child[:inner], child[inner:]
        top[top >= 0] = remap[top[top >= 0]]
        bottom[bottom >= 0] = record_remap[bottom[bottom >= 0]]
        self._child[: len(nodes)] = child
        self._child[len(nodes):] = EMPTY
        self._nodes = len(nodes)
        live_roots = self.roots >= 0
        self.roots[live_roots] = remap[self.roots[live_roots]]
        self.mean[: len(records)] = self.mean[records]
        self.cov[: len(records)] = self.cov[records]
        self.seen[: len(records)] = self.seen[records]
        self.missed[: len(records)] = self.missed[records]
        self._records = len(records)

    @property
    def stored(self) -> tuple[int, int]:
        """(nodes, records) in the pools, reachable or not: the memory in use."""
        return self._nodes, self._records
