"""The error a look shares: a detector's centroid of one object seen in one pass (the same partial view, frame
after frame: the front of a chair, the near half of a table) is off by nearly the same amount in every frame of
the pass, and by another amount on the next pass. Within a pass such an error cancels between two detections;
between passes it does not, and a model without it reads the differences between passes as drift, so the
objects bend an exact trajectory to fit them.

The shared error is a variance component of its own, s_b C (C the detection's stated covariance, which ingest
scales with the object's size), in the pairs' fit (`noise.fit_noise`): a pair of detections from two passes has
cov(w_j - w_i) = (s_c + s_b)(C_i + C_j) + drift(b - a), a pair within one pass (s_c (C_i + C_j) + drift); the
drift grows with the gap between the frames and the shared error does not, which is what separates them.

In the graph, a look of n detections with a shared error is worth its mean: cov = C (s_c / n + s_b). Each of its
n factors is therefore built with the covariance C (s_c + n s_b), which gives the look's n factors together
exactly that information about the object (`look_factor_covariances`). The association compares a detection with an
object by its own noise and the error its look shares, C (s_c + s_b) (`look_shared_covariances` is s_b C), and a
look's mean with an object by C (s_c / n + s_b): the same model as the graph's factors, so a pass the graph (and the
merge of two objects, scored on the graph's marginals) puts on an object is not taken off it again by the
association, nor the other way round."""

from __future__ import annotations

import numpy as np


def look_component(c: np.ndarray, ii: np.ndarray, jj: np.ndarray, cross: np.ndarray) -> np.ndarray:
    """d(cov of w_j - w_i) / d(s_b): C_i + C_j for a pair from two looks, 0 within one."""
    return np.asarray((c[ii] + c[jj]) * cross[:, None, None])


def look_sizes(looks: np.ndarray) -> np.ndarray:
    """The number of detections in each detection's look (a look id < 0: a look of its own)."""
    n = np.ones(len(looks))
    on = looks >= 0
    if on.any():
        _, inv, counts = np.unique(looks[on], return_inverse=True, return_counts=True)
        n[on] = counts[inv]
    return n


def look_factor_covariances(cov: np.ndarray, scale: np.ndarray, look_scale: float, looks: np.ndarray | None,
                            planar: bool) -> np.ndarray | None:
    """The factor covariances for the error each look shares (module docstring): each detection's covariance
    `cov` (its class's variance scale s_c, `scale`, applied) times (s_c + n s_b) / s_c, n its look's size, s_b
    `look_scale`. None (the factors use `cov`) without a shared error or looks."""
    if look_scale <= 0.0 or looks is None:
        return None
    out = cov * ((scale + look_sizes(looks) * look_scale) / scale)[:, None, None]
    if planar:
        out[:, 2, 2] = 1.0
    return out


def look_shared_covariances(stated: np.ndarray, look_scale: float, planar: bool) -> np.ndarray:
    """s_b C: the covariance of the error a detection's look shares, from the stated covariances C (module docstring)."""
    out = stated * look_scale
    if planar:
        out[:, 2, 2] = 0.0
    return np.asarray(out)
