"""The files evo reads and the JSON others parse: ground_truth/trajectory.tum beside the log's poses,
evo_ape on it against a run's trajectory.tum agreeing with the report's ATE, and metrics.json strict JSON."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from npslam_cli.cli import app
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import read_tum, validate_table

EVO_APE = Path(sys.executable).parent / "evo_ape"


def _strict(text: str) -> object:
    def no_constant(name: str) -> object:
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=no_constant)


@pytest.fixture(scope="module")
def oracle_run(tmp_path_factory) -> Path:
    """simulate (150 poses) -> fbf-init -> optimize --method oracle -> report, through the CLI."""
    root = tmp_path_factory.mktemp("evo")
    cfg = root / "c.yaml"
    cfg.write_text("simulate:\n  n_poses: 150\n")
    runner = CliRunner()
    for args in (["simulate", str(root / "sim"), "-c", str(cfg)], ["fbf-init", str(root / "sim"), str(root / "fbf")],
                 ["optimize", str(root / "fbf"), str(root / "or"), "--method", "oracle"],
                 ["report", str(root / "or"), "--out", str(root / "rep")]):
        r = runner.invoke(app, args)
        assert r.exit_code == 0, (args, r.output)
    return root


def test_log_has_ground_truth_tum(oracle_run):
    """ground_truth/trajectory.tum holds the same poses as ground_truth/poses.parquet, and the manifest lists it."""
    gt = pd.read_parquet(oracle_run / "sim" / "ground_truth" / "poses.parquet")
    tum = read_tum(oracle_run / "sim" / "ground_truth" / "trajectory.tum")
    cols = ["stamp", "x", "y", "z", "qx", "qy", "qz", "qw"]
    np.testing.assert_allclose(tum[cols].to_numpy(), gt[cols].to_numpy(), atol=1e-8)
    manifest = json.loads((oracle_run / "sim" / "manifest.json").read_text())
    assert "ground_truth/trajectory.tum" in manifest["outputs"]


@pytest.mark.skipif(not EVO_APE.exists(), reason="evo_ape is not installed beside this Python")
def test_evo_ape_matches_report_ate(oracle_run, tmp_path):
    """`evo_ape tum LOG/ground_truth/trajectory.tum RUN/trajectory.tum -a` gives the report's ATE RMSE."""
    zipped = tmp_path / "ape.zip"
    env = {**os.environ, "HOME": str(tmp_path)}  # evo keeps its settings under ~/.evo
    subprocess.run([str(EVO_APE), "tum", str(oracle_run / "sim" / "ground_truth" / "trajectory.tum"),
                    str(oracle_run / "or" / "trajectory.tum"), "-a", "--save_results", str(zipped), "--no_warnings"],
                   check=True, capture_output=True, env=env, timeout=120)
    with zipfile.ZipFile(zipped) as z:
        rmse = json.loads(z.read("stats.json"))["rmse"]
    metrics = _strict((oracle_run / "rep" / "metrics.json").read_text())
    assert isinstance(metrics, dict)
    assert rmse == pytest.approx(metrics["methods"]["oracle"]["ate_rmse"], rel=1e-6)


def test_metrics_json_is_strict_json(oracle_run):
    """metrics.json parses without NaN/Infinity (a metric with nothing to average is null), and says the RPE step."""
    text = (oracle_run / "rep" / "metrics.json").read_text()
    saved = _strict(text)
    assert isinstance(saved, dict)
    assert saved["rpe"] == {"delta": 10, "unit": "frames"}
    oracle = saved["methods"]["oracle"]
    assert oracle["rpe_delta"] == 10 and oracle["rpe_unit"] == "frames" and "rpe_rmse" in oracle


def test_objects_class_columns_checked(oracle_run):
    """The p_<class> columns of objects.parquet are schema columns: numbers in [0, 1]."""
    objs = pd.read_parquet(oracle_run / "or" / "objects.parquet")
    p_cols = [c for c in objs.columns if c.startswith("p_") and c != "p_false"]
    assert p_cols
    validate_table(objs.copy(), "objects", "objects.parquet")
    bad = objs.copy()
    bad.loc[0, p_cols[0]] = 1.5
    with pytest.raises(InputError, match=f"column {p_cols[0]}: 1.5 is above 1"):
        validate_table(bad, "objects", "objects.parquet")
    worse = objs.copy().astype({p_cols[0]: object})
    worse.loc[0, p_cols[0]] = "high"
    with pytest.raises(InputError, match=f"column {p_cols[0]}: expected numbers"):
        validate_table(worse, "objects", "objects.parquet")
