"""`npslam sweep`: cells over inputs x methods x grid as Dask tasks on a LocalCluster of 2 worker processes,
cached by their inputs' hash and config, atomic under a worker killed mid-cell."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pandas as pd
import pytest
import yaml
from helpers import npslam_command

from npslam_cli import pipeline
from npslam_cli.config import NpslamConfig, SimulateConfig
from npslam_cli.errors import ConfigError, OutputError
from npslam_cli.sweep import load_spec, plan, read_cell, run_sweep

# small simulated logs: 300 poses of the paper's scene (a cell takes well under a second)
SMALL = {"n_poses": 300}


def _spec(tmp_path: Path, data: dict, name: str = "spec.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of 2 worker processes, shared by the tests of this module (the kill test has its own)."""
    from distributed import LocalCluster

    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=50)
    yield c
    c.close()


def test_sweep_table_has_every_cell_and_a_rerun_reuses_them(tmp_path, cluster):
    spec = load_spec(_spec(tmp_path, {"inputs": [{"simulate": {"preset": "paper", "seeds": [0, 1], **SMALL}}],
                                      "methods": ["np-graph", "ol"], "grid": {"optimize.tau": [0.5, 0.6]}}))
    out = tmp_path / "sweep"
    first = run_sweep(spec, out, scheduler=cluster.scheduler_address)
    table = pd.read_parquet(out / "cells.parquet")
    # ol reads none of the grid's keys (sweep.METHOD_SETTINGS): its two tau points per seed are one cell, computed once
    assert (first.computed, first.reused, first.failed) == (6, 0, 0)
    assert len(table) == 8 and set(table["status"]) == {"ok"}
    assert sorted(zip(table["seed"], table["method"], table["optimize.tau"], strict=True)) == sorted(
        (s, m, t) for s in (0, 1) for m in ("np-graph", "ol") for t in (0.5, 0.6))
    assert table["cell"].nunique() == 6
    ol = table[table["method"] == "ol"]
    assert (ol.groupby("seed")["folder"].nunique() == 1).all() and (ol.groupby("seed")["ate_rmse"].nunique() == 1).all()
    for row in table.to_dict("records"):
        cell = json.loads((out / row["folder"] / "cell.json").read_text())
        assert cell["cell"] == row["cell"] and cell["metrics"]["ate_rmse"] == pytest.approx(row["ate_rmse"])
        assert (out / row["folder"] / "optimize" / "objects.parquet").exists()
        manifest = json.loads((out / row["folder"] / "manifest.json").read_text())
        assert row["method"] == "ol" or manifest["config"]["optimize"]["tau"] == row["optimize.tau"]
    # ol keeps every detection as an object; np-graph merges them into the few objects that 300 poses see
    by = table.groupby("method")["n_objects"].max()
    assert by["ol"] == table["n_detections"].min() or by["ol"] > 10 * by["np-graph"]
    npg = table[table["method"] == "np-graph"]
    assert (npg["matched"] >= npg["n_objects"] - 1).all()
    assert (out / "report" / "index.html").read_text().count("<h2>") >= 2
    assert sorted(p.name for p in (out / "report" / "figures").iterdir()) == ["heatmap_np-graph.png", "heatmap_ol.png"]
    before = (out / "cells.parquet").read_bytes()
    again = run_sweep(spec, out, scheduler=cluster.scheduler_address)
    assert (again.computed, again.reused) == (0, 8)
    assert (out / "cells.parquet").read_bytes() == before
    # fbf-init ran once per log (the methods and tau values share it: fbf-init reads neither)
    assert len(list((out / "fbf").iterdir())) == 2
    # another spec in the same folder needs --force (its table and report are replaced, the cells reused)
    wider = spec.model_copy(update={"grid": {"optimize.tau": [0.5, 0.6, 0.7]}})
    with pytest.raises(OutputError, match="another spec"):
        run_sweep(wider, out, scheduler=cluster.scheduler_address)
    third = run_sweep(wider, out, scheduler=cluster.scheduler_address, force=True)
    assert (third.computed, third.reused) == (2, 10)
    # a renamed input reuses its cells, and the table shows the name the spec gives now
    renamed = wider.model_copy(update={"inputs": [wider.inputs[0].model_copy(update={"name": "office-sim"})]})
    fourth = run_sweep(renamed, out, scheduler=cluster.scheduler_address, force=True)
    assert fourth.reused == 12 and set(fourth.table["input"]) == {"office-sim"}
    # a folder that is not a sweep's is refused
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="not a sweep's folder"):
        run_sweep(spec, tmp_path / "other", scheduler=cluster.scheduler_address)


def test_a_log_without_truth_skips_the_oracle_and_keeps_that(tmp_path, cluster, shared_data):
    """The authors' Stata office data (a dataset folder, no ground truth): the oracle's cell is `skipped`, kept
    like a finished one, so a rerun reuses every cell without starting a cluster."""
    spec = load_spec(_spec(tmp_path, {"inputs": [{"log": str(shared_data / "mu2016_stata_objects"), "name": "stata"}],
                                      "methods": ["ol", "oracle"]}))
    first = run_sweep(spec, tmp_path / "sweep", scheduler=cluster.scheduler_address)
    assert dict(zip(first.table["method"], first.table["status"], strict=True)) == {"ol": "ok", "oracle": "skipped"}
    assert first.failed == 0 and first.table.loc[0, "n_objects"] == 1591
    again = run_sweep(spec, tmp_path / "sweep", scheduler="tcp://127.0.0.1:1")  # no cluster is contacted
    assert (again.computed, again.reused) == (0, 2)


def test_log_inputs_are_keyed_by_content_and_failures_stay_in_their_row(tmp_path, cluster):
    cfg = NpslamConfig(simulate=SimulateConfig(seed=3, **SMALL))
    log = tmp_path / "log"
    pipeline.simulate(cfg, log)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "measurements.parquet").write_bytes(b"not parquet")
    spec = load_spec(_spec(tmp_path, {"inputs": [{"log": str(log)}, {"log": str(broken), "name": "broken"}],
                                      "methods": ["ol", "oracle"]}))
    out = tmp_path / "sweep"
    res = run_sweep(spec, out, scheduler=cluster.scheduler_address)
    table = res.table.set_index(["input", "method"])
    assert table.loc[("log", "ol"), "status"] == "ok" and table.loc[("log", "oracle"), "status"] == "ok"
    assert table.loc[("broken", "ol"), "status"] == "failed"
    assert "measurements.parquet" in table.loc[("broken", "ol"), "error"]
    assert res.failed == 2 and len(list((out / "cells").iterdir())) == 2  # the failed cells leave no folder
    # the same log again: reused (--recompute: run again); a changed log file: its cells run again
    assert run_sweep(spec, out, scheduler=cluster.scheduler_address).reused == 2
    assert run_sweep(spec, out, scheduler=cluster.scheduler_address, recompute=True).computed == 4
    (log / "dataset.json").write_text((log / "dataset.json").read_text() + "\n")
    assert run_sweep(spec, out, scheduler=cluster.scheduler_address).reused == 0


def test_a_worker_killed_mid_cell_loses_no_cell(tmp_path):
    """SIGKILL the worker process writing a cell (its pid is in the cell's temporary folder name): Dask runs the
    task again on a worker that lives, every cell ends complete, and no temporary folder stays behind."""
    from distributed import LocalCluster

    spec = load_spec(_spec(tmp_path, {"inputs": [{"simulate": {"preset": "paper", "seeds": [0, 1, 2]}}],
                                      "methods": ["np-graph"]}))
    out = tmp_path / "sweep"
    killed: list[tuple[str, bool]] = []
    stop = threading.Event()

    def killer() -> None:
        cells = out / "cells"
        while not stop.is_set() and not killed:
            for p in cells.glob(".*.partial-*") if cells.is_dir() else []:
                pid = int(p.name.split(".partial-")[1].split("-")[0])
                if pid != os.getpid():
                    os.kill(pid, signal.SIGKILL)
                    time.sleep(0.2)
                    killed.append((p.name, p.exists()))  # still there: the worker died in the middle of the cell
                    return
            time.sleep(0.005)

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=50) as c:
        t = threading.Thread(target=killer, daemon=True)
        t.start()
        try:
            res = run_sweep(spec, out, scheduler=c.scheduler_address)
        finally:
            stop.set()
            t.join()
    assert killed and killed[0][1], "the worker was not killed in the middle of a cell"
    assert res.failed == 0 and set(res.table["status"]) == {"ok"} and len(res.table) == 3
    for row in res.table.itertuples():
        assert read_cell(out / row.folder, row.cell) is not None
        assert (out / row.folder / "optimize" / "poses.parquet").exists()
    assert not list((out / "cells").glob(".*")) or all(p.name.endswith(".lock") for p in (out / "cells").glob(".*"))


def test_spec_errors_are_one_line(tmp_path):
    cases = [
        ({"methods": ["ol"]}, "inputs: Field required"),
        ({"inputs": [{"simulate": {"preset": "paper"}}], "methods": ["foo"]}, "methods.0"),
        ({"inputs": [{"simulate": {}, "log": "x"}]}, "exactly one of simulate, ingest or log"),
        ({"inputs": [{"ingest": {"intrinsics": "tum-fr3"}}]}, "inputs.0.ingest.dataset: Field required"),
        ({"inputs": [{"simulate": {}}], "grid": {"tau": [0.5]}}, "expected section.key"),
        ({"inputs": [{"simulate": {}}], "grid": {"optimize.tau": []}}, "at least one value"),
    ]
    for n, (data, msg) in enumerate(cases):
        with pytest.raises(ConfigError, match=msg):
            load_spec(_spec(tmp_path, data, f"s{n}.yaml"))
    with pytest.raises(ConfigError, match="optimize.taux: unknown setting"):
        plan(load_spec(_spec(tmp_path, {"inputs": [{"simulate": {}}], "grid": {"optimize.taux": [1]}}, "t.yaml")), tmp_path)
    with pytest.raises(ConfigError, match="are the same run"):
        plan(load_spec(_spec(tmp_path, {"inputs": [{"simulate": {}}, {"simulate": {}}]}, "v.yaml")), tmp_path)
    with pytest.raises(ConfigError, match="simulate.n_poses"):
        plan(load_spec(_spec(tmp_path, {"inputs": [{"simulate": {"n_poses": 1}}]}, "u.yaml")), tmp_path)
    bad = tmp_path / "bad.yaml"
    bad.write_text("inputs: [\n")
    r = subprocess.run([*npslam_command(), "sweep", str(bad), "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "not valid YAML" in r.stderr
    assert not (tmp_path / "o").exists()
    good = _spec(tmp_path, {"inputs": [{"simulate": {}}], "methods": ["ol"]}, "good.yaml")
    r = subprocess.run([*npslam_command(), "sweep", str(good), "--out", str(tmp_path / "o"), "--workers", "2",
                        "--scheduler", "tcp://127.0.0.1:1"], capture_output=True, text=True)
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "--workers sets up a LocalCluster" in r.stderr


def test_cli_sweep_on_its_own_local_cluster(tmp_path):
    """The command as a user runs it: a LocalCluster of 2 worker processes, the dashboard link, the tables."""
    spec = _spec(tmp_path, {"inputs": [{"simulate": {"preset": "paper", "seeds": "0-1", **SMALL}}], "methods": ["ol"],
                            "grid": {"optimize.tau": [0.5, 0.7]}, "heatmap": {"x": "optimize.tau", "y": "seed"}})
    r = subprocess.run([*npslam_command(), "sweep", str(spec), "--out", str(tmp_path / "o"), "--workers", "2"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "Dask dashboard: http" in r.stderr
    # ol reads none of the grid's keys (sweep.METHOD_SETTINGS): its two tau points per seed are one cell
    assert "4 cells (2 distinct): 2 computed, 0 reused, 0 failed" in r.stdout
    assert len(pd.read_parquet(tmp_path / "o" / "cells.parquet")) == 4
    r = subprocess.run([*npslam_command(), "sweep", str(spec), "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 0 and "4 cells (2 distinct): 0 computed, 4 reused" in r.stdout and "dashboard" not in r.stderr


def test_example_specs_plan(monkeypatch):
    """Every spec in examples/ (the Makefile's reproductions among them) loads and plans, paths from the repo."""
    root = Path(__file__).resolve().parent.parent
    monkeypatch.chdir(root)
    specs = sorted((root / "examples").glob("*.yaml"))
    assert {"reproduce-sim.yaml", "reproduce-paper.yaml"} <= {p.name for p in specs}
    sizes = {p.name: len(plan(load_spec(p), root / "runs" / "plan-only")) for p in specs}
    assert sizes["reproduce-sim.yaml"] == 4 * 10 * 6 and sizes["reproduce-paper.yaml"] == 10 * 6
    assert sizes["mismatch.yaml"] == (4 * 10 + 5) * 11 * 3 and sizes["mismatch-quick.yaml"] == (4 * 2 + 1) * 11 * 3
    assert not (root / "runs" / "plan-only").exists()  # planning writes nothing


def test_plan_layers_and_keys(tmp_path):
    """spec config < --config/--set < grid; a preset's own defaults fill what no layer sets; the cell key
    follows the settings a cell reads, and not the name it is shown under."""
    spec = load_spec(_spec(tmp_path, {"inputs": [{"simulate": {"preset": "aliasing", "seeds": [0]}}], "methods": ["ol"],
                                      "config": {"optimize": {"tau": 0.3, "max_iters": 4}},
                                      "grid": {"optimize.tau": [0.6], "simulate.meas_sigma": [0.1, 0.2]}}))
    cells = plan(spec, tmp_path / "o", {"optimize": {"tau": 0.4, "max_iters": 6}})
    assert [c.config["optimize"]["tau"] for c in cells] == [0.6, 0.6]
    assert {c.config["optimize"]["max_iters"] for c in cells} == {6}
    assert [c.log_job.settings["meas_sigma"] for c in cells] == [0.1, 0.2]
    assert {c.config["simulate"]["n_poses"] for c in cells} == {SimulateConfig.PRESET_DEFAULTS["aliasing"]["n_poses"]}
    assert cells[0].key != cells[1].key and cells[0].log_job.key != cells[1].log_job.key
    renamed = spec.model_copy(update={"inputs": [spec.inputs[0].model_copy(update={"name": "office"})]})
    again = plan(renamed, tmp_path / "o", {"optimize": {"tau": 0.4, "max_iters": 6}})
    assert [(c.key, c.folder) for c in again] == [(c.key, c.folder) for c in cells] and again[0].input == "office"


def test_ingest_inputs_run_detect_ingest_per_ingest_setting(tmp_path, cluster, shared_data):
    """An `ingest:` input (the TUM cabinet keyframes) is one detect-ingest task per distinct ingest setting of
    the grid, and its cells carry the recording's object error (its surveyed cuboid)."""
    cab = shared_data / "tum_fr3_cabinet_cubeslam"
    spec = load_spec(_spec(tmp_path, {
        "inputs": [{"ingest": {"dataset": str(cab), "intrinsics": "tum-fr3", "label": "cabinet", "odometry": "groundtruth",
                               "groundtruth": str(cab / "truth_cam_poses.txt"),
                               "groundtruth_objects": str(cab / "truth_objects_benchun123.txt")}, "name": "cabinet"}],
        "methods": ["np-graph", "oracle"], "grid": {"ingest.min_score": [0.0, 0.4]},
        "config": {"optimize": {"soft_counts": False}}}))
    res = run_sweep(spec, tmp_path / "sweep", scheduler=cluster.scheduler_address)
    t = res.table
    assert res.failed == 0 and set(t["status"]) == {"ok"} and len(t) == 4
    assert len(list((tmp_path / "sweep" / "logs").iterdir())) == 2
    dets = t.groupby("ingest.min_score")["n_detections"].agg(["min", "max"])
    assert dets.loc[0.4, "max"] < dets.loc[0.0, "min"]  # a stricter ingest keeps fewer measurements
    assert (t["n_objects"] == 1).all() and (t["matched"] == 1).all()


def test_input_settings_sit_between_the_spec_config_and_the_grid(tmp_path):
    spec = load_spec(_spec(tmp_path, {"inputs": [{"simulate": {"preset": "paper", "n_poses": 500}}], "methods": ["ol"],
                                      "config": {"simulate": {"n_poses": 300, "p_detect": 0.8}},
                                      "grid": {"simulate.preset": ["paper", "hard"]}}))
    cells = plan(spec, tmp_path / "o")
    assert [c.preset for c in cells] == ["paper", "hard"] and cells[0].key != cells[1].key
    assert {c.config["simulate"]["n_poses"] for c in cells} == {500}
    assert {c.config["simulate"]["p_detect"] for c in cells} == {0.8}


def test_fbf_init_reads_only_the_settings_its_sweep_key_holds(tmp_path, small_log):
    """The sweep shares one fbf-init among cells that agree on FBF_SETTINGS: every other optimize setting must
    leave fbf-init's tables unchanged."""
    from npslam_cli.config import OptimizeConfig
    from npslam_cli.io.artifacts import write_log
    from npslam_cli.sweep import FBF_SETTINGS

    write_log(small_log, tmp_path / "log")
    changed = {"method": "np-graph", "tau": 0.9, "min_measurements": 1, "dp_concentration": 3.0, "gate_chi2": 0.9,
               "max_iters": 2, "robust_kernel": "huber", "merge_gate": 0.99, "chunk_frames": 5}
    assert not set(changed) & set(FBF_SETTINGS) and set(changed) <= set(OptimizeConfig.model_fields)
    a = pipeline.fbf_init(NpslamConfig(), tmp_path / "log", tmp_path / "a")
    b = pipeline.fbf_init(NpslamConfig(optimize=OptimizeConfig(**changed)), tmp_path / "log", tmp_path / "b")
    for name in ("poses", "objects", "associations", "iterations"):
        pd.testing.assert_frame_equal(getattr(a, name), getattr(b, name))
