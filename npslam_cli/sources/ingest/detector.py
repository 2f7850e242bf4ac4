"""A 2D object detector in detect-ingest: an ONNX model run on the colour images with OpenCV's DNN module.

Three export layouts of the YOLO family are read, told apart by the output's shape for an S x S input
(G = (S/8)^2 + (S/16)^2 + (S/32)^2 anchor points, C classes):
- YOLOX `[1, G, 5 + C]`: the raw head, per point (dx, dy, log w, log h, objectness, class scores);
  centre (dx + grid_x) x stride, size exp(log w) x stride, strides 8, 16, 32 in that order; input BGR
  0-255, letterboxed at the top-left with 114 (YOLOX >= 0.1.1);
- YOLOv5 `[1, 3 G, 5 + C]`: decoded (cx, cy, w, h, objectness, class scores) in input pixels; input RGB
  0-1, letterboxed at the centre with 114;
- YOLOv8 `[1, 4 + C, G]`: decoded (cx, cy, w, h, class scores), no objectness; input as YOLOv5.
Score = objectness x class score (YOLOv8: the class score); boxes below `detector_score` are dropped, then
per-class non-maximum suppression at IoU `detector_nms` (OpenCV's NMSBoxesBatched).

The input size is read from the ONNX file itself (the graph's first input, a protobuf read here in a few
lines rather than with a new dependency). Each frame worker loads the network once (`model`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.errors import InputError
from npslam_cli.sources.ingest import DETECTION_COLUMNS
from npslam_cli.stage import sha256

LAYOUTS = ("yolox", "yolov5", "yolov8")
STRIDES = (8, 16, 32)
PAD = 114.0


# ----------------------------------------------------------------------------------------------
# the ONNX file's input shape (ModelProto.graph = 7, GraphProto.input = 11, ValueInfoProto.type = 2,
# TypeProto.tensor_type = 1, Tensor.shape = 2, TensorShapeProto.dim = 1, Dimension.dim_value = 1)


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    out = shift = 0
    while True:
        if i >= len(buf):
            raise ValueError("truncated varint")
        b = buf[i]
        i += 1
        out |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return out, i


def _fields(buf: bytes) -> list[tuple[int, Any]]:
    """(field number, value) of one protobuf message: ints for varints, bytes for length-delimited fields."""
    out: list[tuple[int, Any]] = []
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _varint(buf, i)
            out.append((num, v))
        elif wire == 2:
            n, i = _varint(buf, i)
            if i + n > len(buf):
                raise ValueError("truncated field")
            out.append((num, buf[i:i + n]))
            i += n
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        else:
            raise ValueError(f"wire type {wire}")
    return out


def onnx_input_shape(path: Path) -> tuple[str, list[int]]:
    """Name and shape (-1 for a symbolic dimension) of the ONNX model's first graph input."""
    data = path.read_bytes()
    try:
        graph = next(v for n, v in _fields(data) if n == 7 and isinstance(v, bytes))
        inputs = [v for n, v in _fields(graph) if n == 11 and isinstance(v, bytes)]
        initialisers = {bytes(v2) for n, v in _fields(graph) if n == 5 and isinstance(v, bytes)
                        for n2, v2 in _fields(v) if n2 == 8}
        for value_info in inputs:
            f = dict(_fields(value_info))
            name = f.get(1, b"")
            if name in initialisers:  # old exports list the weights as inputs too
                continue
            tensor = dict(_fields(dict(_fields(f[2]))[1]))
            dims = [dict(_fields(d)) for n, d in _fields(tensor[2]) if n == 1]
            return name.decode(), [int(d[1]) if 1 in d else -1 for d in dims]
    except (StopIteration, KeyError, ValueError, TypeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not an ONNX model ({exc})") from exc
    raise InputError(path, "not an ONNX model (its graph has no input)")


# ----------------------------------------------------------------------------------------------


@dataclass
class Model:
    """A loaded detector."""

    path: Path
    net: Any
    size: tuple[int, int]  # input width, height
    layout: str
    names: dict[int, str]
    score: float
    nms: float

    def preprocess(self, bgr: np.ndarray) -> tuple[np.ndarray, float, tuple[float, float]]:
        """The network's input blob, the resize ratio and the padding offset (x, y) in input pixels."""
        import cv2

        w, h = self.size
        r = min(w / bgr.shape[1], h / bgr.shape[0])
        nw, nh = int(round(bgr.shape[1] * r)), int(round(bgr.shape[0] * r))
        canvas = np.full((h, w, 3), PAD, np.uint8)
        ox, oy = (0, 0) if self.layout == "yolox" else ((w - nw) // 2, (h - nh) // 2)
        canvas[oy:oy + nh, ox:ox + nw] = cv2.resize(bgr, (nw, nh), interpolation=cv2.INTER_LINEAR)
        if self.layout == "yolox":
            blob = cv2.dnn.blobFromImage(canvas, 1.0, swapRB=False)
        else:
            blob = cv2.dnn.blobFromImage(canvas, 1.0 / 255.0, swapRB=True)
        return blob, r, (float(ox), float(oy))

    def decode(self, out: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(boxes cx, cy, w, h in input pixels, scores, class ids) of one output."""
        if self.layout == "yolox":
            w, h = self.size
            grids = []
            for s in STRIDES:
                gy, gx = np.meshgrid(np.arange(h // s), np.arange(w // s), indexing="ij")
                grids.append(np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, s)]))
            g = np.concatenate(grids).astype(np.float32)
            xy = (out[:, :2] + g[:, :2]) * g[:, 2:3]
            wh = np.exp(np.minimum(out[:, 2:4], 20.0)) * g[:, 2:3]
            cls = out[:, 5:]
            k = cls.argmax(axis=1)
            score = out[:, 4] * cls[np.arange(len(cls)), k]
            return np.column_stack([xy, wh]), score, k
        if self.layout == "yolov5":
            cls = out[:, 5:]
            k = cls.argmax(axis=1)
            return out[:, :4], out[:, 4] * cls[np.arange(len(cls)), k], k
        t = out.T  # yolov8: (4 + C, G) -> (G, 4 + C)
        cls = t[:, 4:]
        k = cls.argmax(axis=1)
        return t[:, :4], cls[np.arange(len(cls)), k], k

    def detect(self, rgb: np.ndarray, frame: int) -> pd.DataFrame:
        """The boxes of one RGB image (canonical detection rows, frame `frame`)."""
        import cv2

        bgr = np.ascontiguousarray(rgb[..., ::-1])
        blob, r, (ox, oy) = self.preprocess(bgr)
        self.net.setInput(blob)
        out = np.asarray(self.net.forward())
        out = out.reshape(out.shape[-2], out.shape[-1])
        boxes, score, k = self.decode(out)
        keep = score >= self.score
        boxes, score, k = boxes[keep], score[keep], k[keep]
        x1 = (boxes[:, 0] - boxes[:, 2] / 2 - ox) / r
        y1 = (boxes[:, 1] - boxes[:, 3] / 2 - oy) / r
        bw, bh = boxes[:, 2] / r, boxes[:, 3] / r
        idx = np.asarray(cv2.dnn.NMSBoxesBatched(np.column_stack([x1, y1, bw, bh]).tolist(), score.tolist(),
                                                 k.tolist(), self.score, self.nms), dtype=np.int64).ravel() \
            if len(score) else np.zeros(0, np.int64)
        idx = np.sort(idx)
        H, W = rgb.shape[:2]
        x1c, y1c = np.clip(x1[idx], 0, W), np.clip(y1[idx], 0, H)
        x2c, y2c = np.clip(x1[idx] + bw[idx], 0, W), np.clip(y1[idx] + bh[idx], 0, H)
        return pd.DataFrame({"frame": np.full(len(idx), frame, np.int64),
                             "label": [self.names[int(c)] for c in k[idx]],
                             "score": score[idx].astype(float), "x1": x1c.astype(float), "y1": y1c.astype(float),
                             "x2": x2c.astype(float), "y2": y2c.astype(float)}, columns=DETECTION_COLUMNS)


def _layout(shape: tuple[int, ...], size: tuple[int, int], n_names: int) -> tuple[str, int]:
    """The export layout and class count of an output shape, or ("", 0) when it is none of them."""
    w, h = size
    g = sum((w // s) * (h // s) for s in STRIDES)
    if len(shape) != 3 or shape[0] != 1:
        return "", 0
    _, a, b = shape
    if a == g and b > 5:
        return "yolox", b - 5
    if a == 3 * g and b > 5:
        return "yolov5", b - 5
    if b == g and a > 4:
        return "yolov8", a - 4
    return "", 0


def load_model(path: Path, names: dict[int, str], score: float, nms: float,
               expected_sha256: str | None = None) -> Model:
    """The detector at `path`, checked: an ONNX file OpenCV loads, an output layout of the ones above, and as
    many classes as `names`; with `expected_sha256`, that the file is the one recorded."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "detector model not found")
    digest = sha256(path) if expected_sha256 is not None else None
    if digest is not None and digest != str(expected_sha256).lower():
        raise InputError(path, f"sha256 {digest} is not the recorded detector_sha256 {expected_sha256}")
    _, shape = onnx_input_shape(path)
    if len(shape) != 4 or shape[1] not in (3, -1):
        raise InputError(path, f"input shape {shape}: a detector takes one [1, 3, H, W] image")
    h, w = (shape[2] if shape[2] > 0 else 640), (shape[3] if shape[3] > 0 else 640)
    if h % 32 or w % 32:
        raise InputError(path, f"input {w}x{h}: not a multiple of the YOLO heads' stride 32")
    try:
        net = cv2.dnn.readNetFromONNX(str(path))
        net.setPreferableBackend(cv2.dnn.DNN_BACKEND_OPENCV)
        net.setInput(np.zeros((1, 3, h, w), np.float32))
        out_shape = tuple(int(v) for v in np.asarray(net.forward()).shape)
    except cv2.error as exc:
        raise InputError(path, f"OpenCV's DNN module cannot run it ({' '.join(str(exc).split())[:200]})") from exc
    layout, n_classes = _layout(out_shape, (w, h), len(names))
    if not layout:
        raise InputError(path, f"output shape {list(out_shape)} for a {w}x{h} input is no known detector layout "
                         f"(YOLOX [1, G, 5+C], YOLOv5 [1, 3G, 5+C], YOLOv8 [1, 4+C, G] with G = "
                         f"{sum((w // s) * (h // s) for s in STRIDES)})")
    if n_classes != len(names):
        raise InputError(path, f"{n_classes} classes in the model's {layout} output but {len(names)} class names "
                         "(ingest.classes)")
    return Model(path, net, (w, h), layout, names, score, nms)


_LOADED: dict[tuple[str, float, float], Model] = {}


def model(path: Path, names: dict[int, str], score: float, nms: float) -> Model:
    """`load_model`, once per process (each forked frame worker loads its own network)."""
    key = (str(path), score, nms)
    if key not in _LOADED:
        _LOADED[key] = load_model(path, names, score, nms)
    return _LOADED[key]


def timed_detect(m: Model, rgb: np.ndarray, frame: int) -> tuple[pd.DataFrame, float]:
    """The boxes of one image and the seconds the detector took (pre- and post-processing included)."""
    t0 = time.perf_counter()
    return m.detect(rgb, frame), time.perf_counter() - t0


def coco_results(table: pd.DataFrame, names: dict[int, str], frame_names: list[str]) -> dict[str, Any]:
    """The boxes as a COCO detection file the coco-json reader reads back: images (id = frame index),
    categories (id = the detector's class index, with its name) and annotations (bbox x, y, w, h)."""
    ids = {n: i for i, n in names.items()}
    return {"images": [{"id": i, "file_name": n} for i, n in enumerate(frame_names)],
            "categories": [{"id": i, "name": n} for i, n in sorted(names.items())],
            "annotations": [{"image_id": int(r.frame), "category_id": ids[r.label],
                             "bbox": [float(r.x1), float(r.y1), float(r.x2 - r.x1), float(r.y2 - r.y1)],
                             "score": float(r.score)} for r in table.itertuples()]}
