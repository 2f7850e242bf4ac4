"""One detection box to one object measurement: depth pixels -> open3d point cloud -> centroid.

Per box: clip it to the image (a box wholly outside is dropped), shrink it by `box_margin`,
back-project its valid depth pixels with open3d's pinhole model, downsample to `voxel_size`,
remove statistical outliers, split it with DBSCAN, and keep the cluster with the most points
in the central half of the box (the object, not the floor, wall or desk seen around and
through it: those fill the box's edges), then record the centroid, its covariance and the
number of points.

A camera sees only an object's near surface, whose centroid lies in front of the object's
centre by about half the object's depth, and moves as the camera goes round it. With objects
about as deep as they are wide, the centroid is pushed back along its viewing ray by
`center_offset` x half the cloud's lateral radius (90th percentile of the points' distance from
the ray); `center_offset: 0` keeps the plain surface centroid. On the cabinet keyframes this
takes the world-frame spread of the 51 centroids from 0.22 m to 0.12 m (RMS distance to their
mean) and their mean to within 0.04 m of the surveyed cuboid centre.

The centroid's covariance (camera frame) is `centroid_sigma^2 I` (a partial view moves the
centroid of an object's visible surface) plus the Kinect axial depth noise along the viewing
ray, sigma_z = 0.0012 + 0.0019 (z - 0.4)^2 m (Nguyen, Izadi and Lovell, 3DIMPVT 2012).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import pandas as pd

from npslam_cli.config import IngestConfig
from npslam_cli.sources.ingest import Frame, Intrinsics

OUTSIDE = "box outside the image"
NO_DEPTH = "no depth image for the frame"
FEW_POINTS = "too few valid depth points in the box"
NO_CLUSTER = "no cluster left after the outlier filters"
LOW_SCORE = "score below min_score"
DROP_REASONS = (OUTSIDE, NO_DEPTH, FEW_POINTS, NO_CLUSTER, LOW_SCORE)


@dataclass
class Centroid:
    """One measurement made from one box."""

    row: int  # row of the recording's detection table
    frame: int
    label: str
    score: float
    xyz: np.ndarray  # camera optical frame (m)
    cov: np.ndarray  # 3x3 (m^2)
    n_points: int
    box: tuple[float, float, float, float]
    points: np.ndarray  # (P, 3) float32, the object's cloud (camera frame)


def axial_sigma(z: float) -> float:
    """Kinect depth noise along the ray at depth z (m)."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def clip_box(box: tuple[float, float, float, float], intr: Intrinsics, margin: float) -> tuple[int, int, int, int] | None:
    """Integer pixel bounds [u0, u1) x [v0, v1) of the box inside the image, shrunk by `margin`; None if empty."""
    x1, y1, x2, y2 = box
    x1, x2 = max(x1, 0.0), min(x2, float(intr.width))
    y1, y2 = max(y1, 0.0), min(y2, float(intr.height))
    if x2 - x1 < 1 or y2 - y1 < 1:
        return None
    mx, my = margin * (x2 - x1), margin * (y2 - y1)
    u0, u1 = int(math.floor(x1 + mx)), int(math.ceil(x2 - mx))
    v0, v1 = int(math.floor(y1 + my)), int(math.ceil(y2 - my))
    return (u0, v0, u1, v1) if u1 > u0 and v1 > v0 else None


def _box_pcd(depth: np.ndarray, bounds: tuple[int, int, int, int], intr: Intrinsics, cfg: IngestConfig) -> Any:
    """The valid depth pixels inside `bounds` as an open3d point cloud (camera frame), or None when there are none."""
    import open3d as o3d

    u0, v0, u1, v1 = bounds
    crop = np.ascontiguousarray(depth[v0:v1, u0:u1], dtype=np.float32)
    crop[(crop < cfg.min_depth) | (crop > cfg.max_depth) | ~np.isfinite(crop)] = 0.0
    if int(np.count_nonzero(crop)) == 0:
        return None
    cam = o3d.camera.PinholeCameraIntrinsic(crop.shape[1], crop.shape[0], intr.fx, intr.fy, intr.cx - u0, intr.cy - v0)
    return o3d.geometry.PointCloud.create_from_depth_image(o3d.geometry.Image(cast(Any, crop)), cam, depth_scale=1.0,
                                                           depth_trunc=cfg.max_depth, stride=1)


def box_cloud(depth: np.ndarray, bounds: tuple[int, int, int, int], intr: Intrinsics, cfg: IngestConfig) -> np.ndarray:
    """The valid depth pixels inside `bounds`, back-projected by open3d (N, 3) in the camera frame."""
    pcd = _box_pcd(depth, bounds, intr, cfg)
    return np.zeros((0, 3)) if pcd is None else np.asarray(pcd.points)


def central(points: np.ndarray, bounds: tuple[int, int, int, int], intr: Intrinsics) -> np.ndarray:
    """Mask of the points that project into the central half (in width and height) of the box."""
    u0, v0, u1, v1 = bounds
    z = np.maximum(points[:, 2], 1e-9)
    u, v = intr.fx * points[:, 0] / z + intr.cx, intr.fy * points[:, 1] / z + intr.cy
    du, dv = (u1 - u0) / 4.0, (v1 - v0) / 4.0
    return np.asarray((u >= u0 + du) & (u <= u1 - du) & (v >= v0 + dv) & (v <= v1 - dv))


def object_points(points: Any, cfg: IngestConfig, bounds: tuple[int, int, int, int] | None = None,
                  intr: Intrinsics | None = None) -> np.ndarray:
    """The object's part of a box's cloud ((N, 3) array, or the open3d cloud itself, which saves a copy):
    voxel downsampling, statistical outlier removal, then the DBSCAN cluster with the most points in the
    box's central half (the largest cluster without `bounds`)."""
    import open3d as o3d

    pcd = points if isinstance(points, o3d.geometry.PointCloud) else \
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd = pcd.voxel_down_sample(cfg.voxel_size)
    if len(pcd.points) > cfg.outlier_neighbors:
        pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=cfg.outlier_neighbors, std_ratio=cfg.outlier_std_ratio)
    pts = np.asarray(pcd.points)
    if len(pts) == 0:
        return pts
    z_med = float(np.median(pts[:, 2]))
    eps = max(cfg.dbscan_eps, 3.0 * axial_sigma(z_med), 1.5 * cfg.voxel_size)
    labels = np.asarray(pcd.cluster_dbscan(eps=eps, min_points=cfg.dbscan_min_points, print_progress=False))
    if labels.size == 0 or labels.max() < 0:
        return np.zeros((0, 3))
    weight = labels >= 0
    if bounds is not None and intr is not None:
        inner = weight & central(pts, bounds, intr)
        weight = inner if inner.any() else weight
    best = int(np.argmax(np.bincount(labels[weight], minlength=int(labels.max()) + 1)))
    return pts[labels == best]


def object_centre(pts: np.ndarray, center_offset: float, max_z: float = np.inf) -> np.ndarray:
    """The surface centroid pushed back along its viewing ray (see the module docstring), but never
    behind `max_z`, the farthest depth seen in the box (the background around the object)."""
    c = pts.mean(axis=0)
    ray = c / max(float(np.linalg.norm(c)), 1e-9)
    q = pts - c
    lateral = np.linalg.norm(q - np.outer(q @ ray, ray), axis=1)
    push = center_offset * 0.5 * float(np.percentile(lateral, 90))
    if ray[2] > 0:
        push = min(push, max(0.0, (max_z - c[2]) / ray[2]))
    return np.asarray(c + push * ray)


def centroid_covariance(xyz: np.ndarray, sigma: float) -> np.ndarray:
    ray = xyz / max(float(np.linalg.norm(xyz)), 1e-9)
    return sigma**2 * np.eye(3) + axial_sigma(float(xyz[2])) ** 2 * np.outer(ray, ray)


def frame_measurements(frame: Frame, dets: pd.DataFrame, intr: Intrinsics,
                       cfg: IngestConfig) -> tuple[list[Centroid], Counter[str]]:
    """Every box of one frame to a measurement, or to a counted reason for dropping it."""
    dropped: Counter[str] = Counter()
    out: list[Centroid] = []
    if len(dets) == 0:
        return out, dropped
    depth = frame.load_depth()
    # plain arrays, column by column: pandas' itertuples (or a sub-frame) costs as much as a small box
    rows, labels = dets.index.to_numpy(), dets["label"].to_numpy()
    scores = dets["score"].to_numpy(dtype=float)
    xyxy = np.column_stack([dets[c].to_numpy(dtype=float) for c in ("x1", "y1", "x2", "y2")])
    for row, label, score, (x1, y1, x2, y2) in zip(rows, labels, scores, xyxy, strict=True):
        box = (float(x1), float(y1), float(x2), float(y2))
        if score < cfg.min_score:
            dropped[LOW_SCORE] += 1
            continue
        bounds = clip_box(box, intr, cfg.box_margin)
        if bounds is None:
            dropped[OUTSIDE] += 1
            continue
        if depth is None:
            dropped[NO_DEPTH] += 1
            continue
        pcd = _box_pcd(depth, bounds, intr, cfg)
        n_cloud = 0 if pcd is None else len(pcd.points)
        if n_cloud < cfg.min_points:
            dropped[FEW_POINTS] += 1
            continue
        max_z = float(np.asarray(pcd.points)[:, 2].max())  # a view of open3d's buffer, no copy
        pts = object_points(pcd, cfg, bounds, intr)
        if len(pts) < cfg.min_points:
            dropped[NO_CLUSTER] += 1
            continue
        xyz = object_centre(pts, cfg.center_offset, max_z)
        out.append(Centroid(int(row), frame.index, str(label), float(score), xyz,
                            centroid_covariance(xyz, cfg.centroid_sigma), len(pts), box, pts.astype(np.float32)))
    return out, dropped
