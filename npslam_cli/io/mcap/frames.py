"""The frames and clock of npslam's recordings: `map -> odom -> <sensor>`, the ground truth tied to `map` by
the alignment the caller passes, and the recording's span, which every message lies in."""

from __future__ import annotations

import numpy as np

from npslam_cli.core.geometry import from_matrices
from npslam_cli.io import cdr
from npslam_cli.io.artifacts import MeasurementLog

MAP, ODOM, GROUND_TRUTH, DEFAULT_SENSOR = "map", "odom", "ground_truth", "base_link"


ODOM_GROUND_TRUTH = "odom/ground_truth"  # measurements.mcap: the ground truth as aligned to the odometry


def sensor_frame(log: MeasurementLog) -> str:
    """The camera's frame id: dataset.json's `frame_id`, else base_link."""
    return str(log.dataset.get("frame_id", DEFAULT_SENSOR))


def recording_span(log: MeasurementLog) -> tuple[float, float]:
    """The recording's first and last stamp (s): every message of npslam's MCAPs lies between them."""
    t = log.odometry["stamp"].to_numpy(dtype=float)
    return float(t.min()), float(t.max())


def _static(sec: int, nsec: int, edges: list[tuple[str, str, np.ndarray]]) -> bytes:
    return cdr.transforms(sec, nsec, [(p.encode(), c.encode(), tuple(from_matrices(T)[0].tolist())) for p, c, T in edges])


def ground_truth_edge(alignment: np.ndarray | None, child: str = GROUND_TRUTH, parent: str = MAP) -> tuple[str, str, np.ndarray]:
    """The static transform parent (map) -> ground_truth: the inverse of `alignment` (the 4x4 taking the parent
    to the ground truth's frame, as reporting.metrics.alignment gives it); None = the same frame."""
    T = np.eye(4) if alignment is None else np.asarray(alignment, dtype=float)
    return parent, child, np.linalg.inv(T)
