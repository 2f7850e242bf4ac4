"""The ROS 2 messages npslam writes: vision_msgs' and foxglove_msgs' definitions beside ROS 2 Humble's
(`typestore`, rosbags'), the message names, and each definition as the writer registers it (`msgdef`,
from msgdefs.json, so that a process never builds the typestore to write a map)."""

from __future__ import annotations

import json
import re
from functools import cache
from pathlib import Path
from typing import Any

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
MSGDEFS_FILE = Path(__file__).resolve().parents[1] / "msgdefs.json"  # npslam_cli/io/msgdefs.json (package data)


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


MARKERS, PATH = "visualization_msgs/msg/MarkerArray", "nav_msgs/msg/Path"


TF, POSE_STAMPED = "tf2_msgs/msg/TFMessage", "geometry_msgs/msg/PoseStamped"


SCENE, ANNOTATIONS = "foxglove_msgs/msg/SceneUpdate", "foxglove_msgs/msg/ImageAnnotations"
