"""gtsam's keys for poses (`X`) and objects (`L`), the robust kernels by name, and Pose2 values as 4x4
matrices."""

from __future__ import annotations

from typing import Any, TypeVar

import gtsam
import numpy as np


def pose2_matrices(xyt: np.ndarray) -> np.ndarray:
    """(N, 4, 4) homogeneous matrices of (N, 3) planar poses x, y, theta (gtsam.utilities.extractPose2's rows)."""
    c, s = np.cos(xyt[:, 2]), np.sin(xyt[:, 2])
    T = np.tile(np.eye(4), (len(xyt), 1, 1))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, :2, 3] = xyt[:, :2]
    return T


X = gtsam.symbol_shorthand.X
_CHR_SHIFT, _INDEX_MASK = 56, (1 << 56) - 1  # a gtsam Symbol key: its character above bit 56, its index below


L = gtsam.symbol_shorthand.L


_T = TypeVar("_T")


_KERNELS: dict[str, Any] = {
    "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
    "huber": gtsam.noiseModel.mEstimator.Huber,
    "dcs": gtsam.noiseModel.mEstimator.DCS,
    "gemanmcclure": gtsam.noiseModel.mEstimator.GemanMcClure,
}
