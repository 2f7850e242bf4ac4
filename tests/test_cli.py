"""CLI smoke tests: every command, the error boundary, no partial output, --force."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from typer.testing import CliRunner

from npslam_cli import __version__
from npslam_cli.cli import app

runner = CliRunner()


def test_version():
    """--version prints the version."""
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and __version__ in r.stdout


@pytest.mark.parametrize("cmd", ["simulate", "fbf-init", "optimize", "report", "run", "sweep"])
def test_help_has_example(cmd):
    """Every command's help shows an example."""
    r = runner.invoke(app, [cmd, "--help"])
    assert r.exit_code == 0 and "Example" in r.stdout


def test_stages_chain(tmp_path):
    """simulate -> fbf-init -> optimize, each writing its artifacts, manifest and config."""
    sim, fbf, opt = tmp_path / "sim", tmp_path / "fbf", tmp_path / "opt"
    assert runner.invoke(app, ["simulate", str(sim), "--seed", "2"]).exit_code == 0
    for f in ("measurements.parquet", "odometry.parquet", "dataset.json", "measurements.mcap", "manifest.json",
              "config.yaml", "ground_truth/poses.parquet", "ground_truth/objects.parquet"):
        assert (sim / f).exists(), f
    r = runner.invoke(app, ["fbf-init", str(sim), str(fbf)])
    assert r.exit_code == 0, r.output
    n = len(pd.read_parquet(sim / "measurements.parquet"))
    assert len(pd.read_parquet(fbf / "objects.parquet")) == n
    r = runner.invoke(app, ["optimize", str(fbf), str(opt), "--method", "np-graph"])
    assert r.exit_code == 0, r.output
    manifest = json.loads((opt / "manifest.json").read_text())
    assert manifest["stage"] == "optimize" and manifest["config"]["optimize"]["method"] == "np-graph"
    assert all(len(h) == 64 for h in manifest["inputs"].values())
    for f in ("poses.parquet", "objects.parquet", "associations.parquet", "iterations.parquet", "trajectory.tum", "map.mcap"):
        assert (opt / f).exists(), f
    # the written config reproduces the run
    r = runner.invoke(app, ["optimize", str(fbf), str(tmp_path / "opt2"), "--config", str(opt / "config.yaml")])
    assert r.exit_code == 0
    pd.testing.assert_frame_equal(pd.read_parquet(opt / "objects.parquet"), pd.read_parquet(tmp_path / "opt2" / "objects.parquet"))


def test_same_seed_same_artifacts(tmp_path):
    """simulate twice with one seed: byte-identical Parquet."""
    for d in ("a", "b"):
        assert runner.invoke(app, ["simulate", str(tmp_path / d), "--seed", "4"]).exit_code == 0
    for f in ("measurements.parquet", "odometry.parquet", "dataset.json"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()


def test_no_overwrite_without_force(tmp_path):
    """An existing output is kept unless --force."""
    out = tmp_path / "sim"
    assert runner.invoke(app, ["simulate", str(out)]).exit_code == 0
    r = runner.invoke(app, ["simulate", str(out), "--seed", "3"])
    assert r.exit_code == 1 and "use --force" in r.stderr
    assert runner.invoke(app, ["simulate", str(out), "--seed", "3", "--force"]).exit_code == 0


def test_bad_input_one_line_no_partial_output(tmp_path):
    """A broken log stops fbf-init with one line naming the file, exit 1, and no output folder."""
    sim = tmp_path / "sim"
    assert runner.invoke(app, ["simulate", str(sim)]).exit_code == 0
    m = pd.read_parquet(sim / "measurements.parquet").drop(columns=["label"])
    m.to_parquet(sim / "measurements.parquet")
    out = tmp_path / "fbf"
    r = runner.invoke(app, ["fbf-init", str(sim), str(out)])
    assert r.exit_code == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "measurements.parquet" in lines[0] and "label" in lines[0]
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".fbf")]


def test_missing_input(tmp_path):
    """A missing folder is one line and exit 1."""
    r = runner.invoke(app, ["fbf-init", str(tmp_path / "nope"), str(tmp_path / "out")])
    assert r.exit_code == 1 and "nope" in r.stderr


def test_run_default_simulation(tmp_path):
    """`run` with no log simulates the paper preset and prints the metrics table."""
    out = tmp_path / "run"
    r = runner.invoke(app, ["run", "--out", str(out), "--methods", "ol,np-graph"])
    assert r.exit_code == 0, r.output
    assert "np-graph" in r.stdout and "ATE" in r.stdout
    metrics = json.loads((out / "metrics.json").read_text())["methods"]
    assert metrics["np-graph"]["n_objects"] == 15
    manifest = json.loads((out / "optimize-np-graph" / "manifest.json").read_text())
    assert manifest["log"] == "../log"  # relative: true after the temporary folder's rename, and after a move
    moved = tmp_path / "moved"
    out.rename(moved)
    r = runner.invoke(app, ["report", str(moved), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output


def test_run_methods_are_checked(tmp_path, cli_fails):
    """--methods takes the method names once each; a wrong one is one line naming it, before any work."""
    out = tmp_path / "run"
    cli_fails(["run", "--out", out, "--methods", "ol,np_graph"], "run.methods", "'np_graph'", outputs=[out])
    cli_fails(["run", "--out", out, "--methods", "ol,ol"], "each method once", outputs=[out])


def test_progress_lines_without_a_terminal(tmp_path):
    """With stderr not a terminal (CI logs), long steps still report: plain `step: done/total` lines."""
    import os
    import subprocess
    import sys

    exe = [sys.executable, "-c", "from npslam_cli.cli import app; app()"]
    for args in (["simulate", str(tmp_path / "log"), "--set", "simulate.n_poses=200"],
                 ["fbf-init", str(tmp_path / "log"), str(tmp_path / "fbf")]):
        subprocess.run([*exe, *args], check=True, capture_output=True)
    env = {**os.environ, "NPSLAM_PROGRESS_SECONDS": "0"}  # a line at every report (default: every 5 s)
    out = subprocess.run([*exe, "optimize", str(tmp_path / "fbf"), str(tmp_path / "opt")], capture_output=True, text=True,
                         env=env)
    assert out.returncode == 0, out.stderr[-1000:]
    lines = [ln for ln in out.stderr.splitlines() if ln.startswith(("associate:", "refine:"))]
    assert lines and all(ln.split(": ")[1].count("/") == 1 for ln in lines)


def test_the_command_process_ends_with_its_code_and_output(stages):
    """The `npslam` entry point (`python -m npslam_cli.cli`) ends the process without the interpreter's teardown:
    the command's exit code, its table and error line in full through pipes, its files written; an optimize
    without viewer files loads neither the MCAP writers nor the report pages."""
    import subprocess
    import sys

    def npslam(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "npslam_cli.cli", *args], capture_output=True, text=True, timeout=300)

    out = stages / "opt"
    r = npslam("optimize", str(stages / "fbf"), str(out), "--method", "ol", "--no-viewer")
    assert r.returncode == 0, r.stderr[-1000:]
    assert "result" in r.stdout and r.stdout.rstrip().endswith("┘"), r.stdout  # the summary table, to its last line
    assert (out / "objects.parquet").is_file() and not (out / "map.mcap").exists()
    r = npslam("optimize", str(stages / "fbf"), str(out), "--method", "ol")
    assert r.returncode == 1 and r.stderr.strip().splitlines() == [
        f"npslam: error: {out}: output already exists (use --force to replace it)"], r.stderr
    probe = ("import sys; from npslam_cli.cli import app\n"
             "try: app(sys.argv[1:], standalone_mode=False)\n"
             "finally: print(sorted(m for m in ('mcap', 'npslam_cli.io.mcap', 'npslam_cli.reporting.pages') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", probe, "optimize", str(stages / "fbf"), str(out), "--method", "ol",
                        "--no-viewer", "--force"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().splitlines()[-1] == "[]", (r.stdout[-500:], r.stderr[-500:])
