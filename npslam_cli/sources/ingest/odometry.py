"""Odometry for an ingested recording: RGB-D visual odometry with open3d, or a TUM trajectory.

`rgbd_odometry` registers every frame to the one before it in two steps: an initial guess from
ORB features matched between the two colour images and OpenCV's PnP RANSAC on the previous
frame's depth (it copes with the large motions between keyframes), refined by open3d's hybrid
(photometric + geometric) RGB-D odometry. Without enough PnP inliers the guess is the previous
step's motion. Where open3d reports no convergence (or a frame lacks colour or depth) the
documented fallback is the PnP estimate when there is one, else constant velocity (the step
repeats the previous step's motion; identity for the first). The first pose is the identity
(the `odom` frame is the first camera pose).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import pandas as pd

from npslam_cli.config import IngestConfig
from npslam_cli.core.geometry import POSE_COLUMNS, from_matrices
from npslam_cli.sources.ingest import Frame, Intrinsics


@dataclass
class OdometryResult:
    poses: pd.DataFrame
    failed_steps: list[int]  # frame k whose step k-1 -> k fell back to constant velocity


def _rgbd(frame: Frame, cfg: IngestConfig) -> object | None:
    import cv2
    import open3d as o3d

    rgb, depth = frame.load_rgb(), frame.load_depth()
    if rgb is None or depth is None or rgb.shape[:2] != depth.shape[:2]:
        return None
    f = cfg.rgbd_downscale
    if f > 1:  # area-averaged colour; depth by its nearest pixel (averaging would blend an edge's two sides)
        size = (rgb.shape[1] // f, rgb.shape[0] // f)
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        depth = np.ascontiguousarray(depth[f // 2::f, f // 2::f][:size[1], :size[0]])
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(cast(Any, np.ascontiguousarray(rgb))),
        o3d.geometry.Image(cast(Any, np.ascontiguousarray(depth, dtype=np.float32))),
        depth_scale=1.0, depth_trunc=cfg.max_depth, convert_rgb_to_intensity=True)


MIN_PNP_INLIERS = 12


def pnp_guess(rgb_prev: np.ndarray | None, depth_prev: np.ndarray | None, rgb_cur: np.ndarray | None,
              intr: Intrinsics, cfg: IngestConfig) -> np.ndarray | None:
    """T_{k-1 <- k} from ORB matches and PnP RANSAC (3D points of frame k-1, pixels of frame k), or None."""
    import cv2

    if rgb_prev is None or depth_prev is None or rgb_cur is None:
        return None
    orb = cv2.ORB.create(nfeatures=cfg.rgbd_features)
    g0, g1 = cv2.cvtColor(rgb_prev, cv2.COLOR_RGB2GRAY), cv2.cvtColor(rgb_cur, cv2.COLOR_RGB2GRAY)
    k0, d0 = orb.detectAndCompute(g0, None)
    k1, d1 = orb.detectAndCompute(g1, None)
    if d0 is None or d1 is None:
        return None
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d0, d1)
    obj, img = [], []
    for m in matches:
        u, v = k0[m.queryIdx].pt
        z = float(depth_prev[int(round(v)) % depth_prev.shape[0], int(round(u)) % depth_prev.shape[1]])
        if cfg.min_depth < z < cfg.max_depth:
            obj.append(((u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z))
            img.append(k1[m.trainIdx].pt)
    if len(obj) < MIN_PNP_INLIERS:
        return None
    K = np.array([[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1.0]])
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(np.array(obj), np.array(img), K, None, iterationsCount=200,
                                                 reprojectionError=3.0, confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inliers is None or len(inliers) < MIN_PNP_INLIERS:
        return None
    T = np.eye(4)  # x_k = R x_{k-1} + t: the pose of k-1 in k; invert for the pose of k in k-1
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return np.asarray(np.linalg.inv(T))


def _step(src: object | None, dst: object | None, intr: Intrinsics, cfg: IngestConfig,
          init: np.ndarray) -> tuple[bool, np.ndarray]:
    """T_{k-1 <- k}: the pose of frame k (src) in frame k-1 (dst)."""
    import open3d as o3d

    if src is None or dst is None:
        return False, init
    f = cfg.rgbd_downscale
    # pixel centres of the downscaled image: (u + 0.5) / f - 0.5 of the full one's
    cam = o3d.camera.PinholeCameraIntrinsic(intr.width // f, intr.height // f, intr.fx / f, intr.fy / f,
                                            (intr.cx + 0.5) / f - 0.5, (intr.cy + 0.5) / f - 0.5)
    opt = o3d.pipelines.odometry.OdometryOption(iteration_number_per_pyramid_level=o3d.utility.IntVector(
        list(cfg.rgbd_iterations)))
    opt.depth_diff_max = cfg.rgbd_max_depth_diff
    opt.depth_min = cfg.min_depth
    opt.depth_max = cfg.max_depth
    ok, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
        src, dst, cam, init, o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm(), opt)
    return bool(ok), np.asarray(T)


@contextmanager
def _one_open3d_thread() -> Iterator[None]:
    """open3d's RGB-D odometry on one thread: its TBB reductions sum in an order that varies between runs on
    several (poses 1e-13 m apart), one thread gives the same bytes every run. Afterwards open3d's automatic
    thread count again."""
    import open3d as o3d

    o3d.utility.set_max_threads(1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(0)


def rgbd_odometry(frames: list[Frame], intr: Intrinsics, cfg: IngestConfig,
                  progress: Callable[[int, int], None] | None = None) -> OdometryResult:
    """Chained frame-to-frame RGB-D odometry (see the module docstring for the fallback). The steps are
    independent given their PnP guesses, so they run on the worker threads too (open3d releases the GIL in
    its odometry), each on one open3d thread: the same bytes every run whatever the thread count."""
    workers = cfg.workers or None
    n = len(frames)
    done = [0]

    def pair(k: int) -> tuple[np.ndarray | None, tuple[bool, np.ndarray] | None]:
        guess = pnp_guess(frames[k - 1].load_rgb(), frames[k - 1].load_depth(), frames[k].load_rgb(), intr, cfg)
        src, dst = _rgbd(frames[k], cfg), _rgbd(frames[k - 1], cfg)
        if src is None or dst is None:
            return guess, None
        return guess, _step(src, dst, intr, cfg, guess if guess is not None else np.eye(4))

    with _one_open3d_thread(), ThreadPoolExecutor(max_workers=workers) as pool:
        results = []
        for res in pool.map(pair, range(1, n)):
            results.append(res)
            done[0] += 1
            if progress:
                progress(done[0], n - 1)
    T = [np.eye(4)]
    failed: list[int] = []
    prev_step = np.eye(4)
    for k, (guess, solved) in enumerate(results, start=1):
        if solved is not None and solved[0]:
            step = solved[1]
        else:
            failed.append(k)
            step = guess if guess is not None else prev_step
        T.append(T[-1] @ step)
        prev_step = step
    df = pd.DataFrame(from_matrices(np.stack(T)), columns=POSE_COLUMNS)
    df.insert(0, "stamp", [f.stamp for f in frames])
    df.insert(0, "frame", np.arange(n, dtype=np.int64))
    return OdometryResult(df, failed)
