"""Reliability of `npslam report`: it never replaces a run or a log it reads, stops on stale runs and on
a --log that is not the runs' log, and refuses an existing output before drawing anything."""

from __future__ import annotations

import shutil

import pandas as pd
import pytest
from typer.testing import CliRunner

from npslam_cli.cli import app

runner = CliRunner()


@pytest.fixture
def opt(stages):
    """An ol result beside the copied sim and fbf."""
    r = runner.invoke(app, ["optimize", str(stages / "fbf"), str(stages / "opt"), "--method", "ol"])
    assert r.exit_code == 0, r.output
    return stages / "opt"


@pytest.mark.parametrize("target", ["opt", "fbf", "sim", "opt/report", "."])
def test_report_never_replaces_what_it_reads(stages, opt, cli_fails, target):
    """`report R --out R --force` (and the runs' log, a folder inside a run, one holding them): refused,
    every input intact."""
    out = stages / target
    cli_fails(["report", opt, stages / "fbf", "--out", out, "--force"], "input",
              inputs=[stages / "sim", stages / "fbf", opt])


def test_stale_run_stops(stages, opt, cli_fails):
    """The log edited after optimize: report names the run and the file and stops; --allow-stale warns."""
    m = pd.read_parquet(stages / "sim" / "measurements.parquet")
    m.assign(x=m["x"] * 1.01).to_parquet(stages / "sim" / "measurements.parquet")
    out = stages / "rep"
    cli_fails(["report", opt, "--out", out], "opt", "measurements.parquet", "changed since optimize", outputs=[out])
    r = runner.invoke(app, ["report", str(opt), "--out", str(out), "--allow-stale"])
    assert r.exit_code == 0, r.output
    assert any(ln.startswith("npslam: warning:") and "measurements.parquet" in ln for ln in r.stderr.splitlines())


def test_stale_fbf_inside_run_stops(stages, opt, cli_fails):
    """poses.parquet of the initialization edited after optimize: the optimize result is stale."""
    p = pd.read_parquet(stages / "fbf" / "poses.parquet")
    p.assign(x=p["x"] + 1.0).to_parquet(stages / "fbf" / "poses.parquet")
    cli_fails(["report", opt, "--out", stages / "rep"], "poses.parquet", "changed", outputs=[stages / "rep"])


def test_log_that_is_not_the_runs(stages, opt, cli_fails):
    """report --log with another log stops; a copy of the runs' log is accepted."""
    other = stages / "other"
    shutil.copytree(stages / "sim", other)
    m = pd.read_parquet(other / "measurements.parquet")
    m.iloc[:-5].to_parquet(other / "measurements.parquet")
    cli_fails(["report", opt, "--out", stages / "rep", "--log", other], "not the measurement log",
              outputs=[stages / "rep"], inputs=[other, opt])
    copy = stages / "copy"
    shutil.copytree(stages / "sim", copy)
    r = runner.invoke(app, ["report", str(opt), "--out", str(stages / "rep"), "--log", str(copy)])
    assert r.exit_code == 0, r.output


def test_report_with_zero_measurements(stages, opt, cli_fails):
    """A log emptied after the run (and --allow-stale): one line about the empty log, not a numpy traceback."""
    m = pd.read_parquet(stages / "sim" / "measurements.parquet")
    m.iloc[0:0].to_parquet(stages / "sim" / "measurements.parquet")
    r = runner.invoke(app, ["report", str(opt), "--out", str(stages / "rep"), "--allow-stale"])
    assert r.exit_code == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("npslam: warning:")  # the stale input, then the error
    assert lines[1].startswith("npslam: error:") and "no measurements" in lines[1]
    assert not (stages / "rep").exists()


def test_output_exists_checked_before_the_work(stages, opt, monkeypatch):
    """An existing report folder is refused before the runs are read or any figure is drawn."""
    import npslam_cli.reporting.pages as rep

    (stages / "rep").mkdir()
    called = []
    monkeypatch.setattr(rep, "collect_runs", lambda *a, **k: called.append(a))
    monkeypatch.setattr(rep, "build_report", lambda *a, **k: called.append(a))
    r = runner.invoke(app, ["report", str(opt), "--out", str(stages / "rep")])
    assert r.exit_code == 1 and "already exists" in r.stderr and not called


def test_unknown_manifest_stage(stages, opt, cli_fails):
    """A run whose manifest names an unknown stage is refused."""
    import json

    path = opt / "manifest.json"
    meta = json.loads(path.read_text())
    meta["stage"] = "optimise"
    path.write_text(json.dumps(meta))
    cli_fails(["report", opt, "--out", stages / "rep"], "'optimise' is not one of", outputs=[stages / "rep"])
