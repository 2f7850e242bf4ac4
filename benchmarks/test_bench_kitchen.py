"""The real kitchen (issue 20): YOLOX-Nano's time per frame inside detect-ingest (one core per frame worker,
pre- and post-processing included), and the RGB-D odometry's frames per second on the 334 frames of
7-Scenes RedKitchen with its ATE against the ground truth (target: >= 10 frames/s on 2 cores, ATE <= 0.082 m).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import SHARED_DATA  # tests/helpers.py (benchmarks/conftest.py puts tests/ on the path)

from npslam_cli.config import IngestConfig
from npslam_cli.reporting.metrics import trajectory_errors
from npslam_cli.sources.ingest import read_recording
from npslam_cli.sources.ingest.build import ingest
from npslam_cli.sources.ingest.odometry import rgbd_odometry

KITCHEN = SHARED_DATA / "7scenes_redkitchen"
MODELS = SHARED_DATA.parent / "models"


@pytest.fixture(scope="module")
def kitchen() -> Path:
    if not KITCHEN.is_dir() or not (MODELS / "yolox_nano.onnx").is_file():
        pytest.skip("../shared/data/7scenes_redkitchen or ../shared/models is not beside the checkout")
    return KITCHEN


def test_bench_detector_in_ingest(benchmark, bench_record, bench_value, kitchen):
    cfg = IngestConfig(detector=str(MODELS / "yolox_nano.onnx"), classes=str(MODELS / "coco80.names"),
                       odometry="groundtruth")
    res = benchmark.pedantic(lambda: ingest(kitchen, cfg), rounds=1, iterations=1)
    assert res.summary["measurements_out"] > 1000
    bench_record("detect-ingest with YOLOX-Nano, kitchen (334 frames)")
    bench_value("YOLOX-Nano in detect-ingest, mean per frame", res.timing["detector_ms_per_frame"]["mean"], "ms")


def test_bench_rgbd_odometry(benchmark, bench_record, bench_value, kitchen):
    cfg = IngestConfig(detector="-")
    rec = read_recording(kitchen, cfg)
    res = benchmark.pedantic(lambda: rgbd_odometry(rec.frames, rec.intrinsics, cfg), rounds=1, iterations=1)
    assert rec.groundtruth is not None
    ate = trajectory_errors(res.poses, rec.groundtruth, "always")["ate_rmse"]
    bench_record("RGB-D odometry, kitchen (334 frames)")
    bench_value("RGB-D odometry, kitchen: frames/s", len(rec.frames) / float(benchmark.stats.stats.mean), "frames/s")
    bench_value("RGB-D odometry, kitchen: ATE (SE(3)-aligned)", float(ate), "m")
    assert np.isfinite(ate)
