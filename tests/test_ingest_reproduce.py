"""detect-ingest's config.yaml repeats the ingest; every stage writes the config sections it reads and reruns from
them; ground-truth objects (--groundtruth-objects) reach the log, the metrics and the figures; the report says why
the graph error rises."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

from npslam_cli import pipeline
from npslam_cli.cli import app
from npslam_cli.config import NpslamConfig
from npslam_cli.io.artifacts import read_log
from npslam_cli.sources.ingest.truth import assign_truth, read_truth_objects

CAB = "tum_fr3_cabinet_cubeslam"
CUBOID = "truth_objects_benchun123.txt"
LOG_BYTES = ("measurements.parquet", "odometry.parquet", "dataset.json", "ground_truth/poses.parquet",
             "ground_truth/objects.parquet")
runner = CliRunner()


@pytest.fixture(scope="module")
def cabinet(shared_data) -> Path:
    return shared_data / CAB


def small_cabinet(cabinet: Path, folder: Path, frames: range) -> Path:
    """A TUM folder of a few cabinet keyframes (images as symlinks, no boxes inside), with their boxes, ground truth
    and intrinsics as files beside it in `folder`: rec/, boxes/, gt.txt, camera.yaml."""
    rec = folder / "rec"
    for sub in ("rgb", "depth"):
        (rec / sub).mkdir(parents=True)
    (folder / "boxes").mkdir()
    gt = (cabinet / "truth_cam_poses.txt").read_text().splitlines()
    for new, k in enumerate(frames):
        (rec / "rgb" / f"{new:04d}_rgb_raw.jpg").symlink_to(cabinet / "rgb" / f"{k:04d}_rgb_raw.jpg")
        (rec / "depth" / f"{new:04d}_depth_raw.png").symlink_to(cabinet / "depth" / f"{k:04d}_depth_raw.png")
        shutil.copy(cabinet / "detections_yolov2" / f"{k:04d}_yolo2_0.15.txt", folder / "boxes" / f"{new:04d}_yolo2_0.15.txt")
    (folder / "gt.txt").write_text("\n".join(gt[k] for k in frames) + "\n")
    (folder / "camera.yaml").write_text("fx: 535.4\nfy: 539.2\ncx: 320.1\ncy: 247.6\n")
    return rec


def _ok(args: list[str]) -> None:
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, (r.output, r.exception)


def _same_bytes(a: Path, b: Path, files: tuple[str, ...]) -> None:
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


def _config(folder: Path) -> dict:
    """config.yaml, after checking manifest.json's config says the same."""
    data = yaml.safe_load((folder / "config.yaml").read_text())
    assert json.loads((folder / "manifest.json").read_text())["config"] == data
    return data


# --- 1. detect-ingest's config.yaml repeats the ingest --------------------------------------------------------


def test_config_yaml_repeats_the_ingest(cabinet, tmp_path, monkeypatch):
    """Every input given as an option (boxes, intrinsics file, ground truth, its objects, an odometry file) and every
    --set lands in config.yaml, relative to the output; `detect-ingest DATASET OUT2 -c OUT/config.yaml` from another
    folder gives byte-identical measurements and odometry; an option given with -c replaces the file's setting."""
    small_cabinet(cabinet, tmp_path / "a", range(10, 16))
    (tmp_path / "a" / "objects.csv").write_text("object,label,x,y,z\n0,cabinet,-1.52988,0.456476,0.281575\n")
    rec = (tmp_path / "a" / "rec").resolve()
    monkeypatch.chdir(tmp_path / "a")
    _ok(["detect-ingest", rec, "out", "--detections", "boxes", "--intrinsics", "camera.yaml", "--label", "cabinet",
         "--groundtruth", "gt.txt", "--groundtruth-objects", "objects.csv", "--odometry", "gt.txt",
         "--set", "ingest.min_points=25", "--set", "ingest.workers=1"])
    cfg = _config(Path("out"))
    assert list(cfg) == ["ingest"]
    ing = cfg["ingest"]
    assert (ing["detections"], ing["intrinsics"], ing["groundtruth"], ing["groundtruth_objects"], ing["odometry"]) == \
        ("../boxes", "../camera.yaml", "../gt.txt", "../objects.csv", "../gt.txt")
    assert (ing["label"], ing["min_points"], ing["classes"]) == ("cabinet", 25, "coco80")
    manifest = json.loads(Path("out/manifest.json").read_text())
    assert {"../objects.csv", "../camera.yaml", "../gt.txt", "../boxes/0000_yolo2_0.15.txt"} <= set(manifest["inputs"])
    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path / "b")
    _ok(["detect-ingest", rec, "out2", "-c", "../a/out/config.yaml", "--set", "ingest.workers=2"])
    _same_bytes(tmp_path / "a" / "out", tmp_path / "b" / "out2", LOG_BYTES)
    log = read_log(Path("out2"))
    assert len(log.measurements) >= 5 and (log.measurements["gt_object"] == 0).all()
    assert _config(Path("out2"))["ingest"]["groundtruth"] == "../../a/gt.txt"  # relative to its own folder
    # an option beside -c wins: another label, and with it the ground-truth objects (labelled cabinet) are not of
    # the log's classes: refused in one line, nothing written (issue 22, case 12)
    r = runner.invoke(app, [str(a) for a in ["detect-ingest", rec, "out3", "-c", "../a/out/config.yaml", "--label", "shelf"]])
    assert r.exit_code == 1 and "'cabinet' is not among dataset.json classes" in r.output
    assert not Path("out3").exists()


# --- 2. each stage writes the sections it reads, and reruns from them -----------------------------------------


def test_stages_write_their_sections_and_rerun_from_them(tmp_path):
    """simulate: simulate; fbf-init and optimize: optimize; report: report; run: optimize, report, run (and simulate
    when it simulates). Settings of other sections are left out; each partial config.yaml given back with -c
    repeats the stage byte for byte; `config --dump -c` of a partial file still dumps every section."""
    t = tmp_path
    other = ["--set", "report.match_gate=0.3", "--set", "ingest.label=x"]
    _ok(["simulate", t / "sim", "--seed", "1", "--set", "simulate.n_poses=60", *other])
    assert list(_config(t / "sim")) == ["simulate"] and _config(t / "sim")["simulate"]["n_poses"] == 60
    _ok(["simulate", t / "sim2", "-c", t / "sim" / "config.yaml"])
    _same_bytes(t / "sim", t / "sim2", ("measurements.parquet", "odometry.parquet", "ground_truth/objects.parquet"))

    _ok(["fbf-init", t / "sim", t / "fbf", "--set", "optimize.noise.meas_sigma=0.2", *other])
    assert list(_config(t / "fbf")) == ["optimize"]
    _ok(["fbf-init", t / "sim", t / "fbf2", "-c", t / "fbf" / "config.yaml"])
    _same_bytes(t / "fbf", t / "fbf2", ("poses.parquet", "objects.parquet"))

    _ok(["optimize", t / "fbf", t / "opt", "--method", "nn", "--set", "optimize.gate_chi2=0.99", *other])
    cfg = _config(t / "opt")
    assert list(cfg) == ["optimize"] and cfg["optimize"]["method"] == "nn" and cfg["optimize"]["noise"]["meas_sigma"] is None
    _ok(["optimize", t / "fbf", t / "opt2", "-c", t / "opt" / "config.yaml"])
    _same_bytes(t / "opt", t / "opt2", ("poses.parquet", "objects.parquet", "associations.parquet"))
    assert json.loads((t / "opt2" / "manifest.json").read_text())["config"]["optimize"]["method"] == "nn"

    _ok(["report", t / "opt", "--out", t / "rep", "--set", "optimize.tau=0.6", *other])
    assert list(_config(t / "rep")) == ["report"] and _config(t / "rep")["report"]["match_gate"] == 0.3
    _ok(["report", t / "opt", "--out", t / "rep2", "-c", t / "rep" / "config.yaml"])
    _same_bytes(t / "rep", t / "rep2", ("metrics.json", "report.md"))

    _ok(["run", t / "sim", "--out", t / "run", "--methods", "ol,nn", *other])
    assert list(_config(t / "run")) == ["optimize", "report", "run"]
    assert [list(_config(t / "run" / d)) for d in ("fbf", "optimize-nn", "report")] == [["optimize"]] * 2 + [["report"]]
    _ok(["run", t / "sim", "--out", t / "run2", "-c", t / "run" / "config.yaml"])
    _same_bytes(t / "run", t / "run2", ("metrics.json", "optimize-nn/objects.parquet"))
    _ok(["run", "--out", t / "run3", "--methods", "ol", "--set", "simulate.n_poses=60"])
    assert list(_config(t / "run3")) == ["simulate", "optimize", "report", "run"]
    assert list(_config(t / "run3" / "log")) == ["simulate"]

    r = runner.invoke(app, ["config", "--dump", "-c", str(t / "opt" / "config.yaml")])
    dumped = yaml.safe_load(r.stdout)
    assert r.exit_code == 0 and list(dumped) == list(NpslamConfig.model_fields)
    assert dumped["optimize"]["method"] == "nn" and dumped["optimize"]["gate_chi2"] == 0.99


# --- 3. ground-truth objects ------------------------------------------------------------------------------------


def test_cuboid_and_table_formats(cabinet, tmp_path):
    """The surveyed cabinet cuboid (x y z yaw sx sy sz, no label: ingest.label), a CSV and a Parquet table give the
    same objects table; a table without `object` numbers its rows."""
    cub = read_truth_objects(cabinet / CUBOID, "cabinet")
    assert cub.to_dict("list") == {"object": [0], "label": ["cabinet"], "x": [-1.52988], "y": [0.456476], "z": [0.281575]}
    (tmp_path / "o.csv").write_text("label,x,y,z,note\ncabinet,-1.52988,0.456476,0.281575,surveyed\n")
    cub.to_parquet(tmp_path / "o.parquet")
    for f in ("o.csv", "o.parquet"):
        pd.testing.assert_frame_equal(read_truth_objects(tmp_path / f, "ignored"), cub, check_dtype=False)
    (tmp_path / "two.txt").write_text("# x y z yaw sx sy sz label\n1 2 0.5 0 0.3 0.3 0.5 chair\n4,5,0.5,0,0.3,0.3,0.5\n")
    two = read_truth_objects(tmp_path / "two.txt", "box")
    assert two["label"].tolist() == ["chair", "box"] and two["object"].tolist() == [0, 1] and two["x"].tolist() == [1, 4]


def test_gt_object_only_when_the_label_says_it():
    """One true object of each measured label: every measurement of it is that object; two of a label (or none):
    no gt_object, and the sentence says which label is ambiguous."""
    meas = pd.DataFrame({"det": [0, 1, 2], "label": ["chair", "tv", "chair"]})
    one = pd.DataFrame({"object": [3, 7, 9], "label": ["chair", "tv", "desk"], "x": 0.0, "y": 0.0, "z": 0.0})
    got, why = assign_truth(meas, one)
    assert got["gt_object"].tolist() == [3, 7, 3] and why.startswith("assigned")
    two = pd.concat([one, one.iloc[[0]].assign(object=4)], ignore_index=True)
    got, why = assign_truth(meas, two)
    assert "gt_object" not in got.columns and "chair (2 true objects)" in why and "tv" not in why


@pytest.mark.parametrize(("name", "text", "needles"), [
    ("c.txt", "1 2 3 0 0.5 0.5\n", ["line 1", "expected 7 numbers"]),
    ("c.txt", "# cuboid\n1 2 3 0 0.5 0.5 0.5\n1 nan 3 0 0.5 0.5 0.5\n", ["line 3", "y is not a finite number"]),
    ("c.txt", "1 2 3 0 0.5 -0.5 0.5\n", ["line 1", "half size sy"]),
    ("c.txt", "1 2 x 0 0.5 0.5 0.5\n", ["line 1", "could not convert"]),
    ("c.txt", "# nothing\n", ["no ground-truth objects"]),
    ("o.csv", "label,x,y\nchair,1,2\n", ["missing column(s) z"]),
    ("o.csv", "object,label,x,y,z\n0,chair,1,2,3\n0,tv,1,2,3\n", ["row 1", "column object", "duplicate"]),
    ("o.csv", "label,x,y,z\nchair,1,2,3\ntv,1,two,3\n", ["column y", "expected numbers"]),
    ("o.csv", "label,x,y,z\nchair,1,2,3\ntv,1,2e7,3\n", ["row 1", "column y", "bounded"]),
    ("o.parquet", "not parquet", ["not a readable PARQUET table"]),
    ("missing.csv", None, ["file not found"]),
])
def test_bad_truth_objects_one_line(tmp_path, cli_fails, tiny_tum, name, text, needles):
    """A bad ground-truth objects file stops detect-ingest with one line naming the file, the row and the problem
    (exit 1, nothing written)."""
    f = tmp_path / name
    if text is not None:
        f.write_text(text)
    cli_fails(["detect-ingest", tiny_tum, tmp_path / "out", "--intrinsics", "tum-fr3", "--groundtruth", tiny_tum / "gt.txt",
               "--odometry", "groundtruth", "--groundtruth-objects", f], str(f), *needles, outputs=[tmp_path / "out"],
              inputs=[tiny_tum])


def test_truth_objects_need_the_trajectory(tmp_path, cli_fails, tiny_tum):
    """Objects without the ground-truth trajectory whose frame they are in: one line saying so."""
    (tmp_path / "o.csv").write_text("label,x,y,z\nobject,0,0,1.5\n")
    cli_fails(["detect-ingest", tiny_tum, tmp_path / "out", "--intrinsics", "tum-fr3", "--odometry", "rgbd",
               "--groundtruth-objects", tmp_path / "o.csv"], "pass --groundtruth too", outputs=[tmp_path / "out"])


def test_object_error_without_gt_object(tmp_path):
    """Ground-truth objects whose labels do not tell the measurements' objects: the report still gives the object
    error (Hungarian matching of positions) and leaves only the association scores out."""
    from helpers import fabricate_log, straight_poses

    from npslam_cli.api import fbf_init, optimize
    from npslam_cli.reporting.metrics import evaluate

    log = fabricate_log(straight_poses(40), np.array([[1.0, 1.0], [2.5, -1.0]]), ["chair", "chair"])
    log.measurements = log.measurements.drop(columns="gt_object")
    m = evaluate(optimize(log, fbf_init(log), method="nn"), log)
    assert m["n_true"] == 2 and m["matched"] == 2 and m["mean_matched_distance"] < 0.05
    assert set(m["skipped"]) == {"association"}


@pytest.fixture(scope="module")
def cabinet_run(cabinet, tmp_path_factory):
    """detect-ingest of 10 cabinet keyframes with the surveyed cuboid, then run (ol, np-graph) with hard counts."""
    root = tmp_path_factory.mktemp("cabinet")
    small_cabinet(cabinet, root, range(10, 20))
    cfg = NpslamConfig.model_validate({"ingest": {"label": "cabinet", "odometry": "groundtruth"},
                                       "optimize": {"soft_counts": False}})
    pipeline.detect_ingest(cfg, root / "rec", root / "log", detections=root / "boxes", intrinsics="tum-fr3",
                           groundtruth=root / "gt.txt", groundtruth_objects=cabinet / CUBOID)
    return root, pipeline.run(cfg, root / "run", root / "log", ("ol", "np-graph"))


def test_cabinet_report_has_the_object_error(cabinet_run):
    """With the cuboid the cabinet's one map object is matched: an object error (under 0.3 m), and the association
    scores (every measurement is the one cabinet)."""
    root, summary = cabinet_run
    log = read_log(root / "log")
    assert log.gt_objects is not None and (log.measurements["gt_object"] == 0).all()
    m = json.loads((root / "run" / "report" / "metrics.json").read_text())["methods"]["np-graph"]
    assert m["n_objects"] == 1 and m["n_true"] == 1 and m["matched"] == 1
    assert 0 < m["mean_matched_distance"] < 0.3 and m["ari"] == 1.0
    assert "objects metrics" not in summary.report.skipped


def test_cabinet_ground_truth_figure_draws_the_object(cabinet, tmp_path, monkeypatch):
    """Figure 1 of the cabinet: its title counts 1 object, and a marker sits at the cuboid's centre."""
    from npslam_cli.reporting import figures

    drawn: dict[str, tuple[str, list[np.ndarray]]] = {}
    save = figures._save

    def spy(fig, path):
        ax = fig.axes[0]
        drawn[Path(path).name] = (ax.get_title(), [np.asarray(c.get_offsets()) for c in ax.collections])
        return save(fig, path)

    monkeypatch.setattr(figures, "_save", spy)
    small = tmp_path / "small"
    small_cabinet(cabinet, small, range(0, 3))
    cfg = NpslamConfig.model_validate({"ingest": {"label": "cabinet", "odometry": "groundtruth", "workers": 1}})
    pipeline.detect_ingest(cfg, small / "rec", tmp_path / "log", detections=small / "boxes", intrinsics="tum-fr3",
                           groundtruth=small / "gt.txt", groundtruth_objects=cabinet / CUBOID)
    log = read_log(tmp_path / "log")
    figures.ground_truth_scene(log, tmp_path / "ground_truth.png")
    title, points = drawn["ground_truth.png"]
    view = figures.top_view(log)
    centre = read_truth_objects(cabinet / CUBOID, "cabinet")[list(view)].to_numpy()[0]
    assert title.startswith("ground truth: 1 object,")
    assert any(len(p) and np.allclose(p, centre[None]) for p in points)


# --- 4. the report says why the graph error rises ---------------------------------------------------------------


def test_report_explains_the_graph_error_and_numbers_figures_once(cabinet_run):
    """report.html: a paragraph right before Figure 6 gives each iterating method's inliers, objects and graph error,
    the caption says why the error rises (more inliers, merged objects, not divergence); figure numbers run once,
    increasing."""
    root, _ = cabinet_run
    for page in ("report.html", "report.md"):
        text = (root / "run" / "report" / page).read_text()
        numbers = [int(n) for n in re.findall(r"(?:<figcaption>|!\[)Figure (\d+):", text)]
        assert numbers == sorted(set(numbers)) and len(numbers) >= 5, numbers
        n = len(read_log(root / "log").measurements)
        para = text.index(f"Graph error over the iterations (Figure 6): np-graph, iteration 3: inliers {n} of {n} "
                          f"measurements, objects 1 (FbF: {n}), graph error ")
        assert para < text.index("iteration_curves.png")
        note = text[text.index("iteration_curves.png"):]
        assert "fewer are outliers" in note and "not divergence" in note


def test_rgbd_odometry_same_bytes_every_run(cabinet):
    """RGB-D odometry (the reproduce-cabinet ingest's) repeats to the bit: open3d runs it on one thread (on two, its
    reductions differ by 1e-13 m between runs)."""
    from npslam_cli.config import IngestConfig
    from npslam_cli.sources.ingest import parse_intrinsics, read_recording
    from npslam_cli.sources.ingest.odometry import rgbd_odometry

    cfg = IngestConfig(label="cabinet")
    rec = read_recording(cabinet, cfg, parse_intrinsics("tum-fr3"))
    frames = rec.frames[:6]
    runs = [rgbd_odometry(frames, rec.intrinsics, cfg).poses.to_numpy().tobytes() for _ in range(2)]
    assert runs[0] == runs[1]
