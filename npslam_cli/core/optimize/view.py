"""What the robot saw under the current estimate, for the negative evidence (`negative`): the solved poses
and every detection in the world, and the frames that had a place well inside their view and detected
nothing near it. Only places well inside the view count (VIEW_RANGE, VIEW_FOV: the estimate's drift moves
them); a detection within NEAR of the place means the frame may have seen it; at most MAX_UNSEEN misses
count per place (misses in neighbouring frames are not independent)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

from npslam_cli.core.geometry import sensor_to_world

if TYPE_CHECKING:
    from npslam_cli.core.graph import IncrementalGraph
    from npslam_cli.core.optimize.problem import Problem

VIEW_RANGE, VIEW_FOV, NEAR, MAX_UNSEEN = 0.9, 0.8, 0.5, 5


class SolvedPoses(Protocol):
    """What a View is read from (`replay._Replay`): the problem, the graph and the first frame not yet solved."""

    p: Problem
    g: IncrementalGraph
    now: int


class View:
    """The solved poses and every detection in the world under the current estimate (read once per update)."""

    def __init__(self, rp: SolvedPoses) -> None:
        p = rp.p
        self.range = VIEW_RANGE * float(p.sensor_range)  # type: ignore[arg-type]
        self.half_fov = VIEW_FOV * float(p.sensor_fov) / 2.0  # type: ignore[arg-type]
        self.T = rp.g.solved_pose_matrices(rp.now)
        dets = np.flatnonzero(p.frame_index < len(self.T))
        dets = dets[np.argsort(p.frame_index[dets], kind="stable")]
        f = p.frame_index[dets]
        self.w = sensor_to_world(self.T[f], p.offset[dets])[:, :2]
        self.lo = np.searchsorted(f, np.arange(len(self.T)), side="left")
        self.hi = np.searchsorted(f, np.arange(len(self.T)), side="right")

    def misses(self, pts: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """(m,) frames of `frames` that had each place of `pts` (m, 2) well inside their view and detected
        nothing within NEAR of it (at most MAX_UNSEEN)."""
        frames = frames[frames < len(self.T)]
        if not len(pts) or not len(frames):
            return np.zeros(len(pts), dtype=np.int64)
        T = self.T[frames]
        rel = pts[:, None, :] - T[None, :, :2, 3]
        loc = np.einsum("fji,mfj->mfi", T[:, :2, :2], rel)
        seen = (np.hypot(loc[..., 0], loc[..., 1]) <= self.range) & (np.abs(np.arctan2(loc[..., 1], loc[..., 0]))
                                                                      <= self.half_fov)
        cols = np.flatnonzero(seen.any(axis=0))
        if len(cols):
            lo, n = self.lo[frames[cols]], self.hi[frames[cols]] - self.lo[frames[cols]]
            owner = np.repeat(np.arange(len(cols)), n)
            idx = np.repeat(lo - np.concatenate([[0], np.cumsum(n)[:-1]]), n) + np.arange(int(n.sum()))
            near = ((self.w[idx][None] - pts[:, None]) ** 2).sum(axis=-1) <= NEAR**2  # (m, D)
            hit = np.zeros((len(pts), len(cols)), dtype=np.int64)
            np.add.at(hit, (np.nonzero(near)[0], owner[np.nonzero(near)[1]]), 1)
            seen[:, cols] &= hit == 0
        return np.minimum(seen.sum(axis=1), MAX_UNSEEN)
