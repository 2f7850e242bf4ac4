"""From a recording to a measurement log: centroids per frame (in parallel), odometry, ground truth.

The back-projection runs over the frames that have boxes. open3d holds the GIL through its
filters (voxel grid, statistical outliers, DBSCAN), so threads keep only one core busy with
them: where `fork` is available (Linux) the frames go to one forked worker process per core
(`ingest.workers`, 0 = every core the process may run on), which inherit the recording and
decode their own frames; elsewhere, or for a handful of frames, to threads. Either way the
results come back in frame order, so the output does not depend on the workers.
"""

from __future__ import annotations

import itertools
import os
import signal
import sys
import threading
from collections import Counter
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.config import IngestConfig
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import MeasurementLog, read_tum, validate_table
from npslam_cli.progress import Progress
from npslam_cli.sources.ingest import Intrinsics, Recording, interpolate_poses, parse_intrinsics, read_recording
from npslam_cli.sources.ingest.backproject import Centroid, frame_measurements
from npslam_cli.sources.ingest.truth import assign_truth, read_truth_objects

FRAME_ID = "camera_color_optical_frame"

FrameResult = tuple[list[Centroid], Counter[str]]
MIN_FORK_FRAMES = 4  # fewer frames with boxes than this: threads (forking costs more than it saves)


@dataclass
class IngestResult:
    """The log, what happened on the way, and what `measurements.mcap` shows per frame."""

    log: MeasurementLog
    summary: dict[str, Any]
    centroids: list[Centroid] = field(default_factory=list)
    recording: Recording | None = None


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


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _back_project(rec: Recording, groups: dict[int, pd.DataFrame], cfg: IngestConfig,
                  progress: Progress | None) -> list[FrameResult]:
    """`frame_measurements` of every frame, in frame order (frames without boxes give nothing)."""
    n = len(rec.frames)
    per_frame: list[FrameResult] = [([], Counter()) for _ in range(n)]
    todo = sorted(k for k in groups if 0 <= k < n)
    done = [n - len(todo)]
    lock = threading.Lock()

    def tick() -> None:
        with lock:
            done[0] += 1
            if progress:
                progress("back-project", done[0], n)

    workers = min(cfg.workers or _cores(), max(len(todo), 1))
    if workers > 1 and len(todo) >= MIN_FORK_FRAMES and sys.platform == "linux" and \
            _in_processes(rec, groups, cfg, todo, workers, per_frame, tick):
        return per_frame

    def work(k: int) -> FrameResult:
        res = frame_measurements(rec.frames[k], groups[k], rec.intrinsics, cfg)
        tick()
        return res

    with ThreadPoolExecutor(max_workers=cfg.workers or None) as pool:
        for k, res in zip(todo, pool.map(work, todo), strict=True):  # map keeps frame order
            per_frame[k] = res
    return per_frame


# What the forked workers inherit: the recording, its boxes by frame and the config, by job token.
_JOBS: dict[int, tuple[Recording, dict[int, pd.DataFrame], IngestConfig]] = {}
_TOKENS = itertools.count()


@dataclass
class _Failed:
    """An InputError raised in a worker (its two-argument constructor does not survive pickling)."""

    path: str
    problem: str


def _worker_init() -> None:
    """In a forked worker: no console (a thread of the parent may have held its lock at the fork) and
    Ctrl-C is the parent's to handle (it cancels the frames not started yet)."""
    sys.stdout = sys.stderr = open(os.devnull, "w")  # noqa: SIM115 - lives as long as the worker
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for sig in ("SIGTERM", "SIGHUP"):
        if hasattr(signal, sig):
            signal.signal(getattr(signal, sig), signal.SIG_DFL)


def _worker_frame(token: int, k: int) -> FrameResult | _Failed:
    rec, groups, cfg = _JOBS[token]
    try:
        return frame_measurements(rec.frames[k], groups[k], rec.intrinsics, cfg)
    except InputError as exc:
        return _Failed(str(exc.path), exc.problem)


def _in_processes(rec: Recording, groups: dict[int, pd.DataFrame], cfg: IngestConfig, todo: list[int], workers: int,
                  per_frame: list[FrameResult], tick: Callable[[], None]) -> bool:
    """The frames `todo` on `workers` forked processes; False when no process pool can be made here
    (no POSIX semaphores in some sandboxes): then the caller uses threads."""
    import multiprocessing

    import open3d  # noqa: F401 - imported once here, not once per worker

    try:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork"),
                                   initializer=_worker_init)
    except (OSError, ImportError, NotImplementedError, ValueError):
        return False
    token = next(_TOKENS)
    _JOBS[token] = (rec, groups, cfg)
    try:
        pending: dict[Future[FrameResult | _Failed], int] = {pool.submit(_worker_frame, token, k): k for k in todo}
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                res = fut.result()
                if isinstance(res, _Failed):
                    raise InputError(res.path, res.problem)
                per_frame[pending.pop(fut)] = res
                tick()
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        _JOBS.pop(token, None)
    pool.shutdown(wait=True)
    return True


def _given(value: str | Path | None, setting: str | None) -> Path | None:
    chosen = value if value is not None else setting
    return Path(chosen) if chosen is not None else None


def ingest(dataset: Path, cfg: IngestConfig, detections: Path | None = None, intrinsics: str | None = None,
           groundtruth: Path | None = None, progress: Progress | None = None,
           groundtruth_objects: Path | None = None) -> IngestResult:
    """detect-ingest without the writing: the measurement log of a recording. The files (`detections`,
    `intrinsics`, `groundtruth`, `groundtruth_objects`) default to the config's settings of those names."""
    from npslam_cli.extras import require

    require("open3d", "detect-ingest (the RGB-D front end: back-projection with open3d)")
    dataset = Path(dataset)
    detections = _given(detections, cfg.detections)
    groundtruth = _given(groundtruth, cfg.groundtruth)
    groundtruth_objects = _given(groundtruth_objects, cfg.groundtruth_objects)
    intrinsics = intrinsics if intrinsics is not None else cfg.intrinsics
    if groundtruth_objects is not None and groundtruth is None:
        raise InputError(groundtruth_objects, "ground-truth objects need the ground-truth trajectory whose frame they "
                         "are in: pass --groundtruth too")
    truth = read_truth_objects(groundtruth_objects, cfg.label) if groundtruth_objects is not None else None
    intr: Intrinsics | None = parse_intrinsics(intrinsics, dataset if dataset.is_dir() else dataset.parent) \
        if intrinsics is not None or dataset.is_dir() else None
    rec = read_recording(dataset, cfg, intr, detections)
    gt = _ground_truth(groundtruth, rec, cfg) if groundtruth is not None else None
    dets = rec.detections
    groups = {int(k): g for k, g in dets.groupby("frame")}
    n = len(rec.frames)
    per_frame = _back_project(rec, groups, cfg, progress)
    centroids = [c for cs, _ in per_frame for c in cs]
    dropped = Counter(rec.dropped)
    for _, d in per_frame:
        dropped.update(d)
    if not centroids:
        reasons = ", ".join(f"{k}: {v}" for k, v in sorted(dropped.items())) or "no detections"
        raise InputError(dataset, f"no detection gave a measurement ({reasons})")
    odom, odom_info = _odometry(cfg.odometry, rec, gt, cfg, progress)
    stamps = np.array([f.stamp for f in rec.frames])
    meas = pd.DataFrame({
        "det": np.arange(len(centroids), dtype=np.int64),
        "frame": np.array([c.frame for c in centroids], dtype=np.int64),
        "stamp": stamps[[c.frame for c in centroids]],
        "label": [c.label for c in centroids],
        "score": [c.score for c in centroids],
        "x": [float(c.xyz[0]) for c in centroids], "y": [float(c.xyz[1]) for c in centroids],
        "z": [float(c.xyz[2]) for c in centroids],
        "cov": [c.cov.reshape(-1).tolist() for c in centroids],
        "n_points": np.array([c.n_points for c in centroids], dtype=np.int64),
        "x1": [c.box[0] for c in centroids], "y1": [c.box[1] for c in centroids],
        "x2": [c.box[2] for c in centroids], "y2": [c.box[3] for c in centroids],
    })
    truth_info: dict[str, Any] = {}
    if truth is not None:
        meas, assigned = assign_truth(meas, truth)
        truth_info = {"ground_truth_objects": len(truth), "gt_object": assigned}
    where = dataset / "measurements" if dataset.is_dir() else dataset
    meas = validate_table(meas, "measurements", where)
    classes = sorted(set(meas["label"]))
    dataset_json = {"planar": False, "classes": classes, "frame_id": FRAME_ID, "source": str(dataset),
                    "noise": {"odom_sigma_xy": cfg.odom_sigma_xy, "odom_sigma_theta": cfg.odom_sigma_theta,
                              "meas_sigma": cfg.centroid_sigma}}
    log = MeasurementLog(meas, validate_table(odom.reset_index(drop=True), "odometry", where), dataset_json,
                         gt.reset_index(drop=True) if gt is not None else None, truth)
    summary = {"frames": n, "frames_with_detections": len(groups), "detections_in": rec.n_detections_read,
               "measurements_out": len(centroids), "dropped": {k: v for k, v in sorted(dropped.items()) if v},
               "ground_truth_frames": 0 if gt is None else len(gt), "classes": classes, **odom_info, **truth_info}
    return IngestResult(log, summary, centroids, rec)
