"""Reading a ROS 2 MCAP as a stream: chunk records in file order (decompressed ahead on threads),
the small messages decoded and kept, images kept only as references (`ImageRef`) and read and
decoded one at a time when a frame asks for them (`McapSource.loader`)."""

from __future__ import annotations

import struct
import threading
from collections import defaultdict, deque
from collections.abc import Callable, Generator, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from npslam_cli.errors import InputError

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
