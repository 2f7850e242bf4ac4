"""ingest/media.py: what measurements.mcap shows per frame (image, boxes, clouds), built without writing."""

from __future__ import annotations

import cv2
import numpy as np

from npslam_cli.sources.ingest.backproject import Centroid
from npslam_cli.sources.ingest.media import jpeg, measurement_media


def _centroid(frame: int, n_points: int, label: str) -> Centroid:
    pts = np.full((n_points, 3), float(n_points), np.float32)
    return Centroid(0, frame, label, 0.9, np.zeros(3), np.eye(3), n_points, (1.0, 2.0, 30.0, 40.0), pts)


def test_measurement_media_boxes_and_point_ids():
    """One box per measurement (det, box, label) and every cloud's points tagged with its det, in order."""
    media = measurement_media(b"jpg", [(3, _centroid(0, 2, "chair")), (7, _centroid(0, 3, "cup"))])
    assert media.jpeg == b"jpg"
    assert media.boxes == [(3, 1.0, 2.0, 30.0, 40.0, "chair"), (7, 1.0, 2.0, 30.0, 40.0, "cup")]
    assert media.points.shape == (5, 3) and media.point_ids.tolist() == [3, 3, 7, 7, 7]
    empty = measurement_media(None, [])
    assert empty.jpeg is None and empty.boxes == [] and empty.points.shape == (0, 3) and len(empty.point_ids) == 0


def test_jpeg_round_trip():
    """An RGB image encodes to a JPEG that decodes to the same size and colours (red stays red); no image, no JPEG."""
    rgb = np.zeros((16, 24, 3), np.uint8)
    rgb[..., 0] = 255
    data = jpeg(rgb)
    assert data is not None and data[:2] == b"\xff\xd8"
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert back.shape == rgb.shape and back[..., 0].min() > 240 and back[..., 1:].max() < 15
    assert jpeg(None) is None
