"""The gtsam factor graph behind a small wrapper, so association code never touches gtsam types.

Poses are Pose2 (planar logs) or Pose3; objects are Point2 or Point3. A pose-to-object position
measurement (a centroid in the sensor frame with a Cartesian covariance) becomes a native
BearingRangeFactor with the covariance carried into bearing/range by first-order propagation.
The parts: `symbols` (keys, kernels), `held` (variables held by a weak prior), `batch` (PoseGraph), `incremental`
(IncrementalGraph, ISAM2).
"""

from __future__ import annotations

from npslam_cli.core.graph.batch import PoseGraph  # noqa: F401
from npslam_cli.core.graph.held import _HELD, _INDETERMINATE, _REMEDIES, HOLD_SIGMA, MAX_HOLDS, Held, collect_held, indeterminate_variable  # noqa: F401
from npslam_cli.core.graph.incremental import IncrementalGraph  # noqa: F401
from npslam_cli.core.graph.symbols import _KERNELS, _T, L, X, pose2_matrices  # noqa: F401
