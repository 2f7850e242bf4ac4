"""The detection pairs np-graph's noise is estimated from (`noise.fit_noise`): two detections almost surely of one
object, within a pass (a tracklet) or across two passes of one object (a loop closed between them)."""

from __future__ import annotations

import numpy as np


def tracklet_pairs(members: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Detection pairs (earlier, later) of each tracklet of 3 or more detections, at lags 1, 2, 4, ... in it."""
    ii: list[np.ndarray] = []
    jj: list[np.ndarray] = []
    for m in members:
        if len(m) < 3:
            continue
        lag = 1
        while lag < len(m):
            ii.append(m[:-lag])
            jj.append(m[lag:])
            lag *= 2
    if not ii:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(ii), np.concatenate(jj)


def closure_pairs(assign: np.ndarray, of: np.ndarray, frame_index: np.ndarray,
                  later: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Detection pairs across the passes of one object: the last detection of each pass with the first of each of
    the object's next `later` passes (the drift over a loop, at several gaps: the drift grows with the gap, an
    error a pass shares does not)."""
    on = np.flatnonzero(assign >= 0)
    if not len(on):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = on[np.lexsort((frame_index[on], assign[on]))]
    ii, jj = [], []
    starts = np.flatnonzero(np.r_[True, (assign[order][1:] != assign[order][:-1]) | (of[order][1:] != of[order][:-1])])
    ends = np.r_[starts[1:], len(order)] - 1
    obj = assign[order][starts]
    for n in range(len(starts)):
        for m in range(n + 1, min(n + 1 + later, len(starts))):
            if obj[m] != obj[n]:
                break
            ii.append(order[ends[n]])
            jj.append(order[starts[m]])
    return np.array(ii, np.int64), np.array(jj, np.int64)


def in_time_order(frame_index: np.ndarray, ii: np.ndarray, jj: np.ndarray) -> tuple[np.ndarray, ...]:
    """The pairs with the earlier detection first, and their frames a <= b."""
    a, b = frame_index[ii], frame_index[jj]
    swap = a > b
    return np.where(swap, jj, ii), np.where(swap, ii, jj), np.minimum(a, b), np.maximum(a, b)


def drift_components(pos: np.ndarray, a: np.ndarray, b: np.ndarray, obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d(cov) / d(v_xy) = (b - a) I and d(cov) / d(v_theta) = sum_{k=a}^{b-1} |v_k|^2 I - v_k v_k^T, v_k = obj - p_k,
    from prefix sums of p_k, |p_k|^2 and p_k p_k^T."""
    d = pos.shape[1]
    z = np.zeros((1, d))
    s1 = np.vstack([z, np.cumsum(pos, axis=0)])
    s2 = np.concatenate([[0.0], np.cumsum((pos**2).sum(axis=1))])
    spp = np.concatenate([np.zeros((1, d, d)), np.cumsum(pos[:, :, None] * pos[:, None, :], axis=0)])
    n = (b - a).astype(float)
    S1 = s1[b] - s1[a]
    sq = n * (obj**2).sum(axis=1) - 2.0 * (obj * S1).sum(axis=1) + (s2[b] - s2[a])
    outer = (n[:, None, None] * obj[:, :, None] * obj[:, None, :] - obj[:, :, None] * S1[:, None, :] - S1[:, :, None] * obj[:, None, :]
             + spp[b] - spp[a])
    eye = np.eye(d)[None]
    return n[:, None, None] * eye, sq[:, None, None] * eye - outer
