"""detect-ingest at scale (issue 10): frames per second of the stage against a pass that only decodes
the image files it reads (the I/O bound, both cores), on the TUM cabinet keyframes, on a longer
recording built from them (the 58 frames repeated with shifted times and moved poses) and on a ROS 2
MCAP of it; peak RSS of an MCAP ingest at two recording lengths (read as a stream, it should not
grow with the length); start-up time of `npslam --help` and `npslam optimize --help`.

The recordings are built here (symlinked images, or an MCAP written with mcap-ros2-support), not
in the package. benchmarks/conftest.py writes the timings and targets to runs/bench/summary.md.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from helpers import SHARED_DATA, npslam_command, write_cabinet_mcap  # tests/helpers.py (benchmarks/conftest.py puts tests/ on the path)

from npslam_cli.config import IngestConfig, NpslamConfig
from npslam_cli.io.artifacts import read_tum

CAB = SHARED_DATA / "tum_fr3_cabinet_cubeslam"
LONG_REPEATS = 5  # the long TUM recording: 5 x 58 = 290 frames
MCAP_REPEATS = (1, 4)  # the MCAP recordings whose peak RSS is compared: 58 and 232 frames
DECODE_THREADS = 2  # the decode-only pass uses both cores, as the ingest does
MOVE = np.array([3.0, 0.0, 0.0])  # each repeat of the keyframes is this far (m) from the one before


@pytest.fixture(scope="module")
def cabinet() -> Path:
    if not CAB.is_dir():
        pytest.skip("../shared/data is not beside the checkout")
    return CAB


# ----------------------------------------------------------------------------------------------
# the recordings


def _repeated_poses(cabinet: Path, repeats: int) -> np.ndarray:
    """(repeats x 58, 8) TUM rows: the keyframes' ground truth, each repeat later by the recording's
    length and moved by MOVE."""
    gt = read_tum(cabinet / "truth_cam_poses.txt")
    rows = gt[["stamp", "x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy(dtype=float)
    period = float(rows[-1, 0] - rows[0, 0]) + float(np.median(np.diff(rows[:, 0])))
    out = []
    for r in range(repeats):
        block = rows.copy()
        block[:, 0] += r * period
        block[:, 1:4] += r * MOVE
        out.append(block)
    return np.concatenate(out)


def write_long_tum(cabinet: Path, folder: Path, repeats: int) -> Path:
    """A TUM folder of the keyframes repeated `repeats` times: symlinked images named by the new
    index, the boxes copied, the ground truth (one row per frame) shifted in time and moved."""
    for sub in ("rgb", "depth", "detections_yolov2"):
        (folder / sub).mkdir(parents=True)
    n = len(read_tum(cabinet / "truth_cam_poses.txt"))
    for r in range(repeats):
        for k in range(n):
            new = r * n + k
            (folder / "rgb" / f"{new:05d}_rgb_raw.jpg").symlink_to(cabinet / "rgb" / f"{k:04d}_rgb_raw.jpg")
            (folder / "depth" / f"{new:05d}_depth_raw.png").symlink_to(cabinet / "depth" / f"{k:04d}_depth_raw.png")
            det = cabinet / "detections_yolov2" / f"{k:04d}_yolo2_0.15.txt"
            if det.exists():
                shutil.copy(det, folder / "detections_yolov2" / f"{new:05d}_yolo2_0.15.txt")
    rows = _repeated_poses(cabinet, repeats)
    (folder / "truth_cam_poses.txt").write_text("".join(" ".join(f"{v:.6f}" for v in r) + "\n" for r in rows))
    return folder


def cabinet_mcap(cabinet: Path, path: Path, repeats: int) -> Path:
    """The keyframes repeated `repeats` times as a ROS 2 recording (helpers.write_cabinet_mcap: Image
    rgb8, depth 16UC1, CameraInfo, Detection2DArray, Odometry of the moved ground truth), zstd chunks."""
    rows = _repeated_poses(cabinet, repeats)
    n = len(rows) // repeats
    return write_cabinet_mcap(cabinet, path, [(j % n, row) for j, row in enumerate(rows)])


@pytest.fixture(scope="module")
def long_tum(cabinet: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_long_tum(cabinet, tmp_path_factory.mktemp("long-tum") / "rec", LONG_REPEATS)


@pytest.fixture(scope="module")
def mcaps(cabinet: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[int, Path]:
    root = tmp_path_factory.mktemp("mcap")
    return {r: cabinet_mcap(cabinet, root / f"cabinet-x{r}.mcap", r) for r in MCAP_REPEATS}


# ----------------------------------------------------------------------------------------------
# what the stage decodes, decoded and nothing else


def _tum_files(folder: Path) -> list[tuple[str, int]]:
    """(file, imread flag) of every image the stage decodes: each frame's colour (the stage writes it to
    measurements.mcap) and the depth of each frame with a box (groundtruth odometry reads no other)."""
    from npslam_cli.sources.ingest import parse_intrinsics
    from npslam_cli.sources.ingest.tum import TumFolder

    rec = TumFolder().read(folder, IngestConfig(label="cabinet"), parse_intrinsics("tum-fr3"), None)
    pairs, _ = TumFolder()._pairs(folder, IngestConfig())
    boxed = set(rec.detections["frame"].astype(int))
    files = [(str(rgb), cv2.IMREAD_COLOR) for _, rgb, _ in pairs]
    files += [(str(d), cv2.IMREAD_UNCHANGED) for k, (_, _, d) in enumerate(pairs) if k in boxed and d is not None]
    return files


def decode_files(files: list[tuple[str, int]]) -> int:
    with ThreadPoolExecutor(DECODE_THREADS) as pool:
        return sum(img is not None for img in pool.map(lambda f: cv2.imread(*f), files))


def decode_mcap(path: Path) -> int:
    """Every colour and depth image of the recording read, decompressed and decoded to pixels (as the
    reader converts them), the conversion on DECODE_THREADS threads."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from npslam_cli.sources.ingest.ros2_mcap import decode_image

    topics = ["/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw"]
    with open(path, "rb") as f, ThreadPoolExecutor(DECODE_THREADS) as pool:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        msgs: Iterator[Any] = (m for _, _, _, m in reader.iter_decoded_messages(topics=topics))
        images = pool.map(lambda m: decode_image(m, "sensor_msgs/msg/Image", 5000.0, str(path)), msgs)
        return sum(1 for _ in images)


def _stage(src: Path, out: Path, mcap: bool = False) -> Callable[[], Any]:
    from npslam_cli import pipeline

    if mcap:  # odometry, camera info and the class come from the recording
        cfg = NpslamConfig.model_validate({"ingest": {}})
        return lambda: pipeline.detect_ingest(cfg, src, out, force=True)
    cfg = NpslamConfig.model_validate({"ingest": {"label": "cabinet", "odometry": "groundtruth"}})
    return lambda: pipeline.detect_ingest(cfg, src, out, intrinsics="tum-fr3", groundtruth=src / "truth_cam_poses.txt",
                                          force=True)


# ----------------------------------------------------------------------------------------------
# ingest against decode-only


@pytest.mark.parametrize("which", ["cabinet", "long"])
def test_bench_decode_only_tum(benchmark, bench_record, cabinet, long_tum, which):
    """imread of every file the stage reads, on two threads (cv2 releases the GIL: both cores)."""
    folder = cabinet if which == "cabinet" else long_tum
    files = _tum_files(folder)
    n = benchmark.pedantic(decode_files, args=(files,), rounds=5, iterations=1, warmup_rounds=1)
    assert n == len(files)
    bench_record(f"decode-only, TUM {which}")


@pytest.mark.parametrize("which", ["cabinet", "long"])
def test_bench_ingest_tum(benchmark, bench_record, cabinet, long_tum, tmp_path, which):
    """The whole detect-ingest stage in-process (read, back-project, write the log and measurements.mcap)."""
    folder = cabinet if which == "cabinet" else long_tum
    res = benchmark.pedantic(_stage(folder, tmp_path / "out"), rounds=3, iterations=1, warmup_rounds=1)
    frames = 58 * (1 if which == "cabinet" else LONG_REPEATS)
    assert res.summary["frames"] == frames and res.summary["measurements_out"] == 51 * frames // 58
    bench_record(f"detect-ingest stage, TUM {which}")


def test_bench_decode_only_mcap(benchmark, bench_record, mcaps):
    path = mcaps[MCAP_REPEATS[-1]]
    n = benchmark.pedantic(decode_mcap, args=(path,), rounds=3, iterations=1, warmup_rounds=1)
    assert n == 2 * 58 * MCAP_REPEATS[-1]
    bench_record("decode-only, MCAP long")


def test_bench_ingest_mcap(benchmark, bench_record, mcaps, tmp_path):
    path = mcaps[MCAP_REPEATS[-1]]
    res = benchmark.pedantic(_stage(path, tmp_path / "out", mcap=True), rounds=3, iterations=1, warmup_rounds=1)
    assert res.summary["frames"] == 58 * MCAP_REPEATS[-1] and res.summary["odometry"] == "recording"
    bench_record("detect-ingest stage, MCAP long")


# ----------------------------------------------------------------------------------------------
# peak RSS of an MCAP ingest, two lengths

RSS_PROBE = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True, capture_output=True); "
             "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")


def peak_rss_mb(cmd: list[str]) -> float:
    """Peak RSS (MB) of the largest process of `cmd` (its forked workers too), measured by a fresh
    interpreter that runs it as its only child."""
    out = subprocess.run([sys.executable, "-c", RSS_PROBE, *cmd], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    kb = int(out.stdout.split()[-1])
    return kb / 1024.0 if sys.platform != "darwin" else kb / 2**20


@pytest.mark.parametrize("what", ["ingest", "detect-ingest"])
def test_bench_mcap_peak_rss(benchmark, bench_record, bench_value, mcaps, tmp_path, what):
    """`ingest()` (reading and back-projection) and the whole `npslam detect-ingest` process on the MCAP
    recordings of 58 and 232 frames: the peak RSS may grow only by what is kept per measurement (its
    cloud) and, in the stage, per frame (the JPEG it writes to measurements.mcap)."""
    def one(r: int) -> list[str]:
        if what == "ingest":
            return [sys.executable, "-c", "import sys; from pathlib import Path; from npslam_cli.config import "
                    "IngestConfig; from npslam_cli.sources.ingest.build import ingest; ingest(Path(sys.argv[1]), IngestConfig())",
                    str(mcaps[r])]
        return [*npslam_command(), "detect-ingest", str(mcaps[r]), str(tmp_path / f"out{r}"), "--force"]

    def measure() -> dict[int, float]:
        return {r: peak_rss_mb(one(r)) for r in MCAP_REPEATS}

    rss = benchmark.pedantic(measure, rounds=1, iterations=1)
    bench_record(f"{what} MCAP x{MCAP_REPEATS[0]} + x{MCAP_REPEATS[-1]} (peak RSS probes)")
    a, b = MCAP_REPEATS
    for r in MCAP_REPEATS:
        bench_value(f"peak RSS, {what}, MCAP of {58 * r} frames", rss[r], "MB")
    growth = (rss[b] - rss[a]) / (58 * (b - a))
    bench_value(f"peak RSS growth, {what}, per frame ({58 * a} -> {58 * b} frames)", growth, "MB/frame")
    # a decoded frame is 2.1 MB (colour + float depth), its messages 1.5 MB: reading them whole grows
    # by 3-4 MB a frame; streaming keeps only a cloud (~30 kB) and a JPEG (~60 kB)
    assert growth < 0.5, rss


# ----------------------------------------------------------------------------------------------
# start-up


@pytest.mark.parametrize("args", [["--help"], ["optimize", "--help"]], ids=["help", "optimize-help"])
def test_bench_startup(benchmark, bench_record, args):
    cmd = [*npslam_command(), *args]
    proc = benchmark.pedantic(subprocess.run, args=(cmd,), kwargs={"capture_output": True, "text": True},
                              rounds=7, iterations=1, warmup_rounds=1)
    assert proc.returncode == 0, proc.stderr[-2000:]
    bench_record(f"startup: npslam {' '.join(args)}")
