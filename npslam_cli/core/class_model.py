"""The Dirichlet-categorical class model of each object, with label 0 = "no object"."""

from __future__ import annotations

import numpy as np


def dirichlet_prior(n_classes: int, alpha_false: float, alpha_class: float) -> np.ndarray:
    """alpha = (alpha_0, alpha_1..alpha_C)."""
    return np.concatenate([[alpha_false], np.full(n_classes, alpha_class)])


def label_evidence(labels: np.ndarray, scores: np.ndarray, n_classes: int, soft: bool) -> np.ndarray:
    """(N, C+1) counts per detection: q on its label and 1-q on label 0 (or a hard 1)."""
    e = np.zeros((len(labels), n_classes + 1))
    idx = np.arange(len(labels))
    if soft:
        e[idx, labels] = scores
        e[idx, 0] += 1.0 - scores
    else:
        e[idx, labels] = 1.0
    return e


def class_posterior(alpha: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Posterior mean of theta_k | S ~ Dir(alpha + counts), row by row."""
    post = alpha[None, :] + np.atleast_2d(counts)
    return np.asarray(post / post.sum(axis=1, keepdims=True))


def log_predictive(alpha: np.ndarray, counts: np.ndarray, label: int, score: float, soft: bool) -> np.ndarray:
    """log p(next detection = (label, score) | counts) for each row of counts.

    With soft evidence a detection of score q is label `label` with probability q and
    label 0 otherwise, so its predictive is q * pred(label) + (1 - q) * pred(0).
    """
    counts = np.atleast_2d(counts)
    total = alpha.sum() + counts.sum(axis=1)
    pred_s = (alpha[label] + counts[:, label]) / total
    if not soft:
        return np.asarray(np.log(pred_s))
    pred_0 = (alpha[0] + counts[:, 0]) / total
    return np.asarray(np.log(score * pred_s + (1.0 - score) * pred_0))
