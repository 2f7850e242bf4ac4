"""Reliability of `npslam detect-ingest`: bad boxes, binary detection files, NaN intrinsics and bad
trajectories are one line naming the file; the output is checked before the (slow) back-projection."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from npslam_cli.cli import app
from npslam_cli.errors import InputError
from npslam_cli.sources.ingest import Intrinsics, parse_intrinsics

runner = CliRunner()


def _args(rec, out, *extra):
    return ["detect-ingest", rec, out, "--label", "box", "--groundtruth", rec / "gt.txt", "--odometry", "groundtruth",
            "--intrinsics", "tum-fr3", *extra]


def test_tiny_recording_ingests(tiny_tum, tmp_path):
    """The synthetic recording itself is fine: 3 measurements of the box."""
    r = runner.invoke(app, [str(a) for a in _args(tiny_tum, tmp_path / "log")])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "log" / "ingest_summary.json").read_text())["measurements_out"] == 3


@pytest.mark.parametrize("line, needle", [
    ("nan 191 100 100 0.9", "not all finite"),
    ("271 191 inf 100 0.9", "not all finite"),
    ("271 191 100 100 nan", "not all finite"),
    ("271 191 100 x 0.9", "not a number"),
])
def test_bad_box_one_line(tiny_tum, tmp_path, cli_fails, line, needle):
    """A NaN or infinite box value, or a word: one line naming the file and line, not a traceback later."""
    f = tiny_tum / "detections_yolov2" / "0001_yolo2_0.15.txt"
    f.write_text(line + "\n")
    cli_fails(_args(tiny_tum, tmp_path / "log"), "0001_yolo2_0.15.txt", "line 1", needle,
              outputs=[tmp_path / "log"], inputs=[tiny_tum])


def test_bad_class_id(tiny_tum, tmp_path, cli_fails):
    """A YOLO class id that is not a whole number (2.5, 1e300): one line, not a silent wrong label."""
    yolo = tmp_path / "yolo"
    yolo.mkdir()
    (yolo / "0000.txt").write_text("56 271 191 100 100 0.9\n")
    (yolo / "0001.txt").write_text("2.5 271 191 100 100 0.9\n")
    cli_fails(_args(tiny_tum, tmp_path / "log", "--detections", yolo), "0001.txt", "line 1", "class id 2.5",
              outputs=[tmp_path / "log"])


@pytest.mark.parametrize("data", [bytes(range(256)), b"271 191 100 100 0.9\x00\x00\n", b"\xff\xfe\x00\x01"])
def test_binary_detection_file(tiny_tum, tmp_path, cli_fails, data):
    """Binary bytes in a detection file: one line ('not a text file'), not UnicodeDecodeError."""
    (tiny_tum / "detections_yolov2" / "0001_yolo2_0.15.txt").write_bytes(data)
    cli_fails(_args(tiny_tum, tmp_path / "log"), "0001_yolo2_0.15.txt", "not a text file", outputs=[tmp_path / "log"])


def test_bad_coco_and_table_detections(tiny_tum, tmp_path, cli_fails):
    """A NaN bbox in COCO JSON, a NaN in a CSV table, binary JSON: one line each."""
    coco = tmp_path / "d.json"
    coco.write_text(json.dumps([{"image_id": 0, "category_id": 1, "bbox": [float("nan"), 1, 2, 3], "score": 0.5}]))
    cli_fails(_args(tiny_tum, tmp_path / "log", "--detections", coco), "d.json", "finite", outputs=[tmp_path / "log"])
    csv = tmp_path / "d.csv"
    csv.write_text("frame,label,score,x1,y1,x2,y2\n0,box,0.9,271,191,nan,291\n")
    cli_fails(_args(tiny_tum, tmp_path / "log", "--detections", csv), "d.csv", "column x2", "not a finite number",
              outputs=[tmp_path / "log"])
    coco.write_bytes(b"\x89PNG\r\n\x1a\n\xff")
    cli_fails(_args(tiny_tum, tmp_path / "log", "--detections", coco), "not a text file", outputs=[tmp_path / "log"])


@pytest.mark.parametrize("intr", ["nan,nan,320,240", "535,inf,320,240", "0,535,320,240"])
def test_bad_intrinsics_text(tiny_tum, tmp_path, cli_fails, intr):
    """NaN, infinite or zero intrinsics on the command line: one line."""
    args = _args(tiny_tum, tmp_path / "log")
    args[args.index("tum-fr3")] = intr
    cli_fails(args, "intrinsics", "finite positive", outputs=[tmp_path / "log"])


@pytest.mark.parametrize("text", ["fx: .nan\nfy: 500\ncx: 320\ncy: 240\n", "fx: 500\nfy: -1\ncx: 320\ncy: 240\n",
                                  "fx: 500\nfy: 500\ncx: .inf\ncy: 240\n"])
def test_bad_intrinsics_file(tiny_tum, tmp_path, cli_fails, text):
    """An intrinsics YAML with NaN, a negative focal length or an infinite centre: one line naming the file."""
    f = tmp_path / "intr.yaml"
    f.write_text(text)
    args = _args(tiny_tum, tmp_path / "log")
    args[args.index("tum-fr3")] = f
    cli_fails(args, "intr.yaml", "camera intrinsics", outputs=[tmp_path / "log"])


def test_recording_intrinsics_are_checked():
    """Intrinsics a recording brings (a CameraInfo) go through the same check."""
    from npslam_cli.sources.ingest import check_intrinsics

    with pytest.raises(InputError, match="camera intrinsics"):
        check_intrinsics(Intrinsics(float("nan"), 500.0, 320.0, 240.0), "rec.mcap")
    with pytest.raises(InputError, match="image size"):
        check_intrinsics(Intrinsics(500.0, 500.0, 320.0, 240.0, 0, 480), "rec.mcap")
    assert parse_intrinsics("500,500,320,240") == Intrinsics(500.0, 500.0, 320.0, 240.0)


@pytest.mark.parametrize("gt, needle", [
    ("100 0 0 0 0 0 0 1\n100 0 0 0 0 0 0 1\n100 0 0 0 0 0 0 1\n", "increase strictly"),
    ("100 0 0 0 0 0 0 3\n101 0 0 0 0 0 0 1\n102 0 0 0 0 0 0 1\n", "norm is 3"),
    ("100 0 0 0 0 0 0 0\n101 0 0 0 0 0 0 1\n102 0 0 0 0 0 0 1\n", "norm is 0"),
    ("100 1e300 0 0 0 0 0 1\n101 0 0 0 0 0 0 1\n102 0 0 0 0 0 0 1\n", "bounded"),
])
def test_bad_trajectory(tiny_tum, tmp_path, cli_fails, gt, needle):
    """Ground truth (here also the odometry) with constant stamps, a non-unit or zero quaternion, or a
    position of 1e300: one line, nothing written."""
    (tiny_tum / "gt.txt").write_text(gt)
    cli_fails(_args(tiny_tum, tmp_path / "log"), needle, outputs=[tmp_path / "log"], inputs=[tiny_tum])


def test_output_inside_the_recording(tiny_tum, cli_fails):
    """An output inside the recording folder is refused (with --force it could replace part of it)."""
    cli_fails(_args(tiny_tum, tiny_tum / "log", "--force"), "lies inside the input", inputs=[tiny_tum])
    gt = tiny_tum.parent / "gt.txt"
    gt.write_text((tiny_tum / "gt.txt").read_text())
    args = _args(tiny_tum, gt, "--force")
    args[args.index(tiny_tum / "gt.txt")] = gt
    cli_fails(args, "is also an input", inputs=[tiny_tum, gt])


def test_output_exists_checked_before_ingesting(tiny_tum, tmp_path, monkeypatch):
    """An existing output is refused before the recording is read (RGB-D odometry took 20 s first)."""
    import npslam_cli.sources.ingest.build as build

    (tmp_path / "log").mkdir()
    called = []
    monkeypatch.setattr(build, "ingest", lambda *a, **k: called.append(a))
    r = runner.invoke(app, [str(a) for a in _args(tiny_tum, tmp_path / "log")])
    assert r.exit_code == 1 and "already exists" in r.stderr and not called
