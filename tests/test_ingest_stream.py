"""detect-ingest reads a ROS 2 MCAP as a stream (an image is decoded only when its frame asks for it,
memory does not grow with the recording) and gives what decoding it whole gives; forked workers and
threads give the same measurements."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from test_ingest import CAB, _cabinet_mcap, _small_tum

from npslam_cli.config import IngestConfig
from npslam_cli.sources.ingest import build, mcap_stream, read_recording, ros2_mcap
from npslam_cli.sources.ingest.build import ingest

COLOR, DEPTH = "/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw"


@pytest.fixture(scope="module")
def cabinet(shared_data) -> Path:
    return shared_data / CAB


@pytest.fixture(scope="module")
def recordings(cabinet, tmp_path_factory) -> dict[int, Path]:
    """MCAPs of 4 and 12 keyframes (raw rgb8 colour, 16UC1 depth: 1.5 MB a frame)."""
    root = tmp_path_factory.mktemp("stream")
    out = {}
    for n in (4, 12):
        _cabinet_mcap(cabinet, root / f"rec{n}.mcap", range(10, 10 + n))
        out[n] = root / f"rec{n}.mcap"
    return out


def _eager(path: Path) -> dict[str, list[np.ndarray]]:
    """Every image of the recording decoded up front, in the reader's order (what the reader did before)."""
    out: dict[str, list[np.ndarray]] = {COLOR: [], DEPTH: []}
    with open(path, "rb") as f:
        for sch, ch, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            if ch.topic in out:
                out[ch.topic].append(ros2_mcap.decode_image(msg, sch.name, 5000.0, str(path)))
    return out


def test_mcap_images_are_decoded_when_asked(recordings, monkeypatch):
    """Reading decodes no image; each loader decodes its one image, equal to decoding the recording whole."""
    path = recordings[12]
    want = _eager(path)
    calls = []
    decode = mcap_stream.decode_image
    monkeypatch.setattr(mcap_stream, "decode_image", lambda *a: calls.append(a[1]) or decode(*a))
    rec = read_recording(path, IngestConfig())
    assert len(rec.frames) == 12 and calls == []
    for k in (7, 0, 11):
        f = rec.frames[k]
        depth = f.load_depth()
        assert len(calls) == 1
        np.testing.assert_array_equal(depth, want[DEPTH][k])
        np.testing.assert_array_equal(f.load_rgb(), want[COLOR][k])
        assert len(calls) == 2
        calls.clear()


def test_mcap_reading_memory_does_not_grow_with_length(recordings):
    """Python's peak allocation while reading: a few chunks (the one scanned, the ones decompressed
    ahead), the same for 4 and 12 frames (their images alone are 6 and 18 MB)."""
    read_recording(recordings[4], IngestConfig())  # imports and decoders: not what is measured
    peaks = {}
    for n, path in recordings.items():
        tracemalloc.start()
        rec = read_recording(path, IngestConfig())
        peaks[n] = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        assert len(rec.frames) == n
    assert peaks[12] < 12 and peaks[12] < peaks[4] + 1, peaks


def test_forked_workers_and_threads_agree(cabinet, tmp_path, monkeypatch):
    """The same measurements, bit for bit, from forked workers (the default on Linux) and from threads."""
    _small_tum(cabinet, tmp_path / "tum", range(0, 4))
    cfg = IngestConfig(label="cabinet", odometry="groundtruth", workers=2)  # two workers even on one core

    def run(min_fork: int) -> pd.DataFrame:
        monkeypatch.setattr(build, "MIN_FORK_FRAMES", min_fork)
        res = ingest(tmp_path / "tum", cfg, intrinsics="tum-fr3", groundtruth=tmp_path / "tum" / "gt.txt")
        return res.log.measurements

    forked, threads = run(2), run(10**6)
    assert len(forked) == 4
    pd.testing.assert_frame_equal(forked, threads, check_exact=True)


def test_mcap_decode_errors_in_workers_are_one_input_error(cabinet, tmp_path):
    """A recording cut short after it was read: the worker that finds it is one InputError naming it."""
    from npslam_cli.errors import InputError

    path = tmp_path / "rec.mcap"
    _cabinet_mcap(cabinet, path, range(10, 18))
    rec = read_recording(path, IngestConfig())
    assert rec.frames[0].load_rgb() is not None
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    groups = {int(k): g for k, g in rec.detections.groupby("frame")}
    assert len(groups) >= build.MIN_FORK_FRAMES
    with pytest.raises(InputError, match="rec.mcap: not a readable ROS 2 MCAP"):
        build._back_project(rec, groups, IngestConfig(workers=2), None)
