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

The centroid's covariance (camera frame) is `sigma^2 I`, sigma = hypot(centroid_sigma,
centroid_sigma_size x the box's diagonal in meters at the centroid's depth) (a partial view moves the
centroid of an object's visible surface, the more the larger the object: on the 7-Scenes kitchen with
the true poses the measurements of one object lie a median 0.14 x that size from each other, from
0.12 for cups and tables to 0.17 for chairs, and 0.08 is that as a per-axis sigma), plus the Kinect axial depth noise along the viewing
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


@dataclass(frozen=True)
class ColorCamera:
    """The camera the boxes were found in, as the depth camera sees it: a pinhole, and the depth camera's
    position `t` in its frame (no rotation: the Kinect's two cameras are mounted parallel). A registered
    recording's is the depth camera itself (`registered`)."""

    fx: float
    fy: float
    cx: float
    cy: float
    t: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def registered(cls, intr: Intrinsics) -> ColorCamera:
        return cls(intr.fx, intr.fy, intr.cx, intr.cy)

    def same_as(self, intr: Intrinsics) -> bool:
        return (self.fx, self.fy, self.cx, self.cy) == (intr.fx, intr.fy, intr.cx, intr.cy) and not any(self.t)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Colour pixels (u, v) of points in the depth camera's frame."""
        p = points + np.asarray(self.t)
        z = np.maximum(p[:, 2], 1e-9)
        return self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy


KINECT_V1_COLOR = (525.0, 525.0, 319.5, 239.5)  # the Kinect v1's default colour intrinsics (OpenNI, ROS)


def _depth_region(bounds: tuple[int, int, int, int], intr: Intrinsics, cam: ColorCamera,
                  cfg: IngestConfig) -> tuple[int, int, int, int] | None:
    """The depth-image pixels that can see into the colour box at some depth in [min_depth, max_depth]."""
    u0, v0, u1, v1 = bounds
    zs = np.array([max(cfg.min_depth, 0.1), cfg.max_depth])
    us = [intr.cx + intr.fx * ((u - cam.cx) / cam.fx * z - cam.t[0]) / z for u in (u0, u1) for z in zs]
    vs = [intr.cy + intr.fy * ((v - cam.cy) / cam.fy * z - cam.t[1]) / z for v in (v0, v1) for z in zs]
    a0, a1 = max(int(math.floor(min(us))), 0), min(int(math.ceil(max(us))), intr.width)
    b0, b1 = max(int(math.floor(min(vs))), 0), min(int(math.ceil(max(vs))), intr.height)
    return (a0, b0, a1, b1) if a1 > a0 and b1 > b0 else None


def _box_pcd(depth: np.ndarray, bounds: tuple[int, int, int, int], intr: Intrinsics, cfg: IngestConfig,
             cam: ColorCamera | None = None) -> Any:
    """The valid depth pixels seen inside the colour box `bounds` as an open3d point cloud (depth camera
    frame), or None when there are none. Registered images: the box's own pixels. Otherwise each depth pixel
    of the region that can see into the box is back-projected and kept when the colour camera sees it inside
    the box (every pixel with its own depth: a foreground object and the wall behind it shift differently)."""
    import open3d as o3d

    registered = cam is None or cam.same_as(intr)
    region = bounds if registered else _depth_region(bounds, intr, cast(ColorCamera, cam), cfg)
    if region is None:
        return None
    u0, v0, u1, v1 = region
    crop = np.ascontiguousarray(depth[v0:v1, u0:u1], dtype=np.float32)
    crop[(crop < cfg.min_depth) | (crop > cfg.max_depth) | ~np.isfinite(crop)] = 0.0
    if not registered and cam is not None:
        vv, uu = np.nonzero(crop)
        z = crop[vv, uu].astype(np.float64)
        pts = np.column_stack([(uu + u0 - intr.cx) * z / intr.fx, (vv + v0 - intr.cy) * z / intr.fy, z])
        uc, vc = cam.project(pts)
        b0, c0, b1, c1 = bounds
        outside = (uc < b0) | (uc >= b1) | (vc < c0) | (vc >= c1)
        crop[vv[outside], uu[outside]] = 0.0
    if int(np.count_nonzero(crop)) == 0:
        return None
    o3cam = o3d.camera.PinholeCameraIntrinsic(crop.shape[1], crop.shape[0], intr.fx, intr.fy, intr.cx - u0,
                                              intr.cy - v0)
    return o3d.geometry.PointCloud.create_from_depth_image(o3d.geometry.Image(cast(Any, crop)), o3cam, depth_scale=1.0,
                                                           depth_trunc=cfg.max_depth, stride=1)


def box_cloud(depth: np.ndarray, bounds: tuple[int, int, int, int], intr: Intrinsics, cfg: IngestConfig,
              cam: ColorCamera | None = None) -> np.ndarray:
    """The valid depth pixels inside `bounds`, back-projected by open3d (N, 3) in the camera frame."""
    pcd = _box_pcd(depth, bounds, intr, cfg, cam)
    return np.zeros((0, 3)) if pcd is None else np.asarray(pcd.points)


def central(points: np.ndarray, bounds: tuple[int, int, int, int], intr: Intrinsics | ColorCamera) -> np.ndarray:
    """Mask of the points that project into the central half (in width and height) of the box (of the
    colour camera's image when `intr` is one)."""
    u0, v0, u1, v1 = bounds
    cam = intr if isinstance(intr, ColorCamera) else ColorCamera.registered(intr)
    u, v = cam.project(points)
    du, dv = (u1 - u0) / 4.0, (v1 - v0) / 4.0
    return np.asarray((u >= u0 + du) & (u <= u1 - du) & (v >= v0 + dv) & (v <= v1 - dv))


def object_points(points: Any, cfg: IngestConfig, bounds: tuple[int, int, int, int] | None = None,
                  intr: Intrinsics | ColorCamera | None = None) -> np.ndarray:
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


def centroid_sigma(xyz: np.ndarray, box: tuple[float, float, float, float], intr: Intrinsics | ColorCamera,
                   cfg: IngestConfig) -> float:
    """The stated isotropic centroid noise: hypot(centroid_sigma, centroid_sigma_size x the box's diagonal at
    the centroid's depth), the object's size in meters (a partial view moves a large object's centroid more)."""
    size = math.hypot((box[2] - box[0]) / intr.fx, (box[3] - box[1]) / intr.fy) * float(xyz[2])
    return math.hypot(cfg.centroid_sigma, cfg.centroid_sigma_size * size)


def centroid_covariance(xyz: np.ndarray, sigma: float) -> np.ndarray:
    ray = xyz / max(float(np.linalg.norm(xyz)), 1e-9)
    return sigma**2 * np.eye(3) + axial_sigma(float(xyz[2])) ** 2 * np.outer(ray, ray)


def frame_measurements(frame: Frame, dets: pd.DataFrame, intr: Intrinsics, cfg: IngestConfig,
                       cam: ColorCamera | None = None) -> tuple[list[Centroid], Counter[str]]:
    """Every box of one frame to a measurement, or to a counted reason for dropping it (`cam`: the colour
    camera the boxes are in, when it is not the depth camera)."""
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
        pcd = _box_pcd(depth, bounds, intr, cfg, cam)
        n_cloud = 0 if pcd is None else len(pcd.points)
        if n_cloud < cfg.min_points:
            dropped[FEW_POINTS] += 1
            continue
        max_z = float(np.asarray(pcd.points)[:, 2].max())  # a view of open3d's buffer, no copy
        pts = object_points(pcd, cfg, bounds, cam or intr)
        if len(pts) < cfg.min_points:
            dropped[NO_CLUSTER] += 1
            continue
        xyz = object_centre(pts, cfg.center_offset, max_z)
        out.append(Centroid(int(row), frame.index, str(label), float(score), xyz,
                            centroid_covariance(xyz, centroid_sigma(xyz, box, cam or intr, cfg)), len(pts), box,
                            pts.astype(np.float32)))
    return out, dropped
