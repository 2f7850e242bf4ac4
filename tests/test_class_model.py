"""class_model.py: the Dirichlet-categorical class model (label 0 = no object), by the numbers."""

from __future__ import annotations

import numpy as np
import pytest

from npslam_cli.core.class_model import class_posterior, dirichlet_prior, label_evidence, log_predictive
from npslam_cli.core.optimize.scores import class_join, class_new

ALPHA = dirichlet_prior(2, 0.5, 0.1)  # (alpha_0, alpha_1, alpha_2)


def test_prior_and_evidence():
    """alpha = (0.5, 0.1, 0.1); a score q puts q on its label and 1 - q on label 0 (soft), or 1 on its label."""
    np.testing.assert_allclose(ALPHA, [0.5, 0.1, 0.1])
    labels, scores = np.array([1, 2]), np.array([0.9, 0.6])
    np.testing.assert_allclose(label_evidence(labels, scores, 2, True), [[0.1, 0.9, 0.0], [0.4, 0.0, 0.6]])
    np.testing.assert_allclose(label_evidence(labels, scores, 2, False), [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def test_posterior_numbers():
    """Posterior mean of Dir(alpha + counts): counts (1, 3, 0) give (1.5, 3.1, 0.1) / 4.7; no counts give the
    prior mean; many hard counts of label 1 drive p(1) to 1."""
    np.testing.assert_allclose(class_posterior(ALPHA, np.array([1.0, 3.0, 0.0])), [[1.5 / 4.7, 3.1 / 4.7, 0.1 / 4.7]])
    np.testing.assert_allclose(class_posterior(ALPHA, np.zeros(3)), [[0.5 / 0.7, 0.1 / 0.7, 0.1 / 0.7]])
    rows = class_posterior(ALPHA, np.array([[0.0, 1000.0, 0.0], [2.0, 0.0, 0.0]]))
    assert rows[0, 1] > 0.999 and rows[1, 0] == pytest.approx(2.5 / 2.7)
    np.testing.assert_allclose(rows.sum(axis=1), 1.0)


def test_false_positive_posterior_crosses_tau():
    """Three detections scored 0.2 (soft counts 2.4 on label 0): p(label 0) = 2.9 / 3.7 > tau = 0.5, so the
    object is pruned; scored 0.9 it is 0.8 / 3.7 and stays."""
    for q, p0 in ((0.2, 2.9 / 3.7), (0.9, 0.8 / 3.7)):
        counts = label_evidence(np.ones(3, dtype=np.int64), np.full(3, q), 2, True).sum(axis=0)
        assert class_posterior(ALPHA, counts)[0, 0] == pytest.approx(p0)


def test_hard_predictive_numbers():
    """Hard counts: the predictive of the next label is (alpha_s + n_s) / (|alpha| + n)."""
    counts = np.array([[0.0, 2.0, 0.0], [1.0, 0.0, 1.0]])
    np.testing.assert_allclose(np.exp(log_predictive(ALPHA, counts, 1, 1.0, False)), [2.1 / 2.7, 0.1 / 2.7])
    np.testing.assert_allclose(np.exp(log_predictive(ALPHA, counts, 2, 0.3, False)), [0.1 / 2.7, 1.1 / 2.7])


@pytest.mark.parametrize("q", [0.0, 0.35, 0.9, 1.0])
def test_soft_predictive_is_the_mixture(q):
    """Soft counts: a detection of score q is its label with probability q and label 0 otherwise, so its
    predictive is q pred(label) + (1 - q) pred(0), each pred the hard one."""
    counts = np.array([[0.3, 2.7, 0.0], [0.0, 0.0, 0.0], [4.0, 0.5, 1.5]])
    total = ALPHA.sum() + counts.sum(axis=1)
    mixture = q * (ALPHA[1] + counts[:, 1]) / total + (1 - q) * (ALPHA[0] + counts[:, 0]) / total
    np.testing.assert_allclose(np.exp(log_predictive(ALPHA, counts, 1, q, True)), mixture, rtol=1e-12)
    if q == 1.0:  # all weight on the label: the hard predictive
        np.testing.assert_allclose(log_predictive(ALPHA, counts, 1, q, True), log_predictive(ALPHA, counts, 1, q, False))


def test_one_detection_group_evidence_is_the_predictive():
    """The group form (scores.class_join, Dirichlet-multinomial) of a single hard detection equals the
    predictive; class_new is the same under the prior alone."""
    counts = np.array([[1.0, 3.0, 0.0], [0.0, 0.0, 2.0]])
    one = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(class_join(ALPHA, counts, one), log_predictive(ALPHA, counts, 2, 1.0, False), rtol=1e-12)
    assert class_new(ALPHA, one) == pytest.approx(float(np.log(0.1 / 0.7)))
