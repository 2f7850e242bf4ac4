"""What `measurements.mcap` shows of a detect-ingest run, per frame: the colour image as JPEG, one box per
measurement and the objects' point clouds (`mcap_io.FrameMedia`). No file is written here."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from npslam_cli.io.mcap import FrameMedia

if TYPE_CHECKING:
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


def frame_media(res: IngestResult) -> dict[int, FrameMedia]:
    """Every frame's media, by frame index (the measurements' det is their position in `res.centroids`,
    as in the measurement table)."""
    rec = res.recording
    if rec is None:
        return {}
    by_frame: dict[int, list[tuple[int, Centroid]]] = {}
    for det, c in enumerate(res.centroids):
        by_frame.setdefault(c.frame, []).append((det, c))
    return {f.index: measurement_media(jpeg(f.load_rgb()), by_frame.get(f.index, [])) for f in rec.frames}
