"""A Microsoft 7-Scenes sequence folder: `frame-NNNNNN.color.png|jpg`, `frame-NNNNNN.depth.png`,
`frame-NNNNNN.pose.txt`, and `camera-intrinsics.txt` (a 3x3 matrix) when the folder has one.

The layout fixes what a TUM folder leaves open: depth is 16-bit millimetres (0 and 65535 = no reading,
whatever `ingest.depth_scale` says), frame N was recorded at N / 30 s (the dataset has no time stamps;
kept subsets such as every 3rd frame keep their numbers), and each `pose.txt` is the 4x4 camera-to-world
pose of the depth camera from KinectFusion, the dataset's ground truth: it is the recording's ground
truth unless `--groundtruth` names another. The published intrinsics (fx = fy = 585, cx = 320, cy = 240)
are the depth camera's; colour and depth are not registered (see `registration`).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from npslam_cli.config import IngestConfig
from npslam_cli.core.geometry import POSE_COLUMNS, from_matrices
from npslam_cli.errors import InputError
from npslam_cli.sources.ingest import Frame, Intrinsics, Recording, parse_intrinsics
from npslam_cli.sources.ingest.tum import image_size, load_rgb, recording_detections

FRAME_RE = re.compile(r"frame-(\d+)\.color\.(png|jpg|jpeg)$", re.IGNORECASE)
RATE_HZ = 30.0
DEPTH_SCALE = 1000.0  # millimetres
NO_DEPTH = 65535  # the dataset's other "no reading" value
# the published 7-Scenes depth intrinsics, when a folder has no camera-intrinsics.txt
SEVEN_SCENES_DEPTH = Intrinsics(585.0, 585.0, 320.0, 240.0)


def load_depth_mm(path: Path) -> np.ndarray | None:
    """A 7-Scenes depth image in meters (float32, 0 = no reading); None when missing or unreadable."""
    if not path.is_file():
        return None
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None or d.dtype != np.uint16:
        return None
    out = d.astype(np.float32)
    out[d == NO_DEPTH] = 0.0
    out /= DEPTH_SCALE
    return out


def read_pose(path: Path) -> np.ndarray:
    """One `frame-NNNNNN.pose.txt`: a 4x4 camera-to-world matrix, rotation re-orthonormalised (the files hold
    it to 4e-4 only)."""
    try:
        T = np.loadtxt(path, dtype=float)
    except ValueError as exc:
        raise InputError(path, f"expected a 4x4 matrix of numbers ({exc})") from exc
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError(path, f"expected a 4x4 matrix of finite numbers, got shape {T.shape}")
    u, _, vt = np.linalg.svd(T[:3, :3])
    R = u @ vt
    if np.linalg.det(R) < 0:
        raise InputError(path, "the rotation block is a reflection (determinant < 0)")
    T[:3, :3] = R
    return T


def _rgb_loader(path: Path) -> Callable[[], np.ndarray | None]:
    return lambda: load_rgb(path)


def _depth_loader(path: Path) -> Callable[[], np.ndarray | None]:
    return lambda: load_depth_mm(path)


def _frames(path: Path) -> list[tuple[int, Path]]:
    found = []
    for p in path.iterdir():
        m = FRAME_RE.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def parse_camera_intrinsics(path: Path) -> Intrinsics:
    """`camera-intrinsics.txt`: the 3x3 camera matrix."""
    try:
        K = np.loadtxt(path, dtype=float)
    except ValueError as exc:
        raise InputError(path, f"expected a 3x3 camera matrix ({exc})") from exc
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(path, f"expected a 3x3 camera matrix with positive focal lengths, got shape {K.shape}")
    return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))


class SevenScenes:
    """Reader of 7-Scenes sequence folders."""

    name = "7scenes"

    def detect(self, path: Path) -> bool:
        return path.is_dir() and any(FRAME_RE.match(p.name) for p in path.iterdir())

    def read(self, path: Path, cfg: IngestConfig, intrinsics: Intrinsics | None, detections: Path | None) -> Recording:
        found = _frames(path)
        if not found:
            raise InputError(path, "no frame-NNNNNN.color.png/.jpg files")
        frames = []
        for n, (number, color) in enumerate(found):
            depth = path / f"frame-{number:06d}.depth.png"
            frames.append(Frame(n, number / RATE_HZ, _rgb_loader(color), _depth_loader(depth), color.name))
        intr = intrinsics or parse_intrinsics(None, path)
        if intr is None:
            ci = path / "camera-intrinsics.txt"
            intr = parse_camera_intrinsics(ci) if ci.is_file() else SEVEN_SCENES_DEPTH
        size = image_size(path / f"frame-{found[0][0]:06d}.depth.png") if \
            (path / f"frame-{found[0][0]:06d}.depth.png").is_file() else None
        if size is not None:
            intr = Intrinsics(intr.fx, intr.fy, intr.cx, intr.cy, size[0], size[1])
        table, dropped, n_read = recording_detections(path, frames, cfg, intr, detections)
        rec = Recording(frames, intr, table, None, str(path), dropped, n_read, True)
        pose_files = [path / f"frame-{number:06d}.pose.txt" for number, _ in found]
        have = [p.is_file() for p in pose_files]
        if any(have):
            if not all(have):
                missing = pose_files[have.index(False)]
                raise InputError(missing, "not found (the other frames have a pose: each needs one)")
            T = np.stack([read_pose(p) for p in pose_files])
            gt = pd.DataFrame(from_matrices(T), columns=POSE_COLUMNS)
            gt.insert(0, "stamp", [f.stamp for f in frames])
            gt.insert(0, "frame", np.arange(len(frames), dtype=np.int64))
            rec.groundtruth = gt
        rec.registered = False
        return rec
