"""Objects from boxes alone (issue 25): the bearing measurement, its placement by triangulation, the two box-only
readers and their bad input, the simulated bearing preset against the oracle, and a cut of a real TUM log."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from npslam_cli.config import BearingConfig, OptimizeConfig, SimulateConfig
from npslam_cli.core.bearings import is_bearing_log, place_bearings, triangulate
from npslam_cli.core.geometry import POSE_COLUMNS
from npslam_cli.core.optimize import optimize
from npslam_cli.core.optimize.problem import prepare
from npslam_cli.reporting.metrics import evaluate
from npslam_cli.sources.simulate import simulate

FR3 = "tum_fr3_long_office_household"


@pytest.fixture(scope="module")
def bearing_paper():
    return simulate(SimulateConfig(preset="paper", seed=0, measurement="bearing"))


@pytest.mark.parametrize("planar", [True, False])
def test_triangulate_recovers_the_point(planar):
    """Noiseless rays from five origins meet at the point; its covariance shrinks with the rays' sigma."""
    rng = np.random.default_rng(3)
    X = np.array([2.0, 1.0, 0.0 if planar else 0.5])
    o = rng.uniform(-1, 1, (5, 3))
    if planar:
        o[:, 2] = 0.0
    d = (X - o) / np.linalg.norm(X - o, axis=1)[:, None]
    got, P, depth, _ = triangulate(o, d, np.full(5, 0.01), planar, 0.3, np.zeros(5), (0.0, 0.0))
    dim = 2 if planar else 3
    assert np.allclose(got, X[:dim], atol=1e-9)
    assert np.allclose(depth, np.linalg.norm(X - o, axis=1), atol=1e-9)
    _, P2, _, _ = triangulate(o, d, np.full(5, 0.001), planar, 0.3, np.zeros(5), (0.0, 0.0))
    assert np.allclose(P2, P / 100.0, rtol=1e-6)


def test_simulated_bearings_are_rays(bearing_paper):
    """measurement=bearing: unit rays with their sigma, the same frames and truth as the position log."""
    m = bearing_paper.measurements
    assert is_bearing_log(bearing_paper) and set(m["kind"]) == {"bearing"}
    assert np.allclose(np.linalg.norm(m[["x", "y", "z"]].to_numpy(), axis=1), 1.0)
    assert np.allclose(m["bearing_sigma"], np.radians(1.0))
    pos = simulate(SimulateConfig(preset="paper", seed=0))
    assert len(pos.measurements) == len(m) and not is_bearing_log(pos)


def test_placed_rays_are_consistent_with_the_truth(bearing_paper):
    """The placed rays, seen from the true poses, lie about their true objects as their covariances say (mean
    squared Mahalanobis near the dimension), and every ray is placed or counted as unplaced with a reason."""
    pl = place_bearings(bearing_paper, BearingConfig())
    assert pl.summary["placed_rays"] + len(pl.unplaced) == len(bearing_paper.measurements)
    assert sum(pl.summary["unplaced"].values()) == len(pl.unplaced)
    assert pl.summary["placed_rays"] > 0.6 * len(bearing_paper.measurements)
    p = prepare(bearing_paper, OptimizeConfig())
    w, c = p.world(bearing_paper.gt_poses[POSE_COLUMNS].to_numpy(), shared=True)
    objs = bearing_paper.gt_objects.set_index("object")
    ok = p.gt_object >= 0
    r = w[ok] - objs.loc[p.gt_object[ok], ["x", "y"]].to_numpy()
    m2 = np.einsum("ni,nij,nj->n", r, np.linalg.inv(c[ok]), r)
    assert 1.0 < float(np.mean(m2)) < 4.0, np.mean(m2)


def test_bearing_paper_np_graph_within_the_oracles_tolerance(bearing_paper):
    """The paper's scene seen by a camera without depth: np-graph's objects within 1 of the oracle's, its ATE at
    most 1.2 x the oracle's, and both better than dead reckoning. Every map lists every detection."""
    warnings.simplefilter("ignore")
    out = {}
    for m in ("ol", "oracle", "np-graph"):
        res = optimize(bearing_paper, bearing_paper.odometry, OptimizeConfig(method=m))
        assert sorted(res.associations["det"]) == sorted(bearing_paper.measurements["det"])
        assert "bearing" in res.notes
        out[m] = (len(res.objects), evaluate(res, bearing_paper)["ate_rmse"])
    assert abs(out["np-graph"][0] - out["oracle"][0]) <= 1, out
    assert out["np-graph"][1] <= 1.2 * out["oracle"][1], out
    assert out["oracle"][1] < out["ol"][1], out


def _cut(shared: Path, dest: Path, frames: int) -> Path:
    """The first `frames` frames of the fr3 long-office box log (a frame list, their box files, the ground truth)."""
    src = shared / FR3
    (dest / "yolo_txts").mkdir(parents=True)
    lines = [ln for ln in (src / "rgb_full_demo.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    (dest / "rgb.txt").write_text("\n".join(["# timestamp filename"] + lines[:frames]) + "\n")
    for ln in lines[:frames]:
        t = ln.split()[0]
        shutil.copy(src / "yolo_txts" / f"{t}.txt", dest / "yolo_txts" / f"{t}.txt")
    shutil.copy(src / "groundtruth.txt", dest / "groundtruth.txt")
    return dest


@pytest.fixture(scope="module")
def fr3_cut(tmp_path_factory):
    from helpers import SHARED_DATA

    if not (SHARED_DATA / FR3).is_dir():
        pytest.skip("../shared/data is not beside the checkout")
    return _cut(SHARED_DATA, tmp_path_factory.mktemp("fr3") / "cut", 300)


def test_tum_box_log_through_every_stage(fr3_cut, tmp_path):
    """300 real frames of boxes alone, detect-ingest -> fbf-init -> optimize -> report: with the ground truth as
    odometry np-graph keeps it (ATE <= 0.01 m); with drift np-graph's ATE is at most dead reckoning's."""
    from typer.testing import CliRunner

    from npslam_cli.cli import app

    def run(*args):
        r = CliRunner().invoke(app, [str(a) for a in args])
        assert r.exit_code == 0, (args, r.output, r.exception)

    ate = {}
    for odo in ("groundtruth", "drifted:0"):
        d = tmp_path / odo.replace(":", "")
        run("detect-ingest", fr3_cut, d / "log", "--intrinsics", "tum-fr3", "--odometry", odo)
        ds = json.loads((d / "log" / "dataset.json").read_text())
        assert ds["measurement"] == "bearing" and ds["camera"]["fx"] == 535.4
        run("fbf-init", d / "log", d / "fbf")
        for m in ("ol", "np-graph"):
            run("optimize", d / "fbf", d / m, "--method", m)
        run("report", d / "ol", d / "np-graph", "--out", d / "report")
        met = json.loads((d / "report" / "metrics.json").read_text())
        met = met.get("methods", met)
        ate[odo] = {m: met[m]["ate_rmse"] for m in ("ol", "np-graph")}
    assert ate["groundtruth"]["np-graph"] <= 0.01, ate
    assert ate["drifted:0"]["np-graph"] <= ate["drifted:0"]["ol"], ate


def test_oaslam_json_reads(shared_data, tmp_path):
    """OA-SLAM's JSON: frames in order, boxes as rays, the frames the motion capture lost left out with their boxes."""
    from npslam_cli.config import IngestConfig
    from npslam_cli.sources.ingest.boxes import ingest_boxes

    log, summary = ingest_boxes(shared_data / "tum_fr2_desk_oaslam", "oaslam-json", IngestConfig(odometry="drifted:1"),
                                "tum-fr2", None)
    assert summary["frames"] == 2965 and 2200 < summary["ground_truth_frames"] < 2300
    assert summary["odometry_end_drift_m"] == pytest.approx(0.4, abs=1e-3)
    assert np.allclose(np.linalg.norm(log.measurements[["x", "y", "z"]].to_numpy(), axis=1), 1.0)
    assert (log.measurements["z"] > 0).all()  # in front of the camera


@pytest.mark.parametrize("breakage, needles", [
    ("zero", ("yolo_txts/", "row 1", "zero-size box")),
    ("outside", ("yolo_txts/", "row 1", "outside the 640x480 image")),
    ("extra", ("a box file for a frame rgb.txt does not list",)),
    ("missing", ("rgb.txt", "has no box file")),
    ("intrinsics", ("needs the camera", "--intrinsics")),
    ("row", ("yolo_txts/", "row 1", "expected 'class x y w h score'")),
    ("nolist", ("rgb.txt", "lists no frames")),
])
def test_bad_box_input(fr3_cut, tmp_path, cli_fails, breakage, needles):
    """Bad box input: one line naming the file (and row), exit 1, nothing written."""
    folder = shutil.copytree(fr3_cut, tmp_path / "in")
    first = sorted((folder / "yolo_txts").glob("*.txt"))[0]
    if breakage == "zero":
        first.write_text("56 16 256 0 215 0.9\n")
    elif breakage == "outside":
        first.write_text("56 700 256 20 20 0.9\n")
    elif breakage == "extra":
        (folder / "yolo_txts" / "1.000000.txt").write_text("56 16 256 20 20 0.9\n")
    elif breakage == "missing":
        first.unlink()
    elif breakage == "row":
        first.write_text("56 16 abc 20 20 0.9\n")
    elif breakage == "nolist":
        (folder / "rgb.txt").write_text("# timestamp filename\n")
    args = ["detect-ingest", folder, tmp_path / "log"] + ([] if breakage == "intrinsics" else ["--intrinsics", "tum-fr3"])
    cli_fails(args, *needles, outputs=[tmp_path / "log"], inputs=[folder])


def test_dense_candidates_give_the_same_association(monkeypatch):
    """The detection-level sweep with every live cluster as a candidate (dense) reaches the association the k-d
    tree's neighbour lists reach, on the paper scene from its tracklets."""
    from npslam_cli.core.class_model import dirichlet_prior, label_evidence
    from npslam_cli.core.optimize import associate as assoc_mod
    from npslam_cli.core.optimize.problem import base_log_density
    from npslam_cli.core.optimize.tracklets import build_tracklets

    log = simulate(SimulateConfig(preset="hard", seed=1))
    cfg = OptimizeConfig()
    p = prepare(log, cfg)
    alpha = dirichlet_prior(len(p.classes), cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(p.label, p.score, len(p.classes), cfg.soft_counts)
    w, c = p.world(p.odometry)
    log_p0 = base_log_density(w, cfg.base_margin)
    tr = build_tracklets(p, p.odometry, ev, alpha, cfg.dp_concentration, log_p0, cfg.gate_chi2, cfg.pass_gap, True)
    inp = assoc_mod.AssociationInput(w, c, p.label, p.score, ev, alpha, cfg.dp_concentration, log_p0, cfg.gate_chi2,
                                     True, p.frame_index)
    sparse = assoc_mod.associate(inp, tr.of, cfg.max_sweeps)
    monkeypatch.setattr(assoc_mod, "DENSE_NEIGHBOURS", -1)
    dense = assoc_mod.associate(inp, tr.of, cfg.max_sweeps)
    assert sparse.n_changed > 0
    assert np.array_equal(sparse.assignment, dense.assignment)


def test_size_prior_adds_depth_information():
    """A range prior from the box's size (bearing.size_prior) adds information along the rays: the same rays with
    it have a smaller depth variance, and a prior at the true range leaves the point where the rays put it."""
    from npslam_cli.core.size_prior import CLASS_SIZE, range_prior

    X = np.array([0.2, 0.1, 2.0])
    o = np.column_stack([np.linspace(-0.05, 0.05, 6), np.zeros(6), np.zeros(6)])
    d = (X - o) / np.linalg.norm(X - o, axis=1)[:, None]
    sig = np.full(6, 0.005)
    extent = CLASS_SIZE["cup"] / np.linalg.norm(X - o, axis=1)  # the box each ray would see of a cup at X
    prior = range_prior(np.array(["cup"] * 6), extent, 6, 0.5)
    assert prior is not None and np.allclose(prior[0], np.linalg.norm(X - o, axis=1))
    assert range_prior(np.array(["no such class"] * 6), extent, 6, 0.5) is None
    args = (o, d, sig, False, 0.3, np.zeros(6), (0.0, 0.0))
    X0, P0, _, _ = triangulate(*args)
    X1, P1, _, _ = triangulate(*args, prior)
    u = X / np.linalg.norm(X)
    assert u @ P1 @ u < u @ P0 @ u
    assert np.allclose(X1, X, atol=1e-3) and np.allclose(X0, X, atol=1e-9)


@pytest.mark.parametrize("content, needle", [("[]", "no frames"), ('[{"file_name": "1.0.png", "detections": [{"bbox"',
                                                                   "not JSON"),
                                            ('[{"file_name": "1.0.png", "detections": [{"bbox": [1, 2, 3, 4]}]}]',
                                             "entry 0")])
def test_bad_oaslam_json(tmp_path, cli_fails, content, needle):
    """An empty, cut or incomplete OA-SLAM detection file: one line naming it, exit 1, nothing written."""
    folder = tmp_path / "in"
    folder.mkdir()
    (folder / "detections.json").write_text(content)
    (folder / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n")
    cli_fails(["detect-ingest", folder, tmp_path / "log", "--intrinsics", "tum-fr2", "--set", "ingest.format=oaslam-json"],
              "detections.json", needle, outputs=[tmp_path / "log"], inputs=[folder])
