"""optimize/associate.py: the detection-level CRP sweep (step 1) on constructed scenes with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from npslam_cli.core.class_model import dirichlet_prior, label_evidence
from npslam_cli.core.optimize.associate import AssociationInput, associate, compact, n_moved, same_partition

SIGMA = 0.1
LOG_P0 = float(np.log(1.0 / 100.0))  # uniform over a 10 m x 10 m area


def _input(world: np.ndarray, labels: np.ndarray | None = None, frames: np.ndarray | None = None) -> AssociationInput:
    n = len(world)
    labels = np.ones(n, dtype=np.int64) if labels is None else labels
    scores = np.full(n, 0.9)
    cov = np.tile(np.eye(2) * SIGMA**2, (n, 1, 1))
    return AssociationInput(world, cov, labels, scores, label_evidence(labels, scores, 2, True), dirichlet_prior(2, 0.5, 0.1),
                            1.0, LOG_P0, 0.999, True, frames)


def _cluster(centre: tuple[float, float], n: int, rng: np.random.Generator) -> np.ndarray:
    return np.asarray(centre) + rng.normal(0.0, 0.02, (n, 2))


def test_two_separated_clusters_give_two_objects():
    """Five detections around (0, 0) and five around (6, 0), from singletons: exactly the two clusters, ids in
    order of first measurement."""
    rng = np.random.default_rng(0)
    world = np.vstack([_cluster((0, 0), 5, rng), _cluster((6, 0), 5, rng)])
    res = associate(_input(world, frames=np.arange(10)), np.arange(10), 20)
    np.testing.assert_array_equal(res.assignment, [0] * 5 + [1] * 5)
    assert res.n_changed >= 8  # at least 4 detections of each cluster moved onto its first


def test_gate_excludes_a_far_point():
    """A same-class detection 0.8 m from a tight cluster is outside the chi-square gate (its Mahalanobis distance
    is about 53 against 13.8) and stays alone; one 0.1 m away joins."""
    rng = np.random.default_rng(1)
    base = _cluster((0, 0), 6, rng)
    far = np.vstack([base, [[0.8, 0.0]]])
    m2 = 0.8**2 / (SIGMA**2 * (1 + 1 / 6))
    assert m2 > chi2.ppf(0.999, 2)
    a = associate(_input(far, frames=np.arange(7)), np.arange(7), 20).assignment
    assert len(set(a[:6])) == 1 and a[6] != a[0]
    near = np.vstack([base, [[0.1, 0.0]]])
    b = associate(_input(near, frames=np.arange(7)), np.arange(7), 20).assignment
    assert len(set(b)) == 1


def test_one_detection_per_object_per_frame():
    """Two detections at one spot in the same frame are two objects when frames are given (mutual exclusion),
    one object without it; in distinct frames they are one object."""
    world = np.array([[0.0, 0.0], [0.02, 0.0]])
    same_frame = associate(_input(world, frames=np.array([4, 4])), np.arange(2), 20).assignment
    assert same_frame.tolist() == [0, 1]
    no_rule = associate(_input(world, frames=None), np.arange(2), 20).assignment
    assert no_rule.tolist() == [0, 0]
    other_frames = associate(_input(world, frames=np.array([4, 5])), np.arange(2), 20).assignment
    assert other_frames.tolist() == [0, 0]


@pytest.mark.parametrize("a, b, same", [
    ([0, 0, 1], [5, 5, 2], True),
    ([0, 0, 1], [1, 1, 0], True),
    ([0, 1, 1], [0, 0, 1], False),
    ([0, 0, 0], [0, 0, 1], False),
    ([2, 0, 2, 1], [7, 3, 7, 9], True),
])
def test_same_partition(a, b, same):
    """same_partition compares groupings, not ids."""
    assert same_partition(np.array(a), np.array(b)) is same


def test_compact_and_n_moved_known_answers():
    """compact numbers clusters by first measurement; n_moved counts what a one-to-one matching does not keep
    (a split of four into two and two moves two; a relabelling moves none)."""
    np.testing.assert_array_equal(compact(np.array([3, 3, 1, 7, 1])), [0, 0, 1, 2, 1])
    assert n_moved(np.array([0, 0, 0, 0]), np.array([0, 0, 1, 1])) == 2
    assert n_moved(np.array([0, 0, 1, 1]), np.array([5, 5, 4, 4])) == 0
    assert n_moved(np.array([0, 1, 2]), np.array([0, 0, 0])) == 2
    assert n_moved(np.array([], dtype=np.int64), np.array([], dtype=np.int64)) == 0
