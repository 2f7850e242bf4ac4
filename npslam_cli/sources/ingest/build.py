"""From a recording to a measurement log: centroids per frame (in parallel), odometry, ground truth.

The back-projection runs over the frames that have boxes. open3d holds the GIL through its
filters (voxel grid, statistical outliers, DBSCAN), so threads keep only one core busy with
them: where `fork` is available (Linux) the frames go to one forked worker process per core
(`ingest.workers`, 0 = every core the process may run on), which inherit the recording and
decode their own frames; elsewhere, or for a handful of frames, to threads. Either way the
results come back in frame order, so the output does not depend on the workers.

The odometry, the ground truth and the colour camera are `recording_poses`'.
"""

from __future__ import annotations

import itertools
import math
import os
import signal
import sys
import threading
import time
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
from npslam_cli.io.artifacts import MeasurementLog, validate_table
from npslam_cli.progress import Progress
from npslam_cli.sources.ingest import Intrinsics, Recording, parse_intrinsics, read_recording
from npslam_cli.sources.ingest.backproject import Centroid, ColorCamera, axial_sigma, frame_measurements
from npslam_cli.sources.ingest.boxes import groundtruth_step_sigmas
from npslam_cli.sources.ingest.recording_poses import _ground_truth, _odometry, color_camera, sequential_opencv
from npslam_cli.sources.ingest.truth import assign_truth, read_truth_objects

FRAME_ID = "camera_color_optical_frame"


# a frame's centroids, dropped boxes, and with a detector its boxes and the detector's seconds
FrameResult = tuple[list[Centroid], Counter[str], pd.DataFrame | None, float | None]


MIN_FORK_FRAMES = 4  # fewer frames with boxes than this: threads (forking costs more than it saves)


@dataclass
class IngestResult:
    """The log, what happened on the way, and what `measurements.mcap` shows per frame."""

    log: MeasurementLog
    summary: dict[str, Any]
    centroids: list[Centroid] = field(default_factory=list)
    recording: Recording | None = None
    detections: pd.DataFrame | None = None  # the boxes the detector found (ingest.detector), DETECTION_COLUMNS
    timing: dict[str, Any] = field(default_factory=dict)  # wall times (timing.json: never hashed)


def _frame_work(rec: Recording, groups: dict[int, pd.DataFrame], cfg: IngestConfig, cam: ColorCamera | None,
                k: int) -> FrameResult:
    """One frame: its boxes (read, or found by the detector), then their centroids."""
    frame = rec.frames[k]
    if cfg.detector is None:
        return (*frame_measurements(frame, groups[k], rec.intrinsics, cfg, cam), None, None)
    from npslam_cli.sources.ingest.detections import class_names
    from npslam_cli.sources.ingest.detector import model, timed_detect

    rgb = frame.load_rgb()
    if rgb is None:
        where = Path(rec.source) / frame.name if Path(rec.source).is_dir() else Path(rec.source)
        raise InputError(where, f"frame {k}: the colour image does not decode")
    m = model(Path(cfg.detector), class_names(cfg.classes, "table"), cfg.detector_score, cfg.detector_nms)
    dets, seconds = timed_detect(m, rgb, k)
    return (*frame_measurements(frame, dets, rec.intrinsics, cfg, cam), dets, seconds)


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _back_project(rec: Recording, groups: dict[int, pd.DataFrame], cfg: IngestConfig,
                  progress: Progress | None) -> list[FrameResult]:
    """`_frame_work` of every frame, in frame order (frames without boxes give nothing; with a detector every
    frame is worked on)."""
    n = len(rec.frames)
    per_frame: list[FrameResult] = [([], Counter(), None, None) for _ in range(n)]
    todo = list(range(n)) if cfg.detector is not None else sorted(k for k in groups if 0 <= k < n)
    done = [n - len(todo)]
    lock = threading.Lock()
    cam = color_camera(cfg, rec)
    stage = "detect + back-project" if cfg.detector is not None else "back-project"

    def tick() -> None:
        with lock:
            done[0] += 1
            if progress:
                progress(stage, done[0], n)

    workers = min(cfg.workers or _cores(), max(len(todo), 1))
    if workers > 1 and len(todo) >= MIN_FORK_FRAMES and sys.platform == "linux" and \
            _in_processes(rec, groups, cfg, cam, todo, workers, per_frame, tick):
        return per_frame

    def work(k: int) -> FrameResult:
        res = _frame_work(rec, groups, cfg, cam, k)
        tick()
        return res

    with ThreadPoolExecutor(max_workers=cfg.workers or None) as pool:
        for k, res in zip(todo, pool.map(work, todo), strict=True):  # map keeps frame order
            per_frame[k] = res
    return per_frame


# What the forked workers inherit: the recording, its boxes by frame and the config, by job token.
_JOBS: dict[int, tuple[Recording, dict[int, pd.DataFrame], IngestConfig, ColorCamera | None]] = {}


_TOKENS = itertools.count()


@dataclass
class _Failed:
    """An InputError raised in a worker (its two-argument constructor does not survive pickling)."""

    path: str
    problem: str


def die_with_parent(parent: int) -> None:
    """Linux: the kernel kills this process when its parent dies (SIGKILL included), so a killed stage leaves no
    worker holding memory and its output's lock; the parent may be gone already (then exit now)."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the pool's own shutdown is all there is
        return
    if os.getppid() != parent:
        os._exit(1)


def _worker_init(parent: int) -> None:
    """In a forked worker: dies with its parent (`die_with_parent`), no console (a thread of the parent may
    have held its lock at the fork) and Ctrl-C is the parent's to handle (it cancels the frames not started yet)."""
    die_with_parent(parent)
    sys.stdout = sys.stderr = open(os.devnull, "w")  # noqa: SIM115 - lives as long as the worker
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for sig in ("SIGTERM", "SIGHUP"):
        if hasattr(signal, sig):
            signal.signal(getattr(signal, sig), signal.SIG_DFL)


def _worker_frame(token: int, k: int) -> FrameResult | _Failed:
    rec, groups, cfg, cam = _JOBS[token]
    try:
        return _frame_work(rec, groups, cfg, cam, k)
    except InputError as exc:
        return _Failed(str(exc.path), exc.problem)


def _in_processes(rec: Recording, groups: dict[int, pd.DataFrame], cfg: IngestConfig, cam: ColorCamera | None,
                  todo: list[int], workers: int,
                  per_frame: list[FrameResult], tick: Callable[[], None]) -> bool:
    """The frames `todo` on `workers` forked processes; False when no process pool can be made here
    (no POSIX semaphores in some sandboxes): then the caller uses threads."""
    import multiprocessing

    import open3d  # noqa: F401 - imported once here, not once per worker

    try:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork"),
                                   initializer=_worker_init, initargs=(os.getpid(),))
    except (OSError, ImportError, NotImplementedError, ValueError):
        return False
    token = next(_TOKENS)
    _JOBS[token] = (rec, groups, cfg, cam)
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
    from npslam_cli.sources.ingest.boxes import BOX_FORMATS, box_format, ingest_boxes

    dataset = Path(dataset)
    detections = _given(detections, cfg.detections)
    groundtruth = _given(groundtruth, cfg.groundtruth)
    boxes_only = cfg.format if cfg.format in BOX_FORMATS else box_format(dataset) if cfg.format is None else None
    if boxes_only is not None:  # boxes without depth: a bearing log (core.bearings)
        if not dataset.exists():
            raise InputError(dataset, "not found")
        log, summary = ingest_boxes(dataset, boxes_only, cfg, intrinsics if intrinsics is not None else cfg.intrinsics,
                                    groundtruth)
        return IngestResult(log, summary)
    require("open3d", "detect-ingest (the RGB-D front end: back-projection with open3d)")
    groundtruth_objects = _given(groundtruth_objects, cfg.groundtruth_objects)
    intrinsics = intrinsics if intrinsics is not None else cfg.intrinsics
    if groundtruth_objects is not None and groundtruth is None:
        raise InputError(groundtruth_objects, "ground-truth objects need the ground-truth trajectory whose frame they "
                         "are in: pass --groundtruth too")
    truth = read_truth_objects(groundtruth_objects, cfg.label) if groundtruth_objects is not None else None
    intr: Intrinsics | None = parse_intrinsics(intrinsics, dataset if dataset.is_dir() else dataset.parent) \
        if intrinsics is not None or dataset.is_dir() else None
    with sequential_opencv():
        if cfg.detector is not None:
            from npslam_cli.sources.ingest.detections import class_names
            from npslam_cli.sources.ingest.detector import load_model

            # checked here, once, so a bad model or class list is one line before any frame is read
            load_model(Path(cfg.detector), class_names(cfg.classes, "table"), cfg.detector_score, cfg.detector_nms,
                       cfg.detector_sha256)
            if detections is not None:
                raise InputError(detections, "both a detection log and a detector (ingest.detector): give one")
        rec = read_recording(dataset, cfg, intr, detections)
        gt = _ground_truth(groundtruth, rec, cfg) if groundtruth is not None else rec.groundtruth
        dets = rec.detections
        groups = {int(k): g for k, g in dets.groupby("frame")}
        n = len(rec.frames)
        per_frame = _back_project(rec, groups, cfg, progress)
    found: pd.DataFrame | None = None
    timing: dict[str, Any] = {}
    if cfg.detector is not None:
        tables = [d for _, _, d, _ in per_frame if d is not None]
        offsets = np.cumsum([0] + [len(t) for t in tables])
        for (cs, _, _, _), off in zip(per_frame, offsets[:-1], strict=True):
            for c in cs:
                c.row += int(off)  # rows of the whole detection table, as a read log's are
        found = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame(columns=dets.columns)
        rec.detections = found
        rec.n_detections_read = len(found)
        secs = np.array([t for _, _, _, t in per_frame if t is not None])
        timing["detector_ms_per_frame"] = {"mean": round(float(secs.mean()) * 1e3, 3),
                                           "median": round(float(np.median(secs)) * 1e3, 3),
                                           "max": round(float(secs.max()) * 1e3, 3), "frames": len(secs)}
    centroids = [c for cs, _, _, _ in per_frame for c in cs]
    dropped = Counter(rec.dropped)
    for _, d, _, _ in per_frame:
        dropped.update(d)
    if not centroids:
        reasons = ", ".join(f"{k}: {v}" for k, v in sorted(dropped.items())) or "no detections"
        raise InputError(dataset, f"no detection gave a measurement ({reasons})")
    t_odom = time.perf_counter()
    odom, odom_info = _odometry(cfg.odometry, rec, gt, cfg, progress)
    timing["odometry_s"] = round(time.perf_counter() - t_odom, 3)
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
    axials = [axial_sigma(float(c.xyz[2])) ** 2 for c in centroids]  # meas_sigma: the stated isotropic part's median
    s_xy, s_th = groundtruth_step_sigmas(cfg) if cfg.odometry == "groundtruth" else (cfg.odom_sigma_xy, cfg.odom_sigma_theta)
    dataset_json = {"planar": False, "classes": classes, "frame_id": FRAME_ID, "source": str(dataset),
                    "noise": {"odom_sigma_xy": s_xy, "odom_sigma_theta": s_th,
                              "meas_sigma": float(np.median([math.sqrt(max(float(np.trace(c.cov)) - axial, 0.0) / 3.0)
                                                             for c, axial in zip(centroids, axials, strict=True)]))}}
    log = MeasurementLog(meas, validate_table(odom.reset_index(drop=True), "odometry", where), dataset_json,
                         gt.reset_index(drop=True) if gt is not None else None, truth)
    with_boxes = len(groups) if found is None else int(found["frame"].nunique())
    summary = {"frames": n, "frames_with_detections": with_boxes, "detections_in": rec.n_detections_read,
               "measurements_out": len(centroids), "dropped": {k: v for k, v in sorted(dropped.items()) if v},
               "ground_truth_frames": 0 if gt is None else len(gt), "classes": classes, **odom_info, **truth_info}
    if cfg.detector is not None:
        summary["detector"] = Path(cfg.detector).name
    return IngestResult(log, summary, centroids, rec, found, timing)
