"""`npslam export`: each format read back by an independent reader (pandas, json, open3d, rosbags) equals
objects.parquet; writing is atomic and refuses to overwrite; bad input is one line and exit code 1."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from helpers import copy_folders
from typer.testing import CliRunner

from npslam_cli import export, pipeline
from npslam_cli.cli import app
from npslam_cli.config import NpslamConfig
from npslam_cli.errors import OutputExistsError
from npslam_cli.stage import sha256

runner = CliRunner()
COV = list(export.COV_COLUMNS)


@pytest.fixture(scope="module")
def runs(stage_dirs, tmp_path_factory) -> Path:
    """conftest's `sim` and `fbf`, and `np` (np-graph on them), made once: copy before changing."""
    root = copy_folders(stage_dirs, tmp_path_factory.mktemp("export"), "sim", "fbf")
    cfg = NpslamConfig.model_validate({"optimize": {"method": "np-graph"}})
    pipeline.optimize_run(cfg, root / "fbf", root / "np")
    return root


@pytest.fixture
def run(runs, tmp_path) -> Path:
    """A private copy of the np-graph run (its log beside it, as the manifest records it)."""
    return copy_folders(runs, tmp_path, "sim", "np") / "np"


def _export(*args) -> str:
    r = runner.invoke(app, ["export", *map(str, args)])
    assert r.exit_code == 0, r.output
    return r.stdout


def _parquet(run: Path) -> pd.DataFrame:
    return pd.read_parquet(run / "objects.parquet")


def _classes(objs: pd.DataFrame) -> list[str]:
    return [c[2:] for c in objs.columns if c.startswith("p_") and c != "p_false"]


def test_csv_round_trips(run):
    """The CSV (default RUN/objects.csv) has one row per object with the parquet's values, bit for bit."""
    out = _export(run, "--format", "csv")
    assert "exported" in out and "np-graph" in out
    objs = _parquet(run)
    got = pd.read_csv(run / "objects.csv")
    cols = ["object", "label", "x", "y", "z", *COV, "n_measurements", "p_false", *(f"p_{c}" for c in _classes(objs))]
    assert list(got.columns) == cols and len(got) == len(objs) > 0
    pd.testing.assert_frame_equal(got, objs[cols].reset_index(drop=True), check_exact=True)


def _strict(text: str):
    def refuse(name: str):
        raise AssertionError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_json_round_trips_with_frame_and_provenance(run, tmp_path):
    """Strict JSON (no NaN): frame_id map, the method and provenance (the manifest's stage and log, the sha256 of
    the objects.parquet exported), and per object position, covariance matrix and posterior equal to the parquet."""
    target = tmp_path / "out" / "map.json"
    _export(run, "--format", "json", "--out", target)
    doc = _strict(target.read_text())
    objs = _parquet(run)
    assert doc["frame_id"] == "map" and doc["method"] == "np-graph" and doc["classes"] == _classes(objs)
    assert doc["stamp"] == pd.read_parquet(run / "poses.parquet")["stamp"].max()
    prov = doc["provenance"]
    assert prov["stage"] == "optimize" and prov["log"] == "../sim" and prov["objects_sha256"] == sha256(run / "objects.parquet")
    assert prov["config"]["optimize"]["method"] == "np-graph" and prov["run"] == "../np"  # relative to the file
    assert len(doc["objects"]) == len(objs)
    for rec, (_, row) in zip(doc["objects"], objs.iterrows(), strict=True):
        assert rec["object"] == row["object"] and rec["label"] == row["label"]
        assert rec["position"] == [row["x"], row["y"], row["z"]]
        c = rec["covariance"]
        assert [c[0][0], c[0][1], c[0][2], c[1][1], c[1][2], c[2][2]] == [row[k] for k in COV]
        assert np.array_equal(np.array(c), np.array(c).T)
        assert rec["n_measurements"] == row["n_measurements"] and rec["p_false"] == row["p_false"]
        assert rec["p_class"] == {k: row[f"p_{k}"] for k in _classes(objs)}


def test_json_has_null_for_a_missing_number():
    """A number that is not finite becomes null, so the document stays strict JSON."""
    objs = pd.DataFrame({"object": [0], "label": ["cup"], "x": [1.0], "y": [2.0], "z": [0.0], **{c: [0.0] for c in COV},
                         "n_measurements": [3], "p_false": [0.1], "p_cup": [float("nan")]})
    doc = export.json_document(export.ObjectMap(objs, ["cup"], "ol", 1.0))
    assert doc["objects"][0]["p_class"] == {"cup": None}
    _strict(json.dumps(doc, allow_nan=False))


def _read_ply(path: Path) -> tuple[list[str], list[str], np.ndarray]:
    """An ASCII PLY's comments, vertex property names and rows."""
    lines = path.read_text().splitlines()
    end = lines.index("end_header")
    comments = [ln[len("comment "):] for ln in lines[:end] if ln.startswith("comment ")]
    names = [ln.split()[2] for ln in lines[:end] if ln.startswith("property ")]
    return comments, names, np.array([[float(v) for v in ln.split()] for ln in lines[end + 1:]])


def test_ply_is_read_by_open3d_and_round_trips(run):
    """open3d reads one point per object at its position; every property (label as an index into the classes the
    comments list, covariance, posterior) equals the parquet."""
    import open3d as o3d

    _export(run, "--format", "ply")
    objs = _parquet(run)
    pc = o3d.io.read_point_cloud(str(run / "objects.ply"), format="ply")
    np.testing.assert_array_equal(np.asarray(pc.points), objs[["x", "y", "z"]].to_numpy())
    comments, names, rows = _read_ply(run / "objects.ply")
    classes = [c.split(" ", 2)[2] for c in comments if c.startswith("class ")]
    assert classes == _classes(objs)
    table = dict(zip(names, rows.T, strict=True))
    assert [classes[int(i)] for i in table["label"]] == objs["label"].tolist()
    for col in ["object", *COV, "n_measurements", "p_false"]:
        np.testing.assert_array_equal(table[col], objs[col].to_numpy(dtype=float))
    for i, c in enumerate(classes):
        np.testing.assert_array_equal(table[f"p_class_{i}"], objs[f"p_{c}"].to_numpy())


def test_ply_colours_are_the_reports_class_colours(run):
    """open3d reads each point's colour: its class's colour in the report's palette (reporting.palette)."""
    import open3d as o3d

    from npslam_cli.reporting.palette import class_color

    _export(run, "--format", "ply")
    objs = _parquet(run)
    classes = _classes(objs)
    pc = o3d.io.read_point_cloud(str(run / "objects.ply"), format="ply")
    want = np.array([class_color(classes, str(c)) for c in objs["label"]])
    np.testing.assert_allclose(np.asarray(pc.colors), np.round(want * 255) / 255, atol=1e-9)


def test_ellipsoid_mesh_is_read_by_open3d_with_each_covariance(run):
    """open3d reads the mesh (one closed ellipsoid per object, in its class colour); each object's vertices lie on
    the 95% ellipsoid of its covariance, (v - p)^T C^-1 (v - p) = chi2(0.95, 3); a planar map's (no z extent) is
    the flat ellipse, its vertices inside and its equator on it."""
    import open3d as o3d
    from scipy.stats import chi2

    _export(run, "--format", "ellipsoids")
    objs = _parquet(run)
    mesh = o3d.io.read_triangle_mesh(str(run / "objects.ellipsoids.ply"))
    per = len(export._unit_sphere()[0])
    assert len(mesh.vertices) == per * len(objs) and len(mesh.triangles) == len(export._unit_sphere()[1]) * len(objs)
    assert mesh.has_vertex_colors()
    v = np.asarray(mesh.vertices).reshape(len(objs), per, 3)
    m = export.read_object_map(run)
    for k, C in enumerate(m.covariances()):
        d = v[k] - objs[["x", "y", "z"]].to_numpy(float)[k]
        w, V = np.linalg.eigh(C)
        keep = w > 1e-12 * w.max()  # planar maps: no z extent
        proj = d @ V[:, keep]
        m2 = (proj**2 / w[keep]).sum(axis=1)
        if keep.all():  # a full 3D covariance: every vertex on the ellipsoid
            np.testing.assert_allclose(m2, chi2.ppf(0.95, 3), rtol=1e-6)
        else:  # a planar map's ellipsoid is flat: its vertices fill the ellipse, the equator on it
            assert m2.max() == pytest.approx(chi2.ppf(0.95, 3), rel=1e-6) and (m2 <= chi2.ppf(0.95, 3) * (1 + 1e-6)).all()
    one = o3d.geometry.TriangleMesh(mesh)
    one.remove_vertices_by_index(list(range(per, len(mesh.vertices))))
    assert one.is_edge_manifold() and one.is_watertight() or bool(np.allclose(v[0][:, 2], v[0][0, 2]))


def test_mcap_is_a_detection3d_array_rosbags_reads(run):
    """rosbags (Humble typestore, the file's own schema for vision_msgs) reads one Detection3DArray at the
    recording's final stamp in frame map: bbox centre = position, results[0] = (label, 1 - p_false) with the
    covariance in the pose's x, y, z block, id = the object id."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    _export(run, "--format", "mcap")
    objs = _parquet(run)
    t_end = pd.read_parquet(run / "poses.parquet")["stamp"].max()
    with AnyReader([run / "objects.mcap"], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        msgs = [(c.topic, c.msgtype, t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages()]
    assert len(msgs) == 1
    topic, msgtype, t, msg = msgs[0]
    assert topic == export.TOPIC and msgtype == "vision_msgs/msg/Detection3DArray"
    assert t == round(t_end * 1e9) and msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == t
    assert msg.header.frame_id == "map" and len(msg.detections) == len(objs)
    for det, (_, row) in zip(msg.detections, objs.iterrows(), strict=True):
        p = det.bbox.center.position
        assert (p.x, p.y, p.z) == (row["x"], row["y"], row["z"]) and det.id == str(row["object"])
        hyp = det.results[0]
        assert hyp.hypothesis.class_id == row["label"] and hyp.hypothesis.score == 1.0 - row["p_false"]
        c = hyp.pose.covariance.reshape(6, 6)
        assert [c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2], c[2, 2]] == [row[k] for k in COV]
        assert np.array_equal(c, c.T) and not c[3:].any()
        assert hyp.pose.pose.position.x == row["x"]


def test_fbf_init_output_exports(runs, tmp_path):
    """An fbf-init folder exports too: one object per detection, method ol."""
    target = tmp_path / "fbf.csv"
    assert "(ol," in _export(runs / "fbf", "--out", target)  # the format from the extension
    assert len(pd.read_csv(target)) == len(pd.read_parquet(runs / "sim" / "measurements.parquet"))


def test_exports_are_byte_identical_across_reruns(run, tmp_path):
    """The same run exported twice gives the same bytes in every format."""
    for fmt in export.FORMATS:
        a, b = tmp_path / f"a.{fmt}", tmp_path / f"b.{fmt}"
        _export(run, "-f", fmt, "-o", a)
        _export(run, "-f", fmt, "-o", b)
        assert a.read_bytes() == b.read_bytes(), fmt


def test_existing_file_kept_without_force_and_replaced_with_it(run, cli_fails):
    """A second export to the same file stops (one line, the file untouched); --force replaces it, leaving no
    temporary file."""
    _export(run, "-f", "csv")
    target = run / "objects.csv"
    target.write_text("mine\n")
    cli_fails(["export", run, "-f", "csv"], str(target), "already exists", "--force", inputs=[target])
    _export(run, "-f", "csv", "--force")
    assert target.read_text().startswith("object,label")
    assert not [p for p in run.iterdir() if p.name.startswith(".objects.csv.")]


def test_interrupted_write_leaves_nothing(run, monkeypatch):
    """Ctrl-C while the file is written: neither the file nor its temporary is left."""
    def boom(m, path):
        path.write_text("half")
        raise KeyboardInterrupt

    monkeypatch.setitem(export.WRITERS, "csv", boom)
    with pytest.raises(KeyboardInterrupt):
        export.export(run, "csv")
    assert not [p.name for p in run.iterdir() if "objects.csv" in p.name]


def test_rename_refuses_a_file_that_appeared_meanwhile(tmp_path):
    """Without force the final step is a hard link, which refuses a file another writer put there meanwhile."""
    target = tmp_path / "x.csv"

    def write(p: Path) -> None:
        p.write_text("new")
        target.write_text("theirs")

    with pytest.raises(OutputExistsError):
        export.write_atomic(target, [], False, write)
    assert target.read_text() == "theirs" and [p.name for p in tmp_path.iterdir()] == ["x.csv"]


def _drop_cov(run: Path) -> None:
    _parquet(run).drop(columns=COV).to_parquet(run / "objects.parquet")


def _not_psd(run: Path) -> None:
    o = _parquet(run)
    o.loc[2, "cov_xy"] = 10.0 * float(np.sqrt(o.loc[2, "cov_xx"] * o.loc[2, "cov_yy"]))
    o.to_parquet(run / "objects.parquet")


@pytest.mark.parametrize(("edit", "args", "needles"), [
    (None, ["-f", "xyz"], ["--format", "'xyz' is not one of csv, json, ply, mcap"]),
    (None, [], ["--format: give one of"]),
    (None, ["-f", "csv", "-o", "{run}/objects.parquet", "--force"], ["objects.parquet", "is also an input"]),
    (None, ["-f", "csv", "-o", "{run}"], ["contains the input"]),
    (None, ["-f", "csv", "-o", "{tmp}/adir", "--force"], ["adir", "is a folder"]),
    (_drop_cov, ["-f", "json"], ["objects.parquet", "no column(s) cov_xx", "rerun optimize"]),
    (_not_psd, ["-f", "ply"], ["objects.parquet", "row 2 (object 2)", "not a positive semi-definite covariance"]),
], ids=["format", "no-format", "over-input", "over-run", "folder", "old-map", "not-psd"])
def test_bad_input_is_one_line(run, tmp_path, cli_fails, edit, args, needles):
    """Each mistake: one `npslam: error:` line naming the file and the problem, exit 1, nothing written, the run
    untouched."""
    (tmp_path / "adir").mkdir()
    if edit is not None:
        edit(run)
    args = [a.format(run=run, tmp=tmp_path) for a in args]
    cli_fails(["export", run, *args], *needles, inputs=[run])
    assert not [p for p in run.iterdir() if p.name.startswith(("objects.", ".objects.")) and p.suffix != ".parquet"]


def test_folders_that_are_not_maps(runs, tmp_path, cli_fails):
    """A measurement log, a missing folder, a file: one line each."""
    cli_fails(["export", runs / "sim", "-f", "csv"], "manifest.json", "a simulate output, not an fbf-init or optimize output",
              outputs=[runs / "sim" / "objects.csv"], inputs=[runs / "sim"])
    cli_fails(["export", tmp_path / "nope", "-f", "csv"], "nope", "not a folder", outputs=[tmp_path / "nope"])
    (tmp_path / "f").write_text("x")
    cli_fails(["export", tmp_path / "f", "-f", "csv"], "not a folder")


def test_the_runs_own_files_are_never_replaced(run, cli_fails):
    """Every file of the run folder is an input of export: --out naming one is refused even with --force."""
    for name in ("map.mcap", "config.yaml", "trajectory.tum", "objects.parquet"):
        before = (run / name).read_bytes()
        cli_fails(["export", run, "-f", "mcap" if name.endswith("mcap") else "csv", "--out", run / name, "--force"],
                  "is also an input", inputs=[run / name])
        assert (run / name).read_bytes() == before


def test_an_export_inside_a_map_folder_is_not_one_of_its_artifacts(runs, tmp_path):
    """optimize from an fbf-init folder holding an export records the same inputs as without it, and deleting
    the export afterwards makes nothing stale."""
    copy_folders(runs, tmp_path, "sim", "fbf")
    cfg = NpslamConfig.model_validate({"optimize": {"method": "ol"}})
    pipeline.optimize_run(cfg, tmp_path / "fbf", tmp_path / "a")
    _export(tmp_path / "fbf", "-f", "json")
    _export(tmp_path / "fbf", "-f", "ply")
    pipeline.optimize_run(cfg, tmp_path / "fbf", tmp_path / "b")
    inputs = [json.loads((tmp_path / n / "manifest.json").read_text())["inputs"] for n in ("a", "b")]
    assert inputs[0] == inputs[1]
    (tmp_path / "fbf" / "objects.json").unlink()
    r = runner.invoke(app, ["report", str(tmp_path / "b"), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
