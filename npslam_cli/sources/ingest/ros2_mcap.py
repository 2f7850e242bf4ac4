"""A ROS 2 MCAP recording (decoded with mcap-ros2-support from the schemas it embeds).

Topics are found by message type unless `ingest.topics` names them: colour
`sensor_msgs/Image` (rgb8/bgr8/mono8) or `sensor_msgs/CompressedImage`, depth
`sensor_msgs/Image` (16UC1 in depth_scale units, or 32FC1 meters), `sensor_msgs/CameraInfo`,
`vision_msgs/Detection2DArray`, and `nav_msgs/Odometry` (else `/tf` to the camera frame).
Every colour image is a frame; depth and detections are tied to it by header time within
`sync_tolerance`, odometry is interpolated at its time.

The recording is read as a stream, one chunk at a time: the small messages that are needed
(camera info, detections, odometry, /tf) are decoded and kept, the images are not kept at all,
only their header and where they are in the file. A frame's colour or depth image is read
(its chunk alone), decoded and converted when it is asked for, so memory does not grow with
the length of the recording and the image decoding runs on whichever worker processes that
frame. Messages keep the order the `mcap` reader gives (log time, then position in the file).
"""

from __future__ import annotations

import struct
import threading
from collections import Counter, defaultdict, deque
from collections.abc import Callable, Generator, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd

from npslam_cli.config import IngestConfig
from npslam_cli.errors import InputError
from npslam_cli.sources.ingest import DETECTION_COLUMNS, Frame, Intrinsics, Recording, constant, interpolate_poses, nearest
from npslam_cli.sources.ingest.detections import NO_FRAME, UNKNOWN_CLASS, class_names

COLOR_ENCODINGS = {"rgb8", "bgr8", "mono8", "rgba8", "bgra8"}
DEPTH_ENCODINGS = {"16UC1", "mono16", "32FC1"}
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
# messages decoded while reading (small); images are only located, everything else is skipped
KEPT_SCHEMAS = {"sensor_msgs/msg/CameraInfo", "vision_msgs/msg/Detection2DArray", "nav_msgs/msg/Odometry"}
READ_ERRORS: tuple[type[Exception], ...] = (ValueError, KeyError, IndexError, OSError, EOFError, struct.error,
                                             RuntimeError)  # with McapError; lz4 raises RuntimeError
MAX_RECORD = 4 * 2**30  # the mcap reader's own limit on one record


def _read_errors() -> tuple[type[Exception], ...]:
    """What reading a damaged recording raises: the mcap reader's errors, the decompressors' too."""
    from mcap.exceptions import McapError

    try:
        from zstandard import ZstdError
    except ImportError:  # without zstandard, mcap reads no zstd chunk at all (an McapError)
        return (McapError, *READ_ERRORS)
    return (McapError, ZstdError, *READ_ERRORS)


def _t(stamp: Any) -> float:
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def decode_image(msg: Any, schema: str, depth_scale: float, where: str) -> np.ndarray:
    """A colour image as RGB uint8, or a depth image as float32 meters."""
    if schema == "sensor_msgs/msg/CompressedImage":
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(Path(where), f"a CompressedImage ({msg.format}) that does not decode")
        if img.dtype == np.uint16:
            return img.astype(np.float32) / depth_scale
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    enc, h, w = msg.encoding, int(msg.height), int(msg.width)
    raw = bytes(msg.data)
    dtype = {"16UC1": np.uint16, "mono16": np.uint16, "32FC1": np.float32}.get(enc, np.uint8)
    chans = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}.get(enc, 1)
    if enc not in COLOR_ENCODINGS | DEPTH_ENCODINGS:
        raise InputError(Path(where), f"image encoding {enc!r} is not supported")
    itemsize = np.dtype(dtype).itemsize
    arr = np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<"))
    row = int(msg.step) // itemsize
    arr = arr.reshape(h, row)[:, : w * chans].reshape(h, w, chans) if chans > 1 else arr.reshape(h, row)[:, :w]
    if enc in ("16UC1", "mono16"):
        return arr.astype(np.float32) / depth_scale
    if enc == "32FC1":
        return np.nan_to_num(arr.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if enc == "mono8":
        return cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_GRAY2RGB)
    rgb = arr[..., :3]
    return np.ascontiguousarray(rgb[..., ::-1] if enc.startswith("bgr") else rgb)


@dataclass(frozen=True)
class ImageRef:
    """An image message not decoded yet: its header, and where its record is in the file."""

    schema: str
    stamp: float
    frame_id: str
    encoding: str  # sensor_msgs/Image's encoding; the format for a CompressedImage
    offset: int  # file offset of the chunk (or of the message record, outside chunks)
    index: int  # record index inside the chunk; -1 outside chunks
    channel: int  # channel id and log time: checked when the message is read again
    log_time: int


class McapSource:
    """Random access to the image messages of one MCAP file: each read opens the file, reads the one
    chunk that holds the message and decodes it (safe from threads and from forked workers). The last
    chunk read is kept per thread: a frame's colour and depth usually share one."""

    def __init__(self, path: Path, decoders: dict[int, Callable[[bytes], Any]]) -> None:
        self.path = path
        self.decoders = decoders
        self._local = threading.local()

    def message(self, ref: ImageRef) -> Any:
        from mcap.data_stream import ReadDataStream
        from mcap.opcode import Opcode
        from mcap.records import Chunk, Message
        from mcap.stream_reader import breakup_chunk

        try:
            cached = getattr(self._local, "chunk", None)
            if ref.index >= 0 and cached is not None and cached[0] == ref.offset:
                records = cached[1]
            else:
                with open(self.path, "rb") as stream:
                    stream.seek(ref.offset)
                    opcode, length = struct.unpack("<BQ", stream.read(9))
                    want = Opcode.CHUNK if ref.index >= 0 else Opcode.MESSAGE
                    if opcode != want or length > MAX_RECORD:
                        raise ValueError(f"no {want.name.lower()} record at byte {ref.offset}: the file changed")
                    data = ReadDataStream(stream)
                    records = breakup_chunk(Chunk.read(data)) if ref.index >= 0 else [Message.read(data, length)]
                if ref.index >= 0:
                    self._local.chunk = (ref.offset, records)
            msg = records[max(ref.index, 0)]
            if not isinstance(msg, Message) or (msg.channel_id, msg.log_time) != (ref.channel, ref.log_time):
                raise ValueError(f"the message at byte {ref.offset} is not the one read before: the file changed")
            return self.decoders[msg.channel_id](msg.data)
        except _read_errors() as exc:
            raise InputError(self.path, f"not a readable ROS 2 MCAP ({exc or type(exc).__name__})") from exc

    def loader(self, ref: ImageRef, depth_scale: float) -> Callable[[], np.ndarray | None]:
        return lambda: decode_image(self.message(ref), ref.schema, depth_scale, str(self.path))


@dataclass
class McapScan:
    """What one pass over the file found: the kept messages by topic (schema name, decoded message),
    the image messages by topic (ImageRef), the schema of each topic's first message, and the decoders."""

    msgs: dict[str, list[tuple[str, Any]]]
    images: dict[str, list[ImageRef]]
    schemas: dict[str, str]
    decoders: dict[int, Callable[[bytes], Any]]


SCAN_THREADS = 2  # chunks decompressed ahead of the scan (zstd and lz4 release the GIL)


def _records(path: Path) -> Generator[tuple[int, int, Any], None, None]:
    """(offset, index, record) of every record in file order, chunks broken up (index -1 outside
    chunks); the next few chunks are decompressed on threads while one is scanned, so memory holds
    at most SCAN_THREADS + 1 chunks."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader, breakup_chunk

    ahead: deque[tuple[int, Future[list[Any]] | Any]] = deque()

    def drain(keep: int) -> Iterator[tuple[int, int, Any]]:
        while len(ahead) > keep:
            offset, item = ahead.popleft()
            if isinstance(item, Future):
                for index, inner in enumerate(item.result()):
                    yield offset, index, inner
            else:
                yield offset, -1, item

    with open(path, "rb") as stream, ThreadPoolExecutor(SCAN_THREADS) as pool:
        records = StreamReader(stream, emit_chunks=True).records
        try:
            while True:
                offset = stream.tell()
                record = next(records, None)
                if record is None:
                    break
                ahead.append((offset, pool.submit(breakup_chunk, record) if isinstance(record, Chunk) else record))
                yield from drain(SCAN_THREADS)
            yield from drain(0)
        finally:
            for _, item in ahead:
                if isinstance(item, Future):
                    item.cancel()


def scan_mcap(path: Path, wanted: set[str]) -> McapScan:
    """One streaming pass: decode the messages of topics in `wanted` or of the schemas in KEPT_SCHEMAS,
    locate every image message (its header decoded, its pixels dropped), skip the rest."""
    from mcap.records import Channel, Message, Schema
    from mcap_ros2.decoder import DecoderFactory

    factory = DecoderFactory()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    decoders: dict[int, Callable[[bytes], Any]] = {}
    kept: dict[str, list[tuple[tuple[int, int, int], str, Any]]] = defaultdict(list)
    images: dict[str, list[tuple[tuple[int, int, int], ImageRef]]] = defaultdict(list)
    first: dict[str, tuple[tuple[int, int, int], str]] = {}

    def decoder(channel_id: int) -> Callable[[bytes], Any]:
        if channel_id not in decoders:
            ch = channels[channel_id]
            dec = factory.decoder_for(ch.message_encoding, schemas.get(ch.schema_id))
            if dec is None:
                raise ValueError(f"no ROS 2 decoder for {ch.topic} ({ch.message_encoding})")
            decoders[channel_id] = dec
        return decoders[channel_id]

    with closing(_records(path)) as records:  # closed on an error too: its file and threads go at once
        for offset, index, record in records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                ch = channels[record.channel_id]
                name = schemas[ch.schema_id].name if ch.schema_id in schemas else ""
                key = (record.log_time, offset, max(index, 0))
                if ch.topic not in first or key < first[ch.topic][0]:
                    first[ch.topic] = (key, name)
                if name in (IMAGE, COMPRESSED):
                    m = decoder(record.channel_id)(record.data)
                    enc = str(m.encoding) if name == IMAGE else str(m.format)
                    images[ch.topic].append((key, ImageRef(name, _t(m.header.stamp), str(m.header.frame_id), enc,
                                                           offset, index, record.channel_id, record.log_time)))
                elif name in KEPT_SCHEMAS or ch.topic in wanted:
                    kept[ch.topic].append((key, name, decoder(record.channel_id)(record.data)))
    return McapScan({t: [(n, m) for _, n, m in sorted(v, key=lambda e: e[0])] for t, v in kept.items()},
                    {t: [r for _, r in sorted(v, key=lambda e: e[0])] for t, v in images.items()},
                    {t: name for t, (_, name) in first.items()}, decoders)


class Ros2Mcap:
    """Reader of ROS 2 MCAP recordings."""

    name = "ros2-mcap"

    def detect(self, path: Path) -> bool:
        return path.is_file() and path.suffix.lower() == ".mcap"

    def read(self, path: Path, cfg: IngestConfig, intrinsics: Intrinsics | None, detections: Path | None) -> Recording:
        topics = dict(cfg.topics)
        try:
            scan = scan_mcap(path, set(topics.values()) | {"/tf"})
        except _read_errors() as exc:
            raise InputError(path, f"not a readable ROS 2 MCAP ({exc or type(exc).__name__})") from exc
        if not scan.schemas:
            raise InputError(path, "the recording holds no messages")
        msgs, images = scan.msgs, scan.images
        by_type: dict[str, list[str]] = defaultdict(list)
        for topic, schema_name in scan.schemas.items():
            by_type[schema_name].append(topic)

        def pick(role: str, schema: str, want: set[str] | None = None) -> str | None:
            if role in topics:
                if topics[role] not in scan.schemas:
                    raise InputError(path, f"topic {topics[role]} ({role}) is not in the recording")
                return topics[role]
            for t in sorted(by_type.get(schema, [])):
                if want is None or images[t][0].encoding in want:
                    return t
            return None

        color = pick("color", IMAGE, COLOR_ENCODINGS) or pick("color", COMPRESSED)
        depth = pick("depth", IMAGE, DEPTH_ENCODINGS)
        if color is None or depth is None:
            raise InputError(path, "needs a colour image topic and a depth image topic (sensor_msgs/Image)")
        for role, topic in (("color", color), ("depth", depth)):
            if topic not in images:
                raise InputError(path, f"topic {topic} ({role}) holds no sensor_msgs/Image or CompressedImage")
        src = McapSource(path, scan.decoders)
        frames: list[Frame] = []
        frame_ids: list[str] = []
        for n, ref in enumerate(images[color]):
            if ref.schema == IMAGE and ref.encoding not in COLOR_ENCODINGS | DEPTH_ENCODINGS:
                raise InputError(path, f"image encoding {ref.encoding!r} is not supported")
            frames.append(Frame(n, ref.stamp, src.loader(ref, cfg.depth_scale), constant(None), f"{color}#{n}"))
            frame_ids.append(ref.frame_id)
        frames.sort(key=lambda f: f.stamp)
        for n, f in enumerate(frames):
            f.index = n
        fstamps = np.array([f.stamp for f in frames])
        depth_refs = images[depth]
        dstamps = np.array([r.stamp for r in depth_refs])
        order = np.argsort(dstamps, kind="stable")
        if len(dstamps):
            di, ddt = nearest(dstamps[order], fstamps)
            for f, i, dt in zip(frames, di, ddt, strict=True):
                if dt <= cfg.sync_tolerance:
                    ref = depth_refs[int(order[i])]
                    if ref.schema == IMAGE and ref.encoding not in COLOR_ENCODINGS | DEPTH_ENCODINGS:
                        raise InputError(path, f"image encoding {ref.encoding!r} is not supported")
                    f.load_depth = src.loader(ref, cfg.depth_scale)
        info = pick("camera_info", "sensor_msgs/msg/CameraInfo")
        intr = intrinsics
        if intr is None:
            if info is None or not msgs.get(info):
                raise InputError(path, "no sensor_msgs/CameraInfo topic: pass --intrinsics fx,fy,cx,cy")
            k = msgs[info][0][1].k
            ci = msgs[info][0][1]
            intr = Intrinsics(float(k[0]), float(k[4]), float(k[2]), float(k[5]), int(ci.width), int(ci.height))
        table, dropped, n_read = self._detections(path, msgs, pick("detections", "vision_msgs/msg/Detection2DArray"),
                                                  frames, cfg)
        odom = self._odometry(msgs, pick("odometry", "nav_msgs/msg/Odometry"), frames, frame_ids, cfg, path)
        return Recording(frames, intr, table, odom, str(path), dropped, n_read, True)

    def _detections(self, path: Path, msgs: dict[str, list[tuple[str, Any]]], topic: str | None, frames: list[Frame],
                    cfg: IngestConfig) -> tuple[pd.DataFrame, Counter[str], int]:
        if topic is None:
            raise InputError(path, "no vision_msgs/Detection2DArray topic in the recording")
        names = class_names(cfg.classes, "yolo-txt")
        fstamps = np.array([f.stamp for f in frames])
        rows, dropped, n_read = [], Counter[str](), 0
        for _, arr in msgs[topic]:
            i, dt = nearest(fstamps, np.array([_t(arr.header.stamp)]))
            for d in arr.detections:
                n_read += 1
                if dt[0] > cfg.sync_tolerance:
                    dropped[NO_FRAME] += 1
                    continue
                hyp = max(d.results, key=lambda r: r.hypothesis.score) if d.results else None
                cid = hyp.hypothesis.class_id if hyp is not None else cfg.label
                label = names.get(int(cid)) if str(cid).isdigit() else str(cid)
                if label is None:
                    dropped[UNKNOWN_CLASS] += 1
                    continue
                cx, cy, w, h = d.bbox.center.position.x, d.bbox.center.position.y, d.bbox.size_x, d.bbox.size_y
                rows.append({"frame": int(i[0]), "label": label, "score": float(hyp.hypothesis.score) if hyp else 1.0,
                             "x1": cx - w / 2, "y1": cy - h / 2, "x2": cx + w / 2, "y2": cy + h / 2})
        df = pd.DataFrame(rows, columns=DETECTION_COLUMNS).astype({"frame": "int64"})
        return df.sort_values(["frame", "x1", "y1"], kind="stable").reset_index(drop=True), dropped, n_read

    def _odometry(self, msgs: dict[str, list[tuple[str, Any]]], topic: str | None, frames: list[Frame],
                  frame_ids: list[str], cfg: IngestConfig, path: Path) -> pd.DataFrame | None:
        rows = []
        if topic is not None:
            for _, m in msgs[topic]:
                p, q = m.pose.pose.position, m.pose.pose.orientation
                rows.append((_t(m.header.stamp), p.x, p.y, p.z, q.x, q.y, q.z, q.w))
        elif "/tf" in msgs:
            child = frame_ids[0] if frame_ids and frame_ids[0] else None
            for _, m in msgs["/tf"]:
                for tr in m.transforms:
                    if child is None or tr.child_frame_id == child:
                        p, q = tr.transform.translation, tr.transform.rotation
                        rows.append((_t(tr.header.stamp), p.x, p.y, p.z, q.x, q.y, q.z, q.w))
        if not rows:
            return None
        src = pd.DataFrame(rows, columns=["stamp", "x", "y", "z", "qx", "qy", "qz", "qw"])
        t = np.array([f.stamp for f in frames])
        poses, ok = interpolate_poses(src, t, cfg.sync_tolerance)
        if not ok.all():
            k = int(np.flatnonzero(~ok)[0])
            raise InputError(path, f"odometry ({topic or '/tf'}) does not cover frame {k} at t={t[k]:.3f}")
        df = pd.DataFrame(poses, columns=["x", "y", "z", "qx", "qy", "qz", "qw"])
        df.insert(0, "stamp", t)
        df.insert(0, "frame", np.arange(len(t), dtype=np.int64))
        return df
