"""Fast CDR (little-endian, XCDR1 as ROS 2 writes it) encoding of the few ROS 2 messages npslam writes
in bulk: visualization_msgs/MarkerArray, nav_msgs/Path, nav_msgs/Odometry, tf2_msgs/TFMessage and
foxglove_msgs/SceneUpdate (Foxglove's scene entities, as its ROS 2 schema has them).

mcap-ros2-support's dynamic encoder walks the message definition field by field in Python (about
40 us per Marker); a long log has hundreds of thousands of markers. Here a message's fixed-layout
runs of fields are packed by one precompiled `struct.Struct` per (layout, alignment phase), with
CDR's padding worked out once. tests/test_mcap.py checks the bytes equal mcap-ros2-support's.

A layout is a tuple of codes: "i" int32, "I" uint32, "d" float64, "f" float32, "B" bool/uint8, and
("s", n) for a string of n bytes (uint32 length incl. NUL, the bytes, NUL), which takes two values:
n + 1 and the bytes (`_str` gives both).
"""

from __future__ import annotations

import struct
from functools import cache
from typing import Any

import numpy as np

HEADER = b"\x00\x01\x00\x00"  # CDR_LE encapsulation
_SIZE = {"i": 4, "I": 4, "d": 8, "f": 4, "B": 1}
Layout = tuple[Any, ...]


@cache
def _struct(layout: Layout, phase: int) -> tuple[struct.Struct, int]:
    """The Struct that packs `layout` starting at offset `phase` (mod 8), and the phase after it."""
    fmt = ["<"]
    pos = phase
    for code in layout:
        if isinstance(code, tuple):  # string: uint32 length, bytes, NUL
            pad = -pos % 4
            n = code[1]
            fmt.append(f"{pad}xI{n}sx" if pad else f"I{n}sx")
            pos += pad + 4 + n + 1
            continue
        size = _SIZE[code]
        pad = -pos % size
        fmt.append(f"{pad}x{code}" if pad else code)
        pos += pad + size
    return struct.Struct("".join(fmt)), pos % 8


class Cdr:
    """A CDR payload under construction: `pack` runs of fixed fields, `array` for sequences of numbers."""

    __slots__ = ("parts", "pos")

    def __init__(self) -> None:
        self.parts: list[bytes] = [HEADER]
        self.pos = 0  # offset mod 8 after the encapsulation header

    def pack(self, layout: Layout, *values: Any) -> None:
        s, self.pos = _struct(layout, self.pos)
        self.parts.append(s.pack(*values))

    def array(self, values: np.ndarray, dtype: str, align: int) -> None:
        """A sequence of numbers: uint32 count, then (if any) the values aligned to `align`."""
        self.pack(("I",), len(values))
        if len(values):
            pad = -self.pos % align
            data = np.ascontiguousarray(values, dtype=dtype).tobytes()
            self.parts.append(b"\x00" * pad + data)
            self.pos = (self.pos + pad + len(data)) % 8

    def bytes(self) -> bytes:
        return b"".join(self.parts)


def _s(text: bytes) -> tuple[str, int]:
    return ("s", len(text))


def _str(text: bytes) -> tuple[int, bytes]:
    return len(text) + 1, text


_POSE = ("d",) * 7
_MARKER_HEAD_NUM = ("i", "i", "i", *_POSE, "d", "d", "d", "f", "f", "f", "f", "i", "I", "B")


def marker(c: Cdr, frame_id: bytes, sec: int, nanosec: int, ns: bytes, mid: int, mtype: int, action: int,
           pose: tuple[float, ...], scale: tuple[float, float, float], rgba: tuple[float, float, float, float],
           text: bytes = b"", points: np.ndarray | None = None, colors: np.ndarray | None = None) -> None:
    """One visualization_msgs/Marker (Humble): lifetime 0, not frame-locked, no texture or mesh."""
    head = ("i", "I", _s(frame_id), _s(ns), *_MARKER_HEAD_NUM)
    head_values = (sec, nanosec, len(frame_id) + 1, frame_id, len(ns) + 1, ns, mid, mtype, action, *pose, *scale, *rgba, 0, 0, 0)
    # texture_resource "", texture (header 0 "", format "", data []), uv_coordinates [], text,
    # mesh_resource "", mesh_file (filename "", data []), mesh_use_embedded_materials false
    tail = (("s", 0), "i", "I", ("s", 0), ("s", 0), "I", "I", _s(text), ("s", 0), ("s", 0), "I", "B")
    tail_values = (1, b"", 0, 0, 1, b"", 1, b"", 0, 0, len(text) + 1, text, 1, b"", 1, b"", 0, 0)
    if points is None and colors is None:  # the common case: one Struct for the whole marker
        c.pack((*head, "I", "I", *tail), *head_values, 0, 0, *tail_values)
        return
    c.pack(head, *head_values)
    c.array(np.zeros((0, 3)) if points is None else points, "<f8", 8)
    c.array(np.zeros((0, 4)) if colors is None else colors, "<f4", 4)
    c.pack(tail, *tail_values)


def marker_array(count: int) -> Cdr:
    """A MarkerArray payload with `count` markers to follow (add each with `marker`)."""
    c = Cdr()
    c.pack(("I",), count)
    return c


def stamp(t: float) -> tuple[int, int]:
    ns = int(round(t * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


def path(frame_id: bytes, stamps: np.ndarray, poses: np.ndarray) -> bytes:
    """nav_msgs/Path: header at the last stamp, one PoseStamped per (stamp, x y z qx qy qz qw) row."""
    c = Cdr()
    sec, nsec = stamp(float(stamps[-1])) if len(stamps) else (0, 0)
    c.pack(("i", "I", _s(frame_id), "I"), sec, nsec, *_str(frame_id), len(poses))
    layout = ("i", "I", _s(frame_id), *_POSE)
    fid = _str(frame_id)
    for t, row in zip(stamps.tolist(), np.asarray(poses, dtype=float).tolist(), strict=True):
        c.pack(layout, *stamp(t), *fid, *row)
    return c.bytes()


def pose_stamped(frame_id: bytes, sec: int, nanosec: int, pose: tuple[float, ...]) -> bytes:
    """geometry_msgs/PoseStamped (the trajectory topic evo_traj reads)."""
    c = Cdr()
    c.pack(("i", "I", _s(frame_id), *_POSE), sec, nanosec, *_str(frame_id), *pose)
    return c.bytes()


def odometry(sec: int, nanosec: int, frame_id: bytes, child: bytes, pose: tuple[float, ...]) -> bytes:
    """nav_msgs/Odometry with the pose, zero covariances and zero twist."""
    c = Cdr()
    c.pack(("i", "I", _s(frame_id), _s(child), *_POSE, *("d",) * 36, *("d",) * 6, *("d",) * 36),
           sec, nanosec, *_str(frame_id), *_str(child), *pose, *([0.0] * 78))
    return c.bytes()


def tf_message(sec: int, nanosec: int, frame_id: bytes, child: bytes, pose: tuple[float, ...]) -> bytes:
    """tf2_msgs/TFMessage with one TransformStamped (translation and rotation from an x y z qx qy qz qw row)."""
    return transforms(sec, nanosec, [(frame_id, child, pose)])


def transforms(sec: int, nanosec: int, edges: list[tuple[bytes, bytes, tuple[float, ...]]]) -> bytes:
    """tf2_msgs/TFMessage: one TransformStamped per (parent, child, x y z qx qy qz qw), all at one stamp."""
    c = Cdr()
    c.pack(("I",), len(edges))
    for parent, child, pose in edges:
        c.pack(("i", "I", _s(parent), _s(child), *_POSE), sec, nanosec, *_str(parent), *_str(child), *pose)
    return c.bytes()


# foxglove_msgs/SceneEntity, the parts npslam fills: stamp, frame_id, id, lifetime 0, not frame-locked,
# metadata, spheres and texts (arrows, cubes, cylinders, lines, triangles and models stay empty)
Sphere = tuple[tuple[float, ...], tuple[float, float, float], tuple[float, float, float, float]]  # pose, size, rgba
Text = tuple[tuple[float, ...], float, tuple[float, float, float, float], bytes]  # pose, font size (m), rgba, text
_SPHERE = (*_POSE, "d", "d", "d", "d", "d", "d", "d")
_TEXT_HEAD = (*_POSE, "B", "d", "B", "d", "d", "d", "d")


def scene_update(count: int, delete_all: tuple[int, int] | None = None) -> Cdr:
    """A SceneUpdate payload with `count` entities to follow (add each with `scene_entity`); with
    `delete_all` = (sec, nanosec), first one deletion of every earlier entity on the topic."""
    c = Cdr()
    if delete_all is None:
        c.pack(("I", "I"), 0, count)
    else:
        c.pack(("I", "i", "I", "B", ("s", 0), "I"), 1, *delete_all, 1, 1, b"", count)
    return c


def scene_entity(c: Cdr, sec: int, nanosec: int, frame_id: bytes, eid: bytes, metadata: list[tuple[bytes, bytes]],
                 spheres: list[Sphere], texts: list[Text]) -> None:
    """One foxglove_msgs/SceneEntity, packed by one Struct (cached by the string lengths, which alone decide the
    layout)."""
    values: list[Any] = [sec, nanosec, *_str(frame_id), *_str(eid), 0, 0, 0, len(metadata)]
    for key, value in metadata:
        values += (len(key) + 1, key, len(value) + 1, value)
    values += (0, 0, len(spheres))  # arrows, cubes, spheres
    for pose, size, rgba in spheres:
        values += (*pose, *size, *rgba)
    values += (0, 0, 0, len(texts))  # cylinders, lines, triangles, texts
    for pose, font_size, rgba, text in texts:  # billboard, not scale-invariant: the size is in meters
        values += (*pose, 1, font_size, 0, *rgba, len(text) + 1, text)
    values.append(0)  # models
    shape = (c.pos, len(frame_id), len(eid), tuple(len(k) * 65536 + len(v) for k, v in metadata), len(spheres),
             tuple(len(t[3]) for t in texts))
    packer = _ENTITIES.get(shape)
    if packer is None:
        packer = _ENTITIES[shape] = _struct(_entity_layout(frame_id, eid, metadata, len(spheres), texts), c.pos)
    st, c.pos = packer
    c.parts.append(st.pack(*values))


_ENTITIES: dict[tuple[Any, ...], tuple[struct.Struct, int]] = {}


def _entity_layout(frame_id: bytes, eid: bytes, metadata: list[tuple[bytes, bytes]], n_spheres: int,
                   texts: list[Text]) -> Layout:
    layout: list[Any] = ["i", "I", _s(frame_id), _s(eid), "i", "I", "B", "I"]
    for key, value in metadata:
        layout += [_s(key), _s(value)]
    layout += ["I", "I", "I", *(_SPHERE * n_spheres), "I", "I", "I", "I"]
    for *_, text in texts:
        layout += [*_TEXT_HEAD, _s(text)]
    layout.append("I")
    return tuple(layout)
