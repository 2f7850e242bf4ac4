"""The minimum-cost assignment of rows to columns (scipy's `linear_sum_assignment`), with the case that needs no
search answered without it.

When every row of a matrix with at least as many columns as rows has a strictly cheapest column and no two rows share
one, that is the assignment: each row at its own minimum reaches the sum of the row minima, which no assignment can
go below, and any other assignment misses a row's minimum. It is therefore scipy's answer too, the only optimum
(the same with rows and columns exchanged). Within a frame this is the common case, as
with a few detections and the tracklets they continue (the paper scene: every one of its 507 frames). scipy.optimize,
about 0.1 s of a process's start-up on top of what the stages import anyway, is imported only for a frame whose rows
compete for a column, or whose costs tie."""

from __future__ import annotations

import numpy as np


def min_cost_assignment(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """scipy.optimize.linear_sum_assignment(cost): row and column indices of a minimum-cost assignment, the rows
    ascending (module docstring)."""
    c = np.asarray(cost, dtype=float)
    if c.ndim == 2 and c.size and np.isfinite(c).all():
        wide = c.shape[0] <= c.shape[1]
        best = _own_minima(c if wide else c.T)
        if best is not None:
            if wide:
                return np.arange(c.shape[0]), best
            order = np.argsort(best)
            return best[order], order
    from scipy.optimize import linear_sum_assignment  # (a frame whose rows compete: the search)

    rows, cols = linear_sum_assignment(cost)
    return np.asarray(rows), np.asarray(cols)


def _own_minima(c: np.ndarray) -> np.ndarray | None:
    """Each row's strictly cheapest column when no two rows share one, else None (rows <= columns)."""
    best = c.argmin(axis=1)
    if len(np.unique(best)) < len(best):
        return None
    if c.shape[1] > 1:
        two = np.partition(c, 1, axis=1)
        if not np.all(two[:, 0] < two[:, 1]):
            return None
    return best
