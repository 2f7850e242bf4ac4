"""The poses of a recording's log: its odometry (`ingest.odometry`: RGB-D odometry, the ground truth, or
the recording's own), the ground-truth trajectory, and the colour camera the centroids are in."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.config import IngestConfig
from npslam_cli.errors import ConfigError, InputError
from npslam_cli.io.artifacts import read_tum
from npslam_cli.progress import Progress
from npslam_cli.sources.ingest import Recording, interpolate_poses
from npslam_cli.sources.ingest.backproject import KINECT_V1_COLOR, ColorCamera


@contextmanager
def sequential_opencv() -> Iterator[None]:
    """OpenCV without its thread pool while frames go to forked workers: a child inherits the pool's
    bookkeeping but not its threads, and its first parallel call (the detector's forward pass) would wait
    for them forever. The workers themselves fill the cores. Afterwards OpenCV's thread count as it was."""
    import cv2

    before = cv2.getNumThreads()
    cv2.setNumThreads(0)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def color_camera(cfg: IngestConfig, rec: Recording) -> ColorCamera | None:
    """The colour camera the boxes are in, seen from the depth camera (`ingest.color_camera`); None when the
    images are registered."""
    choice = cfg.color_camera
    if choice == "auto":
        choice = "registered" if rec.registered else "kinect-v1"
    if choice == "registered":
        return None
    if choice == "kinect-v1":
        vals = list(KINECT_V1_COLOR)
    else:
        try:
            vals = [float(v) for v in choice.split(",")]
        except ValueError:
            vals = []
        if len(vals) != 4 or not all(np.isfinite(vals)) or vals[0] <= 0 or vals[1] <= 0:
            raise ConfigError(f"ingest.color_camera={choice!r}: expected registered, kinect-v1, auto or fx,fy,cx,cy")
    return ColorCamera(vals[0], vals[1], vals[2], vals[3], (cfg.color_baseline, 0.0, 0.0))


def _pose_table(poses: np.ndarray, stamps: np.ndarray, frames: np.ndarray) -> pd.DataFrame:
    df = pd.DataFrame(poses, columns=["x", "y", "z", "qx", "qy", "qz", "qw"])
    df.insert(0, "stamp", stamps)
    df.insert(0, "frame", frames.astype(np.int64))
    return df


def _ground_truth(path: Path, rec: Recording, cfg: IngestConfig) -> pd.DataFrame:
    """Ground truth at the frames: row i is frame i when the frames have no times of their own and the
    file has one row per frame (CubeSLAM's keyframes); otherwise interpolated at the frame times."""
    gt = read_tum(Path(path))
    if not rec.timed:
        if len(gt) != len(rec.frames):
            raise InputError(Path(path), f"{len(gt)} poses for {len(rec.frames)} untimed frames: with image files "
                             "named by index, the ground truth needs one row per frame")
        for f, t in zip(rec.frames, gt["stamp"].to_numpy(), strict=True):
            f.stamp = float(t)
        rec.timed = True
        return gt.assign(frame=np.arange(len(gt), dtype=np.int64))
    t = np.array([f.stamp for f in rec.frames])
    poses, ok = interpolate_poses(gt, t, cfg.gt_tolerance)
    idx = np.flatnonzero(ok)
    return _pose_table(poses[idx], t[idx], idx)


def _odometry(choice: str | None, rec: Recording, gt: pd.DataFrame | None, cfg: IngestConfig,
              progress: Progress | None) -> tuple[pd.DataFrame, dict[str, Any]]:
    t = np.array([f.stamp for f in rec.frames])
    if choice is None:
        choice = "recording" if rec.odometry is not None else "rgbd"
    if choice == "recording":
        if rec.odometry is None:
            raise InputError(Path(rec.source), "the recording has no odometry: use --odometry rgbd, groundtruth or a file")
        return rec.odometry, {"odometry": "recording"}
    if choice == "groundtruth":
        if gt is None:
            raise InputError(Path(rec.source), "--odometry groundtruth needs --groundtruth")
        if len(gt) != len(rec.frames):
            raise InputError(Path(rec.source), f"the ground truth covers {len(gt)} of {len(rec.frames)} frames")
        return gt, {"odometry": "groundtruth"}
    if choice == "rgbd":
        from npslam_cli.sources.ingest.odometry import rgbd_odometry

        res = rgbd_odometry(rec.frames, rec.intrinsics, cfg, (lambda k, n: progress("rgbd odometry", k, n)) if progress else None)
        return res.poses, {"odometry": "rgbd", "odometry_failed_steps": res.failed_steps,
                           "odometry_fallback": "constant velocity"}
    src = read_tum(Path(choice))
    poses, ok = interpolate_poses(src, t, cfg.gt_tolerance)
    if not ok.all():
        k = int(np.flatnonzero(~ok)[0])
        raise InputError(Path(choice), f"the trajectory does not cover frame {k} at t={t[k]:.3f}")
    return _pose_table(poses, t, np.arange(len(t))), {"odometry": str(choice)}
