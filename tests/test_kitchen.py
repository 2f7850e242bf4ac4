"""The real kitchen (7-Scenes RedKitchen) on a subset: the 7-Scenes reader, the ONNX detector in detect-ingest,
the boxes carried into the unregistered depth image, the measurements' scatter with the true poses, and the
chain detector -> ingest -> fbf-init -> optimize -> report with its figure of associated boxes. The full
recording is `make reproduce-kitchen` (its table is in the README)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from helpers import SHARED_DATA
from typer.testing import CliRunner

from npslam_cli.cli import app
from npslam_cli.config import IngestConfig
from npslam_cli.io.artifacts import read_log, read_tum
from npslam_cli.sources.ingest import read_recording
from npslam_cli.sources.ingest.drift import drifted
from npslam_cli.sources.ingest.scatter import measurement_scatter

KITCHEN = SHARED_DATA / "7scenes_redkitchen"
MODELS = SHARED_DATA.parent / "models"
MODEL_SHA256 = "e8af074932d4ed7e232278e3055cefcdea3edf178874a3694ae292649fb464dd"  # models/README.md
N_FRAMES = 60
runner = CliRunner()


@pytest.fixture(scope="module")
def subset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The first 60 frames of the kitchen (every 3rd of the recording's first 180), as symlinks."""
    if not (KITCHEN / "camera-intrinsics.txt").is_file() or not (MODELS / "yolox_nano.onnx").is_file():
        pytest.skip("../shared/data/7scenes_redkitchen or ../shared/models is not beside the checkout")
    folder = tmp_path_factory.mktemp("kitchen")
    (folder / "camera-intrinsics.txt").symlink_to(KITCHEN / "camera-intrinsics.txt")
    for n in range(0, 3 * N_FRAMES, 3):
        for part in ("color.jpg", "depth.png", "pose.txt"):
            (folder / f"frame-{n:06d}.{part}").symlink_to(KITCHEN / f"frame-{n:06d}.{part}")
    return folder


def _detector_args(model: Path | None = None, names: Path | None = None) -> list[str]:
    return ["--detector", str(model or MODELS / "yolox_nano.onnx"), "--classes", str(names or MODELS / "coco80.names")]


@pytest.fixture(scope="module")
def kitchen_run(subset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """detect-ingest (YOLOX-Nano, true poses) -> fbf-init -> optimize ol and np-graph -> report."""
    out = tmp_path_factory.mktemp("kitchen_run")
    steps = [["detect-ingest", str(subset), str(out / "log"), *_detector_args(), "--odometry", "groundtruth"],
             ["fbf-init", str(out / "log"), str(out / "fbf")],
             ["optimize", str(out / "fbf"), str(out / "optimize-ol"), "--method", "ol"],
             ["optimize", str(out / "fbf"), str(out / "optimize-np-graph"), "--method", "np-graph"],
             ["report", str(out / "optimize-ol"), str(out / "optimize-np-graph"), str(out / "fbf"),
              "--out", str(out / "report")]]
    for args in steps:
        r = runner.invoke(app, args)
        assert r.exit_code == 0, (args[0], r.output)
    return out


def test_seven_scenes_reader(subset: Path) -> None:
    rec = read_recording(subset, IngestConfig(detector="-"))
    assert len(rec.frames) == N_FRAMES
    assert [f.stamp for f in rec.frames[:3]] == pytest.approx([0.0, 0.1, 0.2])  # frame numbers 0, 3, 6 at 30 Hz
    assert (rec.intrinsics.fx, rec.intrinsics.cx, rec.intrinsics.width) == (585.0, 320.0, 640)
    depth = rec.frames[0].load_depth()
    assert depth is not None and depth.dtype == np.float32
    valid = depth[depth > 0]
    assert 0.5 < float(np.median(valid)) < 4.0  # millimetres read as meters
    assert rec.groundtruth is not None and not rec.registered
    truth = read_tum(KITCHEN / "groundtruth.tum").iloc[:N_FRAMES]
    np.testing.assert_allclose(rec.groundtruth[["x", "y", "z"]].to_numpy(), truth[["x", "y", "z"]].to_numpy(), atol=1e-6)


def test_detector_boxes_beside_the_log(kitchen_run: Path, subset: Path, tmp_path: Path) -> None:
    log = kitchen_run / "log"
    cfg = yaml.safe_load((log / "config.yaml").read_text())
    assert cfg["ingest"]["detector_sha256"] == MODEL_SHA256
    coco = json.loads((log / "detections.json").read_text())
    names = {c["name"] for c in coco["categories"]}
    assert {"chair", "cup", "diningtable"} <= names and len(coco["annotations"]) > 2 * N_FRAMES
    timing = json.loads((log / "timing.json").read_text())
    assert timing["detector_ms_per_frame"]["frames"] == N_FRAMES
    # the same measurements again from the boxes alone, without the model
    r = runner.invoke(app, ["detect-ingest", str(subset), str(tmp_path / "again"), "--detections",
                            str(log / "detections.json"), "--odometry", "groundtruth"])
    assert r.exit_code == 0, r.output
    # the same measurements, each frame's in its own order (the reader orders a frame's boxes as the file lists them)
    def frames(df: pd.DataFrame) -> pd.DataFrame:
        return df.drop(columns="det").sort_values(["frame", "label", "x", "y", "z"]).reset_index(drop=True)

    pd.testing.assert_frame_equal(frames(read_log(log).measurements), frames(read_log(tmp_path / "again").measurements))


def test_scatter_with_the_true_poses(kitchen_run: Path) -> None:
    """The measurements of one object with the true poses: median within 0.10 m on the subset, and the
    stated covariance not more confident than the measurements (stated/measured >= 1 within 30 %)."""
    table, per = measurement_scatter(read_log(kitchen_run / "log"), cut=0.5)
    overall = table.set_index("class").loc["all"]
    assert overall["median [m]"] <= 0.10
    assert overall["stated/measured"] >= 0.7
    assert (per["object"] >= 0).mean() > 0.8


def test_boxes_carried_into_the_depth_image(kitchen_run: Path, subset: Path, tmp_path: Path) -> None:
    """Carrying the colour boxes into the unregistered depth image (Kinect v1 colour camera) changes the
    centroids, and both readings stay within the scatter target on the subset. (That carrying scatters less, 0.083
    against 0.095 m, holds on all 334 frames, README; on this 60-frame subset it does not: 0.036 against 0.027.)"""
    meds = {}
    for cam in ("registered", "kinect-v1"):
        r = runner.invoke(app, ["detect-ingest", str(subset), str(tmp_path / cam), "--detections",
                                str(kitchen_run / "log" / "detections.json"),
                                "--odometry", "groundtruth", "--set", f"ingest.color_camera={cam}"])
        assert r.exit_code == 0, r.output
        meds[cam] = measurement_scatter(read_log(tmp_path / cam), cut=0.5)[0].set_index("class")
    a, b = (read_log(tmp_path / cam).measurements for cam in ("registered", "kinect-v1"))
    assert len(a) and len(b) and not np.allclose(a[["x", "y", "z"]].median(), b[["x", "y", "z"]].median(), atol=1e-4)
    assert max(meds[c].loc["all", "median [m]"] for c in meds) <= 0.10


def test_report_shows_associated_boxes(kitchen_run: Path) -> None:
    metrics = json.loads((kitchen_run / "report" / "metrics.json").read_text())
    assert "association_frames.png" in metrics["figures"]
    assert (kitchen_run / "report" / "figures" / "association_frames.png").stat().st_size > 10_000
    assert metrics["methods"]["ol"]["ate_rmse"] < 1e-6  # the true poses, unchanged


def test_objects_do_not_pull_the_true_trajectory(kitchen_run: Path) -> None:
    """The acceptance with `--odometry groundtruth`, on the subset: np-graph's map leaves the exact trajectory within
    0.01 m (ATE)."""
    metrics = json.loads((kitchen_run / "report" / "metrics.json").read_text())
    assert metrics["methods"]["np-graph"]["ate_rmse"] <= 0.01, metrics["methods"]["np-graph"]["ate_rmse"]


def _fails_with_one_line(args: list[str], out: Path, needle: str) -> None:
    r = runner.invoke(app, args)
    assert r.exit_code == 1, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith("detect + back-project:")]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert not out.exists()


def test_bad_detector_inputs(subset: Path, tmp_path: Path) -> None:
    not_onnx = tmp_path / "model.onnx"
    not_onnx.write_text("not a model\n")
    out = tmp_path / "log"
    base = ["detect-ingest", str(subset), str(out), "--odometry", "groundtruth"]
    _fails_with_one_line([*base, *_detector_args(not_onnx)], out, "model.onnx")
    names = tmp_path / "three.names"
    names.write_text("chair\ncup\ntable\n")
    _fails_with_one_line([*base, *_detector_args(names=names)], out, "3 class names")
    _fails_with_one_line([*base, *_detector_args(), "--set", "ingest.detector_sha256=" + "0" * 64], out, "sha256")


def test_undecodable_image(subset: Path, tmp_path: Path) -> None:
    folder = tmp_path / "broken"
    folder.mkdir()
    for p in sorted(subset.iterdir())[:16]:
        (folder / p.name).symlink_to(p.resolve())
    bad = sorted(folder.glob("*.color.jpg"))[2]
    bad.unlink()
    bad.write_bytes(b"\xff\xd8 not a jpeg")
    out = tmp_path / "log"
    _fails_with_one_line(["detect-ingest", str(folder), str(out), *_detector_args(), "--odometry", "groundtruth"],
                         out, bad.name)


def test_drift_is_seeded_and_ends_where_asked() -> None:
    gt = read_tum(KITCHEN / "groundtruth.tum") if (KITCHEN / "groundtruth.tum").is_file() else None
    if gt is None:
        pytest.skip("../shared/data is not beside the checkout")
    a, b = drifted(gt, 0.3, seed=3), drifted(gt, 0.3, seed=3)
    pd.testing.assert_frame_equal(a, b)
    end = np.linalg.norm(a[["x", "y", "z"]].to_numpy()[-1] - gt[["x", "y", "z"]].to_numpy()[-1])
    assert end == pytest.approx(0.3, abs=1e-3)
    assert not drifted(gt, 0.3, seed=4)[["x"]].equals(a[["x"]])
