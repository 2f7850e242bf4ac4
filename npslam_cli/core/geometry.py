"""Pose arithmetic in numpy. Poses are rows `x y z qx qy qz qw` (TUM/ROS order) or 4x4 matrices.

Quaternions are `qx qy qz qw` everywhere in npslam; the one conversion to gtsam's `w x y z`
order is in `npslam_cli.core.graph`.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

POSE_COLUMNS = ["x", "y", "z", "qx", "qy", "qz", "qw"]


def to_matrices(poses: np.ndarray) -> np.ndarray:
    """(N, 7) pose rows to (N, 4, 4) homogeneous matrices."""
    poses = np.atleast_2d(np.asarray(poses, dtype=float))
    T = np.tile(np.eye(4), (len(poses), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(poses[:, 3:7]).as_matrix()
    T[:, :3, 3] = poses[:, :3]
    return T


def from_matrices(T: np.ndarray) -> np.ndarray:
    """(N, 4, 4) matrices to (N, 7) pose rows with qw >= 0."""
    T = np.asarray(T, dtype=float).reshape(-1, 4, 4)
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    q[q[:, 3] < 0] *= -1.0
    return np.hstack([T[:, :3, 3], q])


def planar(x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Planar poses (x, y, yaw) as (N, 7) rows."""
    yaw = np.asarray(yaw, dtype=float)
    q = np.zeros((len(yaw), 4))
    q[:, 2] = np.sin(yaw / 2.0)
    q[:, 3] = np.cos(yaw / 2.0)
    return np.column_stack([x, y, np.zeros_like(yaw), q])


def yaw_of(poses: np.ndarray) -> np.ndarray:
    """The heading of (N, 7) pose rows (rotation about z)."""
    q = np.atleast_2d(poses)[:, 3:7]
    return np.asarray(
        np.arctan2(2.0 * (q[:, 3] * q[:, 2] + q[:, 0] * q[:, 1]), 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2))
    )


def relative(T: np.ndarray) -> np.ndarray:
    """Relative motions T_{t-1}^-1 T_t between consecutive matrices, (N-1, 4, 4)."""
    return np.asarray(np.linalg.inv(T[:-1]) @ T[1:])


def compose_chain(T0: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Dead reckoning: T0 followed by each relative step; returns (len(steps)+1, 4, 4)."""
    out = np.empty((len(steps) + 1, 4, 4))
    out[0] = T0
    for i, step in enumerate(steps):
        out[i + 1] = out[i] @ step
    return out


def sensor_to_world(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, 3) in the frames T (N, 4, 4) to the world: R o + t."""
    return np.asarray(np.einsum("nij,nj->ni", T[:, :3, :3], points) + T[:, :3, 3])


def world_to_sensor(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """World points (N, 3) seen from the frames T (N, 4, 4): h(x, l) = R^T (l - t)."""
    return np.asarray(np.einsum("nji,nj->ni", T[:, :3, :3], points - T[:, :3, 3]))


def rotate_covariances(T: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Sensor-frame covariances (N, 3, 3) into the world frame: R C R^T."""
    R = T[:, :3, :3]
    return np.asarray(R @ cov @ np.transpose(R, (0, 2, 1)))
