"""ROS 2 messages in MCAP (mcap-ros2-support), so Foxglove, RViz, `ros2 bag` or rosbags replay them.

Written: `measurements.mcap` (odometry, /tf, detections as markers in the sensor frame; for detect-ingest
also the colour and depth images, CameraInfo and the boxes as image annotations) and `map.mcap` (the
objects as covariance ellipsoids with their class and posterior, the trajectory, /tf, the ground truth).

Every log time and header stamp is on the recording's clock: from the first to the last odometry stamp.
The final map sits at the last stamp, so it overlays `measurements.mcap`; each iteration's map is a topic
of its own (`/iterations/<k>/objects`) at that stamp too. Frames: `map -> odom -> <sensor>` on /tf (the
sensor frame is dataset.json's `frame_id`) and the ground truth in `ground_truth`, tied to `map` on
/tf_static by the alignment the caller passes (the report's: `reporting.metrics.alignment`; io computes none);
measurements.mcap, with no map estimate, has `odom -> <sensor>` and `odom -> odom/ground_truth`.
Foxglove's own schemas go in as its ROS 2 definitions (`foxglove_msgs/msg/SceneUpdate`, `ImageAnnotations`),
CDR like the rest: rosbags, and so evo, cannot open an MCAP holding a protobuf schema.
"""

from __future__ import annotations

import heapq
import json
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from scipy.spatial.transform import Rotation

from npslam_cli.core.geometry import POSE_COLUMNS, from_matrices, to_matrices
from npslam_cli.io import cdr
from npslam_cli.io.artifacts import COV_COLUMNS, MapResult, MeasurementLog
from npslam_cli.reporting.palette import class_color

_SEP = "=" * 80


# vision_msgs (ROS 2 Humble, 4.x) is not in rosbags' typestore: its definitions, as upstream has them
VISION_MSGS = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "vision_msgs/ObjectHypothesis hypothesis\n"
                                                "geometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/Detection2D": "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
                                   "vision_msgs/BoundingBox2D bbox\nstring id\n",
    "vision_msgs/msg/Detection2DArray": "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n",
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D": "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
                                   "vision_msgs/BoundingBox3D bbox\nstring id\n",
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n",
}

# foxglove_msgs (Foxglove's schemas as ROS 2 messages, github.com/foxglove/foxglove-sdk schemas/ros2, the
# fields of foxglove-sdk 0.30): the scene entities of the 3D panel and the image panel's annotations
FOXGLOVE_MSGS = {
    "foxglove_msgs/msg/Color": "float64 r\nfloat64 g\nfloat64 b\nfloat64 a\n",
    "foxglove_msgs/msg/Point2": "float64 x\nfloat64 y\n",
    "foxglove_msgs/msg/KeyValuePair": "string key\nstring value\n",
    "foxglove_msgs/msg/ArrowPrimitive": "geometry_msgs/Pose pose\nfloat64 shaft_length\nfloat64 shaft_diameter\n"
                                        "float64 head_length\nfloat64 head_diameter\nfoxglove_msgs/Color color\n",
    "foxglove_msgs/msg/CubePrimitive": "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 size\nfoxglove_msgs/Color color\n",
    "foxglove_msgs/msg/SpherePrimitive": "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 size\nfoxglove_msgs/Color color\n",
    "foxglove_msgs/msg/CylinderPrimitive": "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 size\nfloat64 bottom_scale\n"
                                           "float64 top_scale\nfoxglove_msgs/Color color\n",
    "foxglove_msgs/msg/LinePrimitive": "uint8 LINE_STRIP=0\nuint8 LINE_LOOP=1\nuint8 LINE_LIST=2\nuint8 type\n"
                                       "geometry_msgs/Pose pose\nfloat64 thickness\nbool scale_invariant\n"
                                       "geometry_msgs/Point[] points\nfoxglove_msgs/Color color\n"
                                       "foxglove_msgs/Color[] colors\nuint32[] indices\n",
    "foxglove_msgs/msg/TriangleListPrimitive": "geometry_msgs/Pose pose\ngeometry_msgs/Point[] points\n"
                                               "foxglove_msgs/Color color\nfoxglove_msgs/Color[] colors\nuint32[] indices\n",
    "foxglove_msgs/msg/TextPrimitive": "geometry_msgs/Pose pose\nbool billboard\nfloat64 font_size\nbool scale_invariant\n"
                                       "foxglove_msgs/Color color\nstring text\n",
    "foxglove_msgs/msg/ModelPrimitive": "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nfoxglove_msgs/Color color\n"
                                        "bool override_color\nstring url\nstring media_type\nuint8[] data\n",
    "foxglove_msgs/msg/SceneEntityDeletion": "builtin_interfaces/Time timestamp\nuint8 MATCHING_ID=0\nuint8 ALL=1\n"
                                             "uint8 type\nstring id\n",
    "foxglove_msgs/msg/SceneEntity": "builtin_interfaces/Time timestamp\nstring frame_id\nstring id\n"
                                     "builtin_interfaces/Duration lifetime\nbool frame_locked\n"
                                     "foxglove_msgs/KeyValuePair[] metadata\nfoxglove_msgs/ArrowPrimitive[] arrows\n"
                                     "foxglove_msgs/CubePrimitive[] cubes\nfoxglove_msgs/SpherePrimitive[] spheres\n"
                                     "foxglove_msgs/CylinderPrimitive[] cylinders\nfoxglove_msgs/LinePrimitive[] lines\n"
                                     "foxglove_msgs/TriangleListPrimitive[] triangles\nfoxglove_msgs/TextPrimitive[] texts\n"
                                     "foxglove_msgs/ModelPrimitive[] models\n",
    "foxglove_msgs/msg/SceneUpdate": "foxglove_msgs/SceneEntityDeletion[] deletions\nfoxglove_msgs/SceneEntity[] entities\n",
    "foxglove_msgs/msg/CircleAnnotation": "builtin_interfaces/Time timestamp\nfoxglove_msgs/Point2 position\n"
                                          "float64 diameter\nfloat64 thickness\nfoxglove_msgs/Color fill_color\n"
                                          "foxglove_msgs/Color outline_color\nfoxglove_msgs/KeyValuePair[] metadata\n",
    "foxglove_msgs/msg/PointsAnnotation": "builtin_interfaces/Time timestamp\nuint8 UNKNOWN=0\nuint8 POINTS=1\n"
                                          "uint8 LINE_LOOP=2\nuint8 LINE_STRIP=3\nuint8 LINE_LIST=4\nuint8 type\n"
                                          "foxglove_msgs/Point2[] points\nfoxglove_msgs/Color outline_color\n"
                                          "foxglove_msgs/Color[] outline_colors\nfoxglove_msgs/Color fill_color\n"
                                          "float64 thickness\nfoxglove_msgs/KeyValuePair[] metadata\n",
    "foxglove_msgs/msg/TextAnnotation": "builtin_interfaces/Time timestamp\nfoxglove_msgs/Point2 position\nstring text\n"
                                        "float64 font_size\nfoxglove_msgs/Color text_color\n"
                                        "foxglove_msgs/Color background_color\nfoxglove_msgs/KeyValuePair[] metadata\n",
    "foxglove_msgs/msg/ImageAnnotations": "builtin_interfaces/Time timestamp\nfoxglove_msgs/CircleAnnotation[] circles\n"
                                          "foxglove_msgs/PointsAnnotation[] points\nfoxglove_msgs/TextAnnotation[] texts\n"
                                          "foxglove_msgs/KeyValuePair[] metadata\n",
}


@cache
def typestore() -> Any:
    """rosbags' ROS 2 Humble typestore with vision_msgs and foxglove_msgs registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in {**VISION_MSGS, **FOXGLOVE_MSGS}.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


# The definitions of the messages npslam writes, as `generated_msgdef` gives them, shipped with the package:
# building rosbags' typestore costs a process about a second, more than writing a map.mcap (test_mcap checks the
# file against rosbags)
MSGDEFS_FILE = Path(__file__).with_name("msgdefs.json")


@cache
def _shipped_msgdefs() -> dict[str, str]:
    return dict(json.loads(MSGDEFS_FILE.read_text())) if MSGDEFS_FILE.exists() else {}


@cache
def msgdef(name: str) -> str:
    """The ROS 2 definition text of a standard message, as an MCAP ros2msg schema needs it."""
    return _shipped_msgdefs().get(name) or generated_msgdef(name)


def generated_msgdef(name: str) -> str:
    """`msgdef` from rosbags' typestore (what msgdefs.json holds for the messages npslam writes)."""
    text: str = typestore().generate_msgdef(name)[0]
    # rosbags writes the ROS 1 builtins `time`/`duration`; ROS 2 spells them as messages.
    text = re.sub(r"^time(\[\])? ", r"builtin_interfaces/Time\1 ", text, flags=re.M)
    text = re.sub(r"^duration(\[\])? ", r"builtin_interfaces/Duration\1 ", text, flags=re.M)
    text += f"\n{_SEP}\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    text += f"{_SEP}\nMSG: builtin_interfaces/Duration\nint32 sec\nuint32 nanosec\n"
    return text


class Writer:
    """An MCAP file of ROS 2 (CDR) messages: channels by topic, schemas by message name.

    `raw` takes a payload from `npslam_cli.io.cdr` (the bulk messages); `write` encodes a dict with
    mcap-ros2-support's encoder (the rare ones: images, clouds, image markers and annotations)."""

    def __init__(self, f: Any) -> None:
        self._w = McapWriter(f, compression=CompressionType.ZSTD)
        self._w.start(profile="ros2", library="npslam")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._encoders: dict[str, Any] = {}

    def _channel(self, topic: str, name: str) -> int:
        if topic not in self._channels:
            if name not in self._schemas:
                self._schemas[name] = self._w.register_schema(name, "ros2msg", msgdef(name).encode())
            self._channels[topic] = self._w.register_channel(topic, "cdr", self._schemas[name])
        return self._channels[topic]

    def raw(self, topic: str, name: str, data: bytes, t: int) -> None:
        self._w.add_message(self._channel(topic, name), log_time=t, data=data, publish_time=t)

    def write(self, topic: str, name: str, message: dict[str, Any], t: int) -> None:
        self.raw(topic, name, self.encode(name, message), t)

    def encode(self, name: str, message: dict[str, Any]) -> bytes:
        if name not in self._encoders:
            from mcap_ros2._dynamic import serialize_dynamic

            self._encoders[name] = serialize_dynamic(name, msgdef(name))[name]
        data: bytes = self._encoders[name](message)
        return data

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """An MCAP metadata record (Foxglove lists them; ROS tools skip them)."""
        self._w.add_metadata(name, data)

    def finish(self) -> None:
        self._w.finish()


MARKERS, PATH = "visualization_msgs/msg/MarkerArray", "nav_msgs/msg/Path"
TF, POSE_STAMPED = "tf2_msgs/msg/TFMessage", "geometry_msgs/msg/PoseStamped"
SCENE, ANNOTATIONS = "foxglove_msgs/msg/SceneUpdate", "foxglove_msgs/msg/ImageAnnotations"
MAP, ODOM, GROUND_TRUTH, DEFAULT_SENSOR = "map", "odom", "ground_truth", "base_link"
ODOM_GROUND_TRUTH = "odom/ground_truth"  # measurements.mcap: the ground truth as aligned to the odometry

SIGMA = 3.0  # objects are drawn as their 3-sigma ellipsoid (97 % of a 3D Gaussian's mass)
MIN_EXTENT = 0.01  # m: no axis of an ellipsoid is drawn thinner (a planar map has no z variance)
FIXED_SIZE = 0.3  # m: an object with neither covariance nor spread (one measurement)

Msg = tuple[int, str, str, bytes]  # log time (ns), topic, message name, CDR payload


def _stamp(t: float) -> dict[str, int]:
    sec, nanosec = cdr.stamp(t)
    return {"sec": sec, "nanosec": nanosec}


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def sensor_frame(log: MeasurementLog) -> str:
    """The camera's frame id: dataset.json's `frame_id`, else base_link."""
    return str(log.dataset.get("frame_id", DEFAULT_SENSOR))


def recording_span(log: MeasurementLog) -> tuple[float, float]:
    """The recording's first and last stamp (s): every message of npslam's MCAPs lies between them."""
    t = log.odometry["stamp"].to_numpy(dtype=float)
    return float(t.min()), float(t.max())


def _static(sec: int, nsec: int, edges: list[tuple[str, str, np.ndarray]]) -> bytes:
    return cdr.transforms(sec, nsec, [(p.encode(), c.encode(), tuple(from_matrices(T)[0].tolist())) for p, c, T in edges])


def ground_truth_edge(alignment: np.ndarray | None, child: str = GROUND_TRUTH, parent: str = MAP) -> tuple[str, str, np.ndarray]:
    """The static transform parent (map) -> ground_truth: the inverse of `alignment` (the 4x4 taking the parent
    to the ground truth's frame, as reporting.metrics.alignment gives it); None = the same frame."""
    T = np.eye(4) if alignment is None else np.asarray(alignment, dtype=float)
    return parent, child, np.linalg.inv(T)


SPHERE, TEXT, DELETEALL = 2, 9, 3
_IDENTITY = (0.0, 0.0, 0.0, 1.0)


def ellipsoids(objects: pd.DataFrame, sigma: float = SIGMA) -> tuple[np.ndarray, np.ndarray]:
    """Orientation (K, 4 quaternions x y z qw) and diameters (K, 3 m) of each object's `sigma` ellipsoid: from the
    eigen-decomposition of its marginal covariance (`cov_xx` .. `cov_zz`) where the table has it, else a sphere
    from its isotropic `var`, else FIXED_SIZE; no axis below MIN_EXTENT."""
    k = len(objects)
    quat = np.tile(np.array(_IDENTITY), (k, 1))
    size = np.full((k, 3), FIXED_SIZE)
    if "var" in objects.columns:
        var = objects["var"].to_numpy(dtype=float)
        ok = np.isfinite(var) & (var > 0)
        size[ok] = 2.0 * sigma * np.sqrt(var[ok])[:, None]
    if all(c in objects.columns for c in COV_COLUMNS):
        xx, xy, xz, yy, yz, zz = objects[list(COV_COLUMNS)].to_numpy(dtype=float).T
        cov = np.stack([np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1), np.stack([xz, yz, zz], -1)], -2)
        ok = np.isfinite(cov).all(axis=(1, 2))
        if ok.any():
            vals, vecs = np.linalg.eigh(cov[ok])
            vecs[np.linalg.det(vecs) < 0, :, 2] *= -1.0  # a rotation, not a reflection
            q = Rotation.from_matrix(vecs).as_quat()
            q[q[:, 3] < 0] *= -1.0
            quat[ok] = q
            size[ok] = 2.0 * sigma * np.sqrt(np.clip(vals, 0.0, None))
    return quat, np.maximum(size, MIN_EXTENT)


def _labels(objects: pd.DataFrame) -> list[str]:
    """Class and id, and with a posterior (p_false, n_measurements) a second line with it."""
    labels = objects["label"].astype(str).tolist()
    ids = objects["object"].to_numpy(dtype=np.int64).tolist()
    if "p_false" not in objects.columns or "n_measurements" not in objects.columns:
        return [f"{lab} #{k}" for lab, k in zip(labels, ids, strict=True)]
    pf = objects["p_false"].to_numpy(dtype=float).tolist()
    n = objects["n_measurements"].to_numpy(dtype=np.int64).tolist()
    return [f"{lab} #{k}\np_false {p:.2f}, n {m}" for lab, k, p, m in zip(labels, ids, pf, n, strict=True)]


class Drawn(NamedTuple):
    """How each object of a table is drawn (lists, in table order): centre, ellipsoid orientation and diameters,
    label height above the centre, id, class and label text."""

    xyz: list[list[float]]
    quat: list[list[float]]
    size: list[list[float]]
    above: list[float]
    ids: list[int]
    labels: list[str]
    texts: list[bytes]


def drawn(objects: pd.DataFrame, sigma: float = SIGMA) -> Drawn:
    """Each object's `sigma` ellipsoid (`ellipsoids`) and label, for `object_markers` and `object_scene`."""
    quat, size = ellipsoids(objects, sigma)
    R = Rotation.from_quat(quat).as_matrix()
    half_z = np.sqrt(((R[:, 2, :] * size / 2.0) ** 2).sum(axis=1))  # the ellipsoid's vertical half-extent
    return Drawn(objects[["x", "y", "z"]].to_numpy(dtype=float).tolist(), quat.tolist(), size.tolist(), (half_z + 0.15).tolist(),
                 objects["object"].to_numpy(dtype=np.int64).tolist(), objects["label"].astype(str).tolist(),
                 [t.encode() for t in _labels(objects)])


def object_markers(objects: pd.DataFrame, classes: list[str], t: float, frame_id: str = MAP,
                   sigma: float = SIGMA, shapes: Drawn | None = None) -> bytes:
    """MarkerArray: a SPHERE scaled and turned to the object's `sigma` ellipsoid and a TEXT_VIEW_FACING label
    (class, id, p_false, n_measurements) per object, after a DELETEALL so old ones vanish (`shapes`: `drawn`'s
    result for `objects`, when the caller has it)."""
    sec, nsec = cdr.stamp(t)
    fid = frame_id.encode()
    d = shapes if shapes is not None else drawn(objects, sigma)
    colour = {lab: (*class_color(classes, lab), 0.6) for lab in set(d.labels)}
    white = (1.0, 1.0, 1.0, 0.9)
    c = cdr.marker_array(1 + 2 * len(d.ids))
    cdr.marker(c, fid, sec, nsec, b"objects", 0, SPHERE, DELETEALL, (0.0, 0.0, 0.0, *_IDENTITY), (0.1, 0.1, 0.1),
               (0.0, 0.0, 0.0, 0.9))
    for (x, y, z), q, s, h, k, lab, text in zip(d.xyz, d.quat, d.size, d.above, d.ids, d.labels, d.texts, strict=True):
        cdr.marker(c, fid, sec, nsec, b"objects", k, SPHERE, 0, (x, y, z, *q), tuple(s), colour[lab])
        cdr.marker(c, fid, sec, nsec, b"labels", k, TEXT, 0, (x, y, z + h, *_IDENTITY), (0.2, 0.2, 0.2), white, text)
    return c.bytes()


def _metadata(objects: pd.DataFrame) -> list[list[tuple[bytes, bytes]]]:
    """Per object: its class, the posterior of that class, p_false and n_measurements (what the table has of them)."""
    labels = objects["label"].astype(str).tolist()
    cols: list[tuple[bytes, list[str]]] = [(b"class", labels)]
    if all(f"p_{lab}" in objects.columns for lab in set(labels)):
        lab_arr, p_class = np.asarray(labels, dtype=object), np.zeros(len(labels))
        for lab in set(labels):
            on = lab_arr == lab
            p_class[on] = objects[f"p_{lab}"].to_numpy(dtype=float)[on]
        cols.append((b"p_class", [f"{v:.4f}" for v in p_class.tolist()]))
    if "p_false" in objects.columns:
        cols.append((b"p_false", [f"{v:.4f}" for v in objects["p_false"].to_numpy(dtype=float).tolist()]))
    if "n_measurements" in objects.columns:
        cols.append((b"n_measurements", [str(v) for v in objects["n_measurements"].to_numpy(dtype=np.int64).tolist()]))
    keys = [k for k, _ in cols]
    return [list(zip(keys, (v.encode() for v in row), strict=True)) for row in zip(*(v for _, v in cols), strict=True)]


def object_scene(objects: pd.DataFrame, classes: list[str], t: float, frame_id: str = MAP, sigma: float = SIGMA,
                 shapes: Drawn | None = None) -> bytes:
    """foxglove_msgs/SceneUpdate: one entity per object (id = object id) with its `sigma` ellipsoid, its label as
    text and as metadata its class, that class's posterior, p_false and n_measurements, after deleting every
    earlier entity."""
    sec, nsec = cdr.stamp(t)
    fid = frame_id.encode()
    d = shapes if shapes is not None else drawn(objects, sigma)
    colour = {lab: (*class_color(classes, lab), 0.6) for lab in set(d.labels)}
    white = (1.0, 1.0, 1.0, 1.0)
    c = cdr.scene_update(len(d.ids), (sec, nsec))
    for (x, y, z), q, s, h, k, lab, text, meta in zip(d.xyz, d.quat, d.size, d.above, d.ids, d.labels, d.texts,
                                                      _metadata(objects), strict=True):
        cdr.scene_entity(c, sec, nsec, fid, str(k).encode(), meta, [((x, y, z, *q), tuple(s), colour[lab])],
                         [((x, y, z + h, *_IDENTITY), 0.15, white, text)])
    return c.bytes()


def path_message(poses: pd.DataFrame, frame_id: str) -> bytes:
    """nav_msgs/Path of a pose table (stamp, x y z qx qy qz qw)."""
    return cdr.path(frame_id.encode(), poses["stamp"].to_numpy(dtype=float), poses[POSE_COLUMNS].to_numpy(dtype=float))


# --- measurements.mcap -------------------------------------------------------------------------------------


class Pinhole(NamedTuple):
    """The colour camera's pinhole model (pixels) and image size, for sensor_msgs/CameraInfo."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


@dataclass
class FrameMedia:
    """What detect-ingest adds per frame: the colour image (JPEG) with its boxes, the objects' clouds, and the
    depth image (uint16 millimetres, 0 = no reading, registered to the colour image) with the camera model."""

    jpeg: bytes | None
    boxes: list[tuple[int, float, float, float, float, str]]  # det, x1, y1, x2, y2, label
    points: np.ndarray  # (P, 3) camera frame
    point_ids: np.ndarray  # (P,) detection of each point
    depth: np.ndarray | None = None  # (H, W) uint16 mm
    camera: Pinhole | None = None


COLOR_TOPIC, COLOR_INFO = "/camera/color/image/compressed", "/camera/color/camera_info"
DEPTH_TOPIC, DEPTH_INFO = "/camera/aligned_depth_to_color/image_raw", "/camera/aligned_depth_to_color/camera_info"
BOXES_TOPIC, ANNOTATIONS_TOPIC = "/camera/color/detections", "/camera/color/annotations"


def _image_markers(frame_id: str, st: dict[str, int], boxes: list[tuple[int, float, float, float, float, str]],
                   classes: list[str]) -> list[dict[str, Any]]:
    """One visualization_msgs/ImageMarker POLYGON per box (Foxglove and RViz draw them on the image)."""
    out = []
    for det, x1, y1, x2, y2, label in boxes:
        r, g, b = class_color(classes, label)
        pts = [{"x": float(x), "y": float(y), "z": 0.0} for x, y in ((x1, y1), (x2, y1), (x2, y2), (x1, y2))]
        out.append({"header": {"stamp": st, "frame_id": frame_id}, "ns": label, "id": int(det), "type": 3, "action": 0,
                    "position": {"x": 0.0, "y": 0.0, "z": 0.0}, "scale": 2.0,
                    "outline_color": {"r": r, "g": g, "b": b, "a": 1.0}, "filled": 0,
                    "fill_color": {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0}, "lifetime": {"sec": 0, "nanosec": 0},
                    "points": pts, "outline_colors": []})
    return out


def _annotations(st: dict[str, int], boxes: list[tuple[int, float, float, float, float, str]], scores: dict[int, float],
                 classes: list[str]) -> dict[str, Any]:
    """foxglove_msgs/ImageAnnotations of a frame: a LINE_LOOP per box and its class and score as text above it."""
    points, texts = [], []
    for det, x1, y1, x2, y2, label in boxes:
        r, g, b = class_color(classes, label)
        rgba = {"r": r, "g": g, "b": b, "a": 1.0}
        meta = [{"key": "det", "value": str(det)}, {"key": "class", "value": label}]
        points.append({"timestamp": st, "type": 2, "outline_color": rgba, "outline_colors": [], "thickness": 2.0,
                       "fill_color": {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0}, "metadata": meta,
                       "points": [{"x": float(x), "y": float(y)} for x, y in ((x1, y1), (x2, y1), (x2, y2), (x1, y2))]})
        texts.append({"timestamp": st, "position": {"x": float(x1), "y": float(y1)},
                      "text": f"{label} {scores.get(det, float('nan')):.2f}", "font_size": 14.0,
                      "text_color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}, "background_color": {**rgba, "a": 0.6},
                      "metadata": meta})
    return {"timestamp": st, "circles": [], "points": points, "texts": texts, "metadata": []}


def _camera_info(header: dict[str, Any], cam: Pinhole) -> dict[str, Any]:
    """sensor_msgs/CameraInfo of a pinhole camera without distortion."""
    return {"header": header, "height": int(cam.height), "width": int(cam.width), "distortion_model": "plumb_bob",
            "d": [0.0] * 5, "k": [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0],
            "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "p": [cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0], "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}


def _depth_image(header: dict[str, Any], depth: np.ndarray) -> dict[str, Any]:
    """sensor_msgs/Image 16UC1 (millimetres, REP 118), little-endian."""
    d = np.ascontiguousarray(depth, dtype="<u2")
    return {"header": header, "height": int(d.shape[0]), "width": int(d.shape[1]), "encoding": "16UC1",
            "is_bigendian": 0, "step": int(d.shape[1]) * 2, "data": d.tobytes()}


def _cloud(frame_id: str, st: dict[str, int], points: np.ndarray, ids: np.ndarray) -> dict[str, Any]:
    """sensor_msgs/PointCloud2 with float32 x, y, z and the detection id as `intensity`."""
    data = np.column_stack([points.astype(np.float32), ids.astype(np.float32)]).astype("<f4")
    fields = [{"name": n, "offset": 4 * k, "datatype": 7, "count": 1} for k, n in enumerate(("x", "y", "z", "intensity"))]
    return {"header": {"stamp": st, "frame_id": frame_id}, "height": 1, "width": len(data), "fields": fields,
            "is_bigendian": False, "point_step": 16, "row_step": 16 * len(data), "data": data.tobytes(), "is_dense": True}


def _detection_markers(dets: pd.DataFrame | None, sensor: bytes, sec: int, nsec: int, classes: list[str]) -> bytes:
    """MarkerArray of one frame's detections in the sensor frame: a sphere (alpha = score) and a label each."""
    if dets is None:
        return cdr.marker_array(0).bytes()
    c = cdr.marker_array(2 * len(dets))
    xyz = dets[["x", "y", "z"]].to_numpy(dtype=float).tolist()
    for (x, y, z), d, lab, sc in zip(xyz, dets["det"].tolist(), dets["label"].astype(str).tolist(),
                                     dets["score"].to_numpy(dtype=float).tolist(), strict=True):
        r, g, b = class_color(classes, lab)
        cdr.marker(c, sensor, sec, nsec, b"detections", int(d), SPHERE, 0, (x, y, z, *_IDENTITY), (0.15, 0.15, 0.15),
                   (r, g, b, max(sc, 0.2)))
        cdr.marker(c, sensor, sec, nsec, b"detection_labels", int(d), TEXT, 0, (x, y, z + 0.2, *_IDENTITY),
                   (0.12, 0.12, 0.12), (1.0, 1.0, 1.0, 0.9), f"{lab} {sc:.2f}".encode())
    return c.bytes()


def _write_media(w: Writer, fm: FrameMedia, fid: str, sec: int, nsec: int, t: int, scores: dict[int, float],
                 classes: list[str]) -> None:
    st = {"sec": sec, "nanosec": nsec}
    header = {"stamp": st, "frame_id": fid}
    if fm.jpeg is not None:
        w.write(COLOR_TOPIC, "sensor_msgs/msg/CompressedImage", {"header": header, "format": "jpeg", "data": fm.jpeg}, t)
    if fm.camera is not None:
        w.write(COLOR_INFO, "sensor_msgs/msg/CameraInfo", _camera_info(header, fm.camera), t)
    if fm.depth is not None:
        w.write(DEPTH_TOPIC, "sensor_msgs/msg/Image", _depth_image(header, fm.depth), t)
        if fm.camera is not None:
            w.write(DEPTH_INFO, "sensor_msgs/msg/CameraInfo", _camera_info(header, fm.camera), t)
    for mk in _image_markers(fid, st, fm.boxes, classes):
        w.write(BOXES_TOPIC, "visualization_msgs/msg/ImageMarker", mk, t)
    w.write(ANNOTATIONS_TOPIC, ANNOTATIONS, _annotations(st, fm.boxes, scores, classes), t)
    w.write("/detections/points", "sensor_msgs/msg/PointCloud2", _cloud(fid, st, fm.points, fm.point_ids), t)


def write_measurement_mcap(log: MeasurementLog, path: Path, media: Mapping[int, FrameMedia] | None = None,
                           gt_alignment: np.ndarray | None = None) -> None:
    """The measurement log as ROS 2 messages: /odom, /tf (odom -> sensor), /detections (markers in the sensor
    frame); with `media` (detect-ingest) per frame also the JPEG image, CameraInfo, the 16UC1 depth image,
    ImageMarker boxes, foxglove_msgs/ImageAnnotations (boxes with class and score) and /detections/points
    (PointCloud2); the ground truth's path and objects at the last stamp in frame odom/ground_truth, tied to
    odom on /tf_static by the inverse of `gt_alignment` (the 4x4 taking the odometry's frame to the ground
    truth's). The root is odom, so that a map.mcap opened beside it adds map -> odom without a conflict."""
    sensor = sensor_frame(log)
    sensor_b = sensor.encode()
    classes = list(log.dataset["classes"])
    m = log.measurements
    order = np.argsort(m["frame"].to_numpy(), kind="stable")
    sorted_m = m.iloc[order]
    frames_of = sorted_m["frame"].to_numpy()
    scores = dict(zip(m["det"].astype(int).tolist(), m["score"].astype(float).tolist(), strict=True))
    t0, t1 = recording_span(log)
    has_gt = log.gt_poses is not None or log.gt_objects is not None
    with open(path, "wb") as f:
        w = Writer(f)
        if has_gt:
            w.raw("/tf_static", TF, _static(*cdr.stamp(t0), [ground_truth_edge(gt_alignment, ODOM_GROUND_TRUTH, ODOM)]),
                  _ns(t0))
        odo = log.odometry
        for frame, stamp, pose in zip(odo["frame"].tolist(), odo["stamp"].to_numpy(dtype=float).tolist(),
                                      odo[POSE_COLUMNS].to_numpy(dtype=float).tolist(), strict=True):
            t = _ns(stamp)
            sec, nsec = cdr.stamp(stamp)
            w.raw("/odom", "nav_msgs/msg/Odometry", cdr.odometry(sec, nsec, b"odom", sensor_b, tuple(pose)), t)
            w.raw("/tf", TF, cdr.tf_message(sec, nsec, b"odom", sensor_b, tuple(pose)), t)
            lo, hi = np.searchsorted(frames_of, frame, "left"), np.searchsorted(frames_of, frame, "right")
            w.raw("/detections", MARKERS, _detection_markers(sorted_m.iloc[lo:hi] if hi > lo else None, sensor_b, sec, nsec,
                                                             classes), t)
            fm = media.get(int(frame)) if media is not None else None
            if fm is not None:
                _write_media(w, fm, sensor, sec, nsec, t, scores, classes)
        if log.gt_poses is not None:
            w.raw("/ground_truth/path", PATH, path_message(log.gt_poses, ODOM_GROUND_TRUTH), _ns(t1))
        if log.gt_objects is not None:
            w.raw("/ground_truth/objects", MARKERS, object_markers(log.gt_objects, classes, t1, ODOM_GROUND_TRUTH), _ns(t1))
        w.finish()


# --- map.mcap ------------------------------------------------------------------------------------------------


def _map_stream(result: MapResult, log: MeasurementLog, gt_alignment: np.ndarray | None, prefix: str = "",
                frames: str = "") -> Iterator[Msg]:
    """One run's messages in log-time order. Topics under `prefix`, frames `{frames}odom`, `{frames}<sensor>` and
    `{frames}ground_truth` (the report gives each method its own); `map` is every method's (their
    estimates share the gauge of the first pose)."""
    classes = list(log.dataset["classes"])
    odom, cam, gt = f"{frames}{ODOM}", f"{frames}{sensor_frame(log)}", f"{frames}{GROUND_TRUTH}"
    t0, t1 = recording_span(log)
    end = _ns(t1)
    if log.gt_poses is not None or log.gt_objects is not None:
        yield _ns(t0), "/tf_static", TF, _static(*cdr.stamp(t0), [ground_truth_edge(gt_alignment, gt)])
    poses = result.poses
    est = poses[POSE_COLUMNS].to_numpy(dtype=float)
    odo = log.odometry.drop_duplicates("frame").set_index("frame").reindex(poses["frame"])[POSE_COLUMNS].to_numpy(dtype=float)
    have = np.isfinite(odo).all(axis=1)
    map_odom = np.full_like(est, np.nan)
    if have.any():  # T_map_odom = T_map_cam (the estimate) * T_odom_cam (the odometry)^-1
        map_odom[have] = from_matrices(to_matrices(est[have]) @ np.linalg.inv(to_matrices(odo[have])))
    mo, ob, cb = MAP.encode(), odom.encode(), cam.encode()
    for t, row, a, b, ok in zip(poses["stamp"].to_numpy(dtype=float).tolist(), est.tolist(), map_odom.tolist(), odo.tolist(),
                                have.tolist(), strict=True):
        sec, nsec = cdr.stamp(t)
        if ok:
            yield _ns(t), "/tf", TF, cdr.transforms(sec, nsec, [(mo, ob, tuple(a)), (ob, cb, tuple(b))])
        yield _ns(t), f"{prefix}/trajectory/pose", POSE_STAMPED, cdr.pose_stamped(mo, sec, nsec, tuple(row))
    yield end, f"{prefix}/trajectory", PATH, path_message(poses, MAP)
    if result.iteration_objects is not None:
        for it, objs in result.iteration_objects.groupby("iteration"):
            yield end, f"{prefix}/iterations/{int(it)}/objects", MARKERS, object_markers(objs, classes, t1)
    shapes = drawn(result.objects)
    yield end, f"{prefix}/objects", MARKERS, object_markers(result.objects, classes, t1, shapes=shapes)
    yield end, f"{prefix}/objects/scene", SCENE, object_scene(result.objects, classes, t1, shapes=shapes)
    if log.gt_poses is not None:
        yield end, f"{prefix}/ground_truth/path", PATH, path_message(log.gt_poses, gt)
    if log.gt_objects is not None:
        yield end, f"{prefix}/ground_truth/objects", MARKERS, object_markers(log.gt_objects, classes, t1, gt)


def _run_metadata(result: MapResult, gt_alignment: np.ndarray | None) -> dict[str, str]:
    """What a viewer cannot draw: the iterations (objects, inliers, graph error per iteration), the ellipsoids'
    sigma and the ground truth's alignment."""
    out = {"method": result.method, "ellipsoid_sigma": f"{SIGMA:g}",
           "ground_truth_alignment": json.dumps(None if gt_alignment is None else np.asarray(gt_alignment).tolist())}
    if result.iterations is not None:
        out["iterations"] = result.iterations.to_json(orient="records", double_precision=10)
    return out


def write_map_mcap(result: MapResult, log: MeasurementLog, path: Path, gt_alignment: np.ndarray | None = None) -> None:
    """One run's map on the recording's clock: /tf (map -> odom -> sensor at every pose), /trajectory/pose
    (PoseStamped per pose, what `evo_traj mcap` reads); at the last stamp /trajectory (Path), /objects
    (MarkerArray ellipsoids and labels), /objects/scene (foxglove SceneUpdate), /iterations/<k>/objects, and
    the ground truth (frame ground_truth, tied to map on /tf_static by the inverse of `gt_alignment`, the 4x4
    taking the map to the ground truth's frame; None: the same frame)."""
    with open(path, "wb") as f:
        w = Writer(f)
        for t, topic, name, data in _map_stream(result, log, gt_alignment):
            w.raw(topic, name, data, t)
        w.metadata("npslam", _run_metadata(result, gt_alignment))
        w.finish()


def write_report_mcap(results: dict[str, MapResult], log: MeasurementLog, path: Path,
                      gt_alignments: dict[str, np.ndarray | None] | None = None) -> None:
    """Every method of a report in one recording, each as `write_map_mcap` has it with topics under /<method>/ and
    frames <method>/odom, <method>/<sensor> and <method>/ground_truth (the ground truth once per method, tied to
    map by that method's alignment from `gt_alignments`), merged in log-time order."""
    aligns = gt_alignments or {}
    with open(path, "wb") as f:
        w = Writer(f)
        streams = [_map_stream(r, log, aligns.get(name), f"/{name}", f"{name}/") for name, r in results.items()]
        for t, topic, msg, data in heapq.merge(*streams, key=lambda m: m[0]):
            w.raw(topic, msg, data, t)
        for name, r in results.items():
            w.metadata(f"npslam/{name}", _run_metadata(r, aligns.get(name)))
        w.finish()
