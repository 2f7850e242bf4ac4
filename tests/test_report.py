"""report: metrics on constructed cases with known answers, the pages, the figures and map.mcap."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pandas as pd
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from typer.testing import CliRunner

from npslam_cli.cli import app
from npslam_cli.config import NpslamConfig, OptimizeConfig
from npslam_cli.core.geometry import planar
from npslam_cli.core.optimize import optimize
from npslam_cli.reporting.metrics import association_scores, object_errors, trajectory_errors
from npslam_cli.reporting.pages import FIGURES, build_report


def _poses(xy: np.ndarray, yaw: np.ndarray) -> pd.DataFrame:
    df = pd.DataFrame(planar(xy[:, 0], xy[:, 1], yaw), columns=["x", "y", "z", "qx", "qy", "qz", "qw"])
    df.insert(0, "stamp", np.arange(len(xy)) * 0.1)
    df.insert(0, "frame", np.arange(len(xy)))
    return df


@pytest.fixture
def wiggle() -> pd.DataFrame:
    t = np.linspace(0, 6, 200)
    return _poses(np.column_stack([t, np.sin(t)]), np.arctan2(np.cos(t), 1.0))


def test_shifted_trajectory_known_ate(wiggle):
    """A copy shifted by (0.3, -0.4): ATE 0.5 without alignment, 0 with (auto aligns: frames differ)."""
    shifted = wiggle.copy()
    shifted["x"] += 0.3
    shifted["y"] -= 0.4
    raw = trajectory_errors(shifted, wiggle, align="none", planar=True)
    assert raw["ate_rmse"] == pytest.approx(0.5, abs=1e-9) and raw["aligned"] == "none"
    auto = trajectory_errors(shifted, wiggle, planar=True)
    assert auto["aligned"] == "se2" and auto["ate_rmse"] < 1e-9
    assert auto["rpe_rmse"] < 1e-9


def test_rotated_trajectory_aligned_se2(wiggle):
    """Rotated by 30 degrees about the first pose and shifted: SE(2) alignment recovers it exactly."""
    c, s = math.cos(math.pi / 6), math.sin(math.pi / 6)
    xy = wiggle[["x", "y"]].to_numpy() @ np.array([[c, s], [-s, c]]) + [1.0, 2.0]
    yaw = np.arctan2(np.cos(np.linspace(0, 6, 200)), 1.0) + math.pi / 6
    moved = _poses(xy, yaw)
    assert trajectory_errors(moved, wiggle, planar=True)["ate_rmse"] < 1e-9
    assert trajectory_errors(moved, wiggle, align="none", planar=True)["ate_rmse"] > 1.0


def test_same_frame_not_aligned(wiggle):
    """Same first pose: no alignment, and a known noise level comes out as the ATE."""
    noisy = wiggle.copy()
    noisy.loc[1:, "x"] += 0.2  # every pose but the first off by 0.2 m
    out = trajectory_errors(noisy, wiggle, planar=True)
    assert out["aligned"] == "none"
    assert out["ate_rmse"] == pytest.approx(math.sqrt(199 / 200) * 0.2, rel=1e-9)


def test_one_known_false_object():
    """Three true objects each estimated 0.1 m off, one wrong label, plus one far false object."""
    gt = pd.DataFrame({"object": [0, 1, 2], "label": ["a", "b", "c"], "x": [0.0, 5.0, 0.0], "y": [0.0, 0.0, 5.0],
                       "z": 0.0})
    est = pd.DataFrame({"object": [0, 1, 2, 3], "label": ["a", "b", "a", "c"], "x": [0.1, 5.0, 0.0, 9.0],
                        "y": [0.0, 0.1, 4.9, 9.0], "z": 0.0})
    out = object_errors(est, gt, gate=0.5, planar=True)
    assert out["matched"] == 3 and out["false_objects"] == 1 and out["missed_objects"] == 0
    assert out["count_error"] == 1
    assert out["mean_matched_distance"] == pytest.approx(0.1)
    assert out["class_accuracy"] == pytest.approx(2 / 3)


def test_known_ari_and_purity():
    """truth 0 0 1 1 against clusters 0 1 0 1: ARI -0.5 (by hand), purity 0.5; identical partitions give 1."""
    meas = pd.DataFrame({"det": [0, 1, 2, 3], "gt_object": [0, 0, 1, 1]})
    crossed = association_scores(pd.DataFrame({"det": [0, 1, 2, 3], "object": [0, 1, 0, 1]}), meas)
    assert crossed["ari"] == pytest.approx(-0.5) and crossed["purity"] == pytest.approx(0.5)
    same = association_scores(pd.DataFrame({"det": [0, 1, 2, 3], "object": [7, 7, 3, 3]}), meas)
    assert same["ari"] == pytest.approx(1.0) and same["nmi"] == pytest.approx(1.0)


@pytest.fixture(scope="module")
def small_report(small_log, tmp_path_factory):
    results = {m: optimize(small_log, small_log.odometry, OptimizeConfig(method=m)) for m in ("ol", "np-graph", "oracle")}
    folder = tmp_path_factory.mktemp("report")
    return build_report(NpslamConfig(), small_log, results, folder), folder


def test_pages_reference_every_figure(small_report):
    """Every PNG drawn is embedded in report.html and linked from report.md; metrics.json lists them."""
    rep, folder = small_report
    pngs = sorted(p.name for p in (folder / "figures").glob("*.png"))
    assert pngs == sorted(rep.figures)
    # all of them but the frames with their boxes, which need a recording's images (a simulated log has none)
    assert set(FIGURES) - set(pngs) == {"association_frames.png"} and "association_frames.png" in rep.skipped
    page = (folder / "report.html").read_text()
    md = (folder / "report.md").read_text()
    for name in pngs:
        assert f"id='{name}'" in page and f"figures/{name}" in md
    assert page.count("data:image/png;base64,") == len(pngs)
    saved = json.loads((folder / "metrics.json").read_text())
    assert set(saved["methods"]) == {"ol", "np-graph", "oracle"} and saved["figures"] == rep.figures
    assert "| np-graph |" in md


def test_report_mcap_markers_match_objects(small_report):
    """An independent reader (rosbags) finds one sphere per object in each method's last /objects."""
    rep, folder = small_report
    last: dict[str, object] = {}
    with AnyReader([folder / "map.mcap"], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        for c, _, raw in r.messages():
            if c.topic.endswith("/objects"):
                last[c.topic] = r.deserialize(raw, c.msgtype)
    for name, res in rep.results.items():
        spheres = [m for m in last[f"/{name}/objects"].markers if m.type == 2 and m.action == 0]
        assert len(spheres) == len(res.objects)
        gt = last[f"/{name}/ground_truth/objects"].markers  # the ground truth as the report aligned it to each method
        assert len([m for m in gt if m.type == 2 and m.action == 0]) == len(rep.log.gt_objects)


def test_report_without_ground_truth(small_log, tmp_path):
    """No ground truth: the metrics that need none, and what was left out and why."""
    bare = dataclasses.replace(small_log, gt_poses=None, gt_objects=None,
                               measurements=small_log.measurements.drop(columns=["gt_object"]))
    res = {"np-graph": optimize(bare, bare.odometry, OptimizeConfig())}
    rep = build_report(NpslamConfig(), bare, res, tmp_path)
    m = rep.metrics["np-graph"]
    assert {"n_objects", "n_inliers", "mean_object_variance"} <= set(m)
    assert not {"ate_rmse", "matched", "ari"} & set(m)
    assert {"trajectory metrics", "objects metrics", "association metrics", "ground_truth.png"} <= set(rep.skipped)
    assert "ground_truth.png" not in rep.figures and "left out" in (tmp_path / "report.md").read_text().lower()


def test_report_cli(tmp_path):
    """npslam report on optimize outputs; a folder that is not a run is one line and exit 1."""
    runner = CliRunner()
    cfg = tmp_path / "c.yaml"
    cfg.write_text("simulate:\n  n_poses: 150\n")
    for args in (["simulate", str(tmp_path / "sim"), "-c", str(cfg)], ["fbf-init", str(tmp_path / "sim"), str(tmp_path / "fbf")],
                 ["optimize", str(tmp_path / "fbf"), str(tmp_path / "np")],
                 ["optimize", str(tmp_path / "fbf"), str(tmp_path / "or"), "--method", "oracle"]):
        assert runner.invoke(app, args).exit_code == 0, args
    r = runner.invoke(app, ["report", str(tmp_path / "np"), str(tmp_path / "or"), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    assert "np-graph" in r.stdout and "oracle" in r.stdout and (tmp_path / "rep" / "report.html").exists()
    r = runner.invoke(app, ["report", str(tmp_path / "np"), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 1 and "exists" in r.output
    r = runner.invoke(app, ["report", str(tmp_path / "sim"), "--out", str(tmp_path / "rep2")])
    assert r.exit_code == 1 and len(r.output.strip().splitlines()) == 1 and "simulate output" in r.output
    assert not (tmp_path / "rep2").exists()


def test_report_runs_no_solver(stages, monkeypatch):
    """Figure 2 comes from the fbf-init output the run started from (found through its manifest), never from a
    solve of report's own; with no fbf-init to find (and no ol run) the figure is left out, saying why."""
    import shutil

    from npslam_cli import pipeline
    from npslam_cli.core.graph import PoseGraph

    cfg = NpslamConfig.model_validate({"optimize": {"method": "nn"}})
    pipeline.optimize_run(cfg, stages / "fbf", stages / "nn")

    def no_solve(*args, **kwargs):
        raise AssertionError("report ran the solver")

    monkeypatch.setattr(PoseGraph, "optimize", no_solve)
    rep = pipeline.report(cfg, [stages / "nn"], stages / "rep")
    assert "fbf_init.png" in rep.figures and set(rep.results) == {"nn"}
    manifest = json.loads((stages / "rep" / "manifest.json").read_text())
    assert any(k.startswith("../fbf/") for k in manifest["inputs"])
    shutil.rmtree(stages / "fbf")
    rep = build_report(cfg, rep.log, rep.results, stages / "rep2")
    assert "fbf_init.png" not in rep.figures and "fbf-init" in rep.skipped["fbf_init.png"]


def test_figures_numbered_once_and_curves_explained(small_report):
    """Every figure has its own number; the page says why the graph error rises over the iterations."""
    numbers = [FIGURES[f].split(":")[0] for f in FIGURES]
    assert all(n.startswith("Figure ") for n in numbers) and len(set(numbers)) == len(numbers)
    rep, folder = small_report
    assert "iteration_curves.png" in rep.figures
    for page in ((folder / "report.md").read_text(), (folder / "report.html").read_text()):
        assert "graph error rises over the iterations because more measurements enter the graph" in page


def test_rpe_step_reported(small_report):
    """The RPE's step (report.rpe_delta, report.rpe_unit) is in the table header, the pages and metrics.json."""
    from npslam_cli.reporting.pages import table_rows

    rep, folder = small_report
    head, _ = table_rows(rep.metrics)
    assert "RPE [m] (Δ = 10 frames)" in head
    assert "10 frames apart" in (folder / "report.md").read_text()
    assert "10 frames apart" in (folder / "report.html").read_text()
    assert json.loads((folder / "metrics.json").read_text())["rpe"] == {"delta": 10, "unit": "frames"}


def test_rpe_in_meters(wiggle):
    """rpe_unit m (evo's delta_unit meters): a shifted copy has no relative error; a step longer than the
    path leaves the RPE out; a fraction of a frame is refused."""
    shifted = wiggle.copy()
    shifted["x"] += 0.3
    out = trajectory_errors(shifted, wiggle, planar=True, rpe_delta=0.5, rpe_unit="m")
    assert out["rpe_rmse"] < 1e-9 and (out["rpe_delta"], out["rpe_unit"]) == (0.5, "m")
    assert "rpe_rmse" not in trajectory_errors(shifted, wiggle, planar=True, rpe_delta=1000.0, rpe_unit="m")
    with pytest.raises(ValueError, match="whole number of frames"):
        NpslamConfig.model_validate({"report": {"rpe_delta": 2.5}})
    assert NpslamConfig.model_validate({"report": {"rpe_delta": 2.5, "rpe_unit": "m"}}).report.rpe_delta == 2.5


def test_metrics_json_writes_null_for_nan(small_log, tmp_path):
    """A metric with nothing to average (no object with two measurements: NaN variance) is null in metrics.json."""
    res = {"np-graph": optimize(small_log, small_log.odometry, OptimizeConfig())}
    res["np-graph"] = dataclasses.replace(res["np-graph"], objects=res["np-graph"].objects.assign(n_measurements=1))
    rep = build_report(NpslamConfig(), small_log, res, tmp_path)
    assert rep.metrics["np-graph"]["mean_object_variance"] is None

    def no_constant(name):
        raise ValueError(name)

    saved = json.loads((tmp_path / "metrics.json").read_text(), parse_constant=no_constant)
    assert saved["methods"]["np-graph"]["mean_object_variance"] is None
