"""The map's objects as arrays, for the candidate and duplicate searches of the incremental level."""

from __future__ import annotations

import numpy as np


class ObjectIndex:
    """The map's objects as arrays (one row per object id), so the candidate and duplicate searches
    filter every object at once in numpy instead of visiting each in Python (O(K) per query, but no
    Python loop over K). `_Replay._index` keeps it in step with `MapObject`."""

    def __init__(self, d: int, n_labels: int) -> None:
        self.d, self.n_labels, self.cap = d, n_labels, 0
        dp = 3 if d == 2 else 6
        self.fresh = False  # pos of the solved objects read since the last update
        self.updates_since_full = 0
        self.pos = np.zeros((0, d))
        self.counts = np.zeros((0, n_labels))
        self.n_members = np.zeros(0, dtype=np.int64)
        self.n_tracklets = np.zeros(0, dtype=np.int64)
        self.last = np.zeros(0, dtype=np.int64)
        self.label = np.zeros(0, dtype=np.int64)
        self.alive = np.zeros(0, dtype=bool)
        self.kept = np.zeros(0, dtype=bool)
        self.solved = np.zeros(0, dtype=bool)
        self.local_var = np.zeros(0)
        self.bound = np.zeros(0)
        # the exact joint marginal of the object and a reference pose from the last decision group it was a
        # candidate in (`candidates.group`): rel_rf the pose (-1: none yet), rel_P over (pose tangent, object)
        self.rel_rf = np.full(0, -1, dtype=np.int64)
        self.rel_P = np.zeros((0, dp + d, dp + d))

    def grow(self, n: int) -> None:
        if n <= self.cap:
            return
        cap = max(n, 2 * self.cap, 64)
        for name in ("pos", "counts", "n_members", "n_tracklets", "last", "label", "alive", "kept", "solved",
                     "local_var", "bound", "rel_rf", "rel_P"):
            old = getattr(self, name)
            new = np.full((cap, *old.shape[1:]), -1 if name == "rel_rf" else 0, dtype=old.dtype)
            new[: len(old)] = old
            setattr(self, name, new)
        self.cap = cap
