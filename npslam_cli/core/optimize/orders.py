"""The log played backwards: the same detections, poses and odometry with time reversed, for a second search.

np-graph's incremental association (step 2) is greedy in time: each tracklet is decided against the map the earlier
ones built. When the log lies about its noise the first loop closures are decided under a wrong model, and a wrong
early one bends everything after it. The same log in the other order meets its loop closures in another order;
np_graph keeps the answer with the higher evidence (optimize.evidence). Measured on the mismatch spec's failing
cells, the log played backwards ends right on 9 of 10 (docs/reproductions.md).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from npslam_cli.core.geometry import from_matrices, to_matrices
from npslam_cli.core.optimize.noise import NoiseEstimate
from npslam_cli.core.optimize.problem import Problem

_PER_ROW = ("label", "score", "offset", "cov", "gt_object", "graph_cov", "shared_cov", "track_shared", "track_size")


def played_backwards(p: Problem, poses: np.ndarray) -> tuple[Problem, np.ndarray, np.ndarray]:
    """The problem and poses with frame t as frame T - 1 - t, its rows in the new time order, and `perm`: row j of
    the reversed problem is row perm[j] of `p`."""
    T = len(p.odometry)
    frame = T - 1 - p.frame_index
    perm = np.lexsort((np.arange(len(frame)), frame))
    rows: dict[str, Any] = {f: None if getattr(p, f) is None else getattr(p, f)[perm] for f in _PER_ROW}
    frames = p.frames.iloc[::-1].reset_index(drop=True).copy()
    stamps = p.frames["stamp"].to_numpy(dtype=float)
    frames["stamp"] = stamps.max() + stamps.min() - frames["stamp"].to_numpy(dtype=float)
    back = replace(p, det=np.arange(len(perm)), frame_index=frame[perm], odometry=p.odometry[::-1].copy(), frames=frames,
                   _factors={}, _geometry={}, last_solution=None, **rows)
    return back, poses[::-1].copy(), perm


def to_forward(values: np.ndarray, perm: np.ndarray) -> np.ndarray:
    """Per-row values of the reversed problem in the rows of the forward one."""
    out = np.empty_like(values)
    out[perm] = values
    return out


def poses_forward(poses: np.ndarray, first: np.ndarray) -> np.ndarray:
    """The reversed problem's solved poses in forward order, moved rigidly so that the first is `first` (the reversed
    search's gauge held its own first pose, the forward's last)."""
    M = to_matrices(poses[::-1])
    fix = to_matrices(first[None])[0] @ np.linalg.inv(M[0])
    return from_matrices(fix[None] @ M)


def noise_forward(noise: NoiseEstimate) -> NoiseEstimate:
    """A noise estimated on the reversed problem as the forward one reads it (a clock error runs the other way)."""
    return replace(noise, frame_offset=-noise.frame_offset)
