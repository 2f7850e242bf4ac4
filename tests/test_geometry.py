"""geometry.py: pose rows, matrices and points, by round trips and a few values by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from npslam_cli.core.geometry import (
    compose_chain,
    from_matrices,
    planar,
    relative,
    rotate_covariances,
    sensor_to_world,
    to_matrices,
    world_to_sensor,
    yaw_of,
)


def _random_rows(n: int, rng: np.random.Generator) -> np.ndarray:
    q = Rotation.random(n, random_state=rng).as_quat()  # x y z w, as npslam's rows
    return np.column_stack([rng.uniform(-5, 5, (n, 3)), q])


def test_rows_matrices_round_trip():
    """rows -> matrices -> rows gives the same pose (the quaternion with qw >= 0, the sign flipped if needed)."""
    rows = _random_rows(50, np.random.default_rng(0))
    back = from_matrices(to_matrices(rows))
    np.testing.assert_allclose(back[:, :3], rows[:, :3], atol=1e-12)
    flip = np.where(rows[:, 6:7] < 0, -1.0, 1.0)
    np.testing.assert_allclose(back[:, 3:], rows[:, 3:] * flip, atol=1e-12)
    assert (back[:, 6] >= 0).all()
    np.testing.assert_allclose(to_matrices(back), to_matrices(rows), atol=1e-12)


def test_planar_and_yaw_round_trip():
    """planar(x, y, yaw) -> yaw_of gives yaw back in (-pi, pi]; a quarter turn's matrix by hand."""
    yaw = np.linspace(-math.pi + 1e-6, math.pi, 13)
    rows = planar(np.arange(13.0), -np.arange(13.0), yaw)
    np.testing.assert_allclose(yaw_of(rows), yaw, atol=1e-12)
    assert (rows[:, 2] == 0).all() and (rows[:, 3:5] == 0).all()
    T = to_matrices(planar(np.array([1.0]), np.array([2.0]), np.array([math.pi / 2])))[0]
    np.testing.assert_allclose(T, [[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 0], [0, 0, 0, 1]], atol=1e-12)


def test_relative_and_compose_chain_round_trip():
    """compose_chain(T0, relative(T)) rebuilds the trajectory T."""
    T = to_matrices(_random_rows(20, np.random.default_rng(1)))
    np.testing.assert_allclose(compose_chain(T[0], relative(T)), T, atol=1e-9)


def test_points_round_trip_and_by_hand():
    """world_to_sensor undoes sensor_to_world; from a pose at (1, 2) facing +y, a point 1 m ahead is at (1, 3)."""
    rng = np.random.default_rng(2)
    T = to_matrices(_random_rows(30, rng))
    p = rng.normal(0.0, 3.0, (30, 3))
    np.testing.assert_allclose(world_to_sensor(T, sensor_to_world(T, p)), p, atol=1e-12)
    T1 = to_matrices(planar(np.array([1.0]), np.array([2.0]), np.array([math.pi / 2])))
    np.testing.assert_allclose(sensor_to_world(T1, np.array([[1.0, 0.0, 0.0]])), [[1.0, 3.0, 0.0]], atol=1e-12)


def test_rotate_covariances():
    """R C R^T: eigenvalues kept, and an along-x variance turns into an along-y one under a quarter turn."""
    rng = np.random.default_rng(3)
    T = to_matrices(_random_rows(10, rng))
    a = rng.normal(size=(10, 3, 3))
    C = a @ np.transpose(a, (0, 2, 1))
    W = rotate_covariances(T, C)
    np.testing.assert_allclose(np.linalg.eigvalsh(W), np.linalg.eigvalsh(C), atol=1e-10)
    T1 = to_matrices(planar(np.array([0.0]), np.array([0.0]), np.array([math.pi / 2])))
    out = rotate_covariances(T1, np.diag([4.0, 1.0, 0.5])[None])[0]
    np.testing.assert_allclose(out, np.diag([1.0, 4.0, 0.5]), atol=1e-12)


@pytest.mark.parametrize("n", [0, 1])
def test_empty_and_single(n):
    """Empty and one-pose inputs keep their shapes."""
    rows = _random_rows(n, np.random.default_rng(4)) if n else np.zeros((0, 7))
    assert to_matrices(rows).shape == (n, 4, 4) and from_matrices(to_matrices(rows)).shape == (n, 7)
