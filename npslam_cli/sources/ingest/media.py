"""What `measurements.mcap` shows of a detect-ingest run, per frame: the colour image as JPEG, one box per
measurement, the objects' point clouds, the depth image (uint16 millimetres) and the camera model
(`io.mcap.FrameMedia`). No file is written here; frames are decoded one at a time, as the writer asks."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING

import numpy as np

from npslam_cli.io.mcap import FrameMedia, Pinhole

if TYPE_CHECKING:
    from npslam_cli.sources.ingest import Frame, Intrinsics
    from npslam_cli.sources.ingest.backproject import Centroid
    from npslam_cli.sources.ingest.build import IngestResult

JPEG_QUALITY = 85


def jpeg(rgb: np.ndarray | None, quality: int = JPEG_QUALITY) -> bytes | None:
    """An RGB image (H, W, 3 uint8) as JPEG bytes; None without an image or when OpenCV cannot encode it."""
    if rgb is None:
        return None
    import cv2

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    return buf.tobytes() if ok else None


def measurement_media(image: bytes | None, centroids: list[tuple[int, Centroid]]) -> FrameMedia:
    """One frame's media from its image and its measurements (det, centroid): a box each, and every
    cloud's points tagged with the det they belong to."""
    if not centroids:
        return FrameMedia(image, [], np.zeros((0, 3), np.float32), np.zeros(0))
    boxes = [(det, *c.box, c.label) for det, c in centroids]
    points = np.concatenate([c.points for _, c in centroids])
    ids = np.concatenate([np.full(len(c.points), det) for det, c in centroids])
    return FrameMedia(image, boxes, points, ids)


def depth_mm(depth: np.ndarray | None) -> np.ndarray | None:
    """A depth image in meters (float, 0 or NaN = no reading) as uint16 millimetres (0 = no reading, beyond
    65.535 m clipped), the 16UC1 of ROS (REP 118)."""
    if depth is None:
        return None
    mm = np.nan_to_num(np.asarray(depth, dtype=np.float64) * 1000.0, nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.rint(mm), 0, 65535).astype(np.uint16)


def camera_model(intr: Intrinsics, rgb: np.ndarray | None, depth: np.ndarray | None) -> Pinhole:
    """The camera's pinhole model, sized as the frame's images are (the intrinsics' size without them)."""
    shape = rgb.shape if rgb is not None else depth.shape if depth is not None else (intr.height, intr.width)
    return Pinhole(intr.fx, intr.fy, intr.cx, intr.cy, int(shape[1]), int(shape[0]))


class FrameMediaMap(Mapping[int, FrameMedia]):
    """Every frame's media by frame index, each built (its images decoded) only when asked for, so the writer
    holds one frame's images at a time."""

    def __init__(self, frames: list[Frame], intrinsics: Intrinsics, by_frame: dict[int, list[tuple[int, Centroid]]]):
        self._frames = {f.index: f for f in frames}
        self._intr = intrinsics
        self._by_frame = by_frame

    def __getitem__(self, index: int) -> FrameMedia:
        f = self._frames[index]
        rgb, depth = f.load_rgb(), f.load_depth()
        media = measurement_media(jpeg(rgb), self._by_frame.get(index, []))
        media.depth = depth_mm(depth)
        media.camera = camera_model(self._intr, rgb, depth) if rgb is not None or depth is not None else None
        return media

    def __iter__(self) -> Iterator[int]:
        return iter(self._frames)

    def __len__(self) -> int:
        return len(self._frames)


def frame_media(res: IngestResult) -> Mapping[int, FrameMedia]:
    """Every frame's media, by frame index (the measurements' det is their position in `res.centroids`,
    as in the measurement table), decoded lazily."""
    rec = res.recording
    if rec is None:
        return {}
    by_frame: dict[int, list[tuple[int, Centroid]]] = {}
    for det, c in enumerate(res.centroids):
        by_frame.setdefault(c.frame, []).append((det, c))
    return FrameMediaMap(rec.frames, rec.intrinsics, by_frame)
