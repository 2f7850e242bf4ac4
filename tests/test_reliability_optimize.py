"""Reliability of `npslam optimize`: stale or foreign inputs stop it, gtsam's failures become one line in
the log's terms, the output is checked before the work, and of two writers of one output exactly one wins."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from npslam_cli import pipeline
from npslam_cli.cli import app
from npslam_cli.config import NpslamConfig, OptimizeConfig
from npslam_cli.io.artifacts import read_log
from npslam_cli.stage import output_folder

runner = CliRunner()
WEAK_ODOMETRY = ["--set", "optimize.noise.odom_sigma_xy=1e8", "--set", "optimize.noise.odom_sigma_theta=1e8"]


def _edit_meas(sim, fn):
    m = pd.read_parquet(sim / "measurements.parquet")
    fn(m).to_parquet(sim / "measurements.parquet")


def test_stale_initialization_stops(stages, cli_fails):
    """measurements.parquet edited after fbf-init: optimize names the file and stops."""
    _edit_meas(stages / "sim", lambda m: m.assign(x=m["x"] + 0.5))
    out = stages / "opt"
    cli_fails(["optimize", stages / "fbf", out, "--method", "ol"], "fbf", "measurements.parquet",
              "changed since fbf-init", "--allow-stale", outputs=[out], inputs=[stages / "sim", stages / "fbf"])


def test_allow_stale_warns_and_runs(stages):
    """--allow-stale: one warning line naming the changed input, exit 0, a result."""
    _edit_meas(stages / "sim", lambda m: m.assign(x=m["x"] + 0.5))
    r = runner.invoke(app, ["optimize", str(stages / "fbf"), str(stages / "opt"), "--method", "ol", "--allow-stale"])
    assert r.exit_code == 0, r.output
    warn = [ln for ln in r.stderr.splitlines() if ln.startswith("npslam: warning:")]
    assert len(warn) == 1 and "measurements.parquet" in warn[0] and "--allow-stale" in warn[0]
    assert (stages / "opt" / "manifest.json").exists()


def test_removed_input_is_stale(stages, cli_fails):
    """A ground-truth file removed from the log after fbf-init counts as a change."""
    (stages / "sim" / "ground_truth" / "objects.parquet").unlink()
    cli_fails(["optimize", stages / "fbf", stages / "opt", "--method", "ol"], "objects.parquet", "was removed",
              outputs=[stages / "opt"])


def test_log_that_is_not_the_initializations(stages, cli_fails):
    """--log with another log stops; a byte-identical copy of the log is the same log."""
    other = stages / "other"
    shutil.copytree(stages / "sim", other)
    _edit_meas(other, lambda m: m.assign(y=m["y"] + 0.1))
    cli_fails(["optimize", stages / "fbf", stages / "opt", "--log", other], "not the measurement log",
              "measurements.parquet", outputs=[stages / "opt"], inputs=[other, stages / "fbf"])
    copy = stages / "copy"
    shutil.copytree(stages / "sim", copy)
    r = runner.invoke(app, ["optimize", str(stages / "fbf"), str(stages / "opt"), "--log", str(copy), "--method", "ol"])
    assert r.exit_code == 0, r.output


def test_unknown_manifest_stage_refused(stages, cli_fails):
    """A manifest whose stage npslam never writes is refused, naming the stage."""
    path = stages / "fbf" / "manifest.json"
    meta = json.loads(path.read_text())
    meta["stage"] = "hand-made"
    path.write_text(json.dumps(meta))
    cli_fails(["optimize", stages / "fbf", stages / "opt"], "manifest.json", "'hand-made' is not one of",
              outputs=[stages / "opt"])


def test_init_that_is_not_a_folder(stages, cli_fails):
    """A missing initialization folder: one line naming it."""
    cli_fails(["optimize", stages / "nope", stages / "opt"], "nope", "not a folder", outputs=[stages / "opt"])


def test_output_exists_checked_before_the_work(stages, monkeypatch):
    """np-graph is not run when the output exists (it was, for 8.7 s, before the refusal)."""
    (stages / "opt").mkdir()
    called = []
    monkeypatch.setattr(pipeline, "solve_or_explain", lambda *a, **k: called.append(a))
    r = runner.invoke(app, ["optimize", str(stages / "fbf"), str(stages / "opt"), "--method", "np-graph"])
    assert r.exit_code == 1 and "already exists" in r.stderr and not called


def test_output_that_is_the_log(stages, cli_fails):
    """optimize F S --force, with S the log F was made from: refused, the log intact."""
    cli_fails(["optimize", stages / "fbf", stages / "sim", "--force"], "is also an input", inputs=[stages / "sim"])


def _offset_frames(sim, by: int) -> None:
    """Renumber the log's frames (frame f -> f + by) so pose rows and frame numbers differ."""
    for name in ("measurements.parquet", "odometry.parquet", "ground_truth/poses.parquet"):
        df = pd.read_parquet(sim / name)
        df["frame"] += by
        df.to_parquet(sim / name)


@pytest.mark.parametrize("method", ["oracle", "np-graph"])
def test_unconstrained_pose_named_in_log_frames(stages, cli_fails, method):
    """Odometry so weak that gtsam could not determine a pose (sigma 1e8) is refused where it is set, in one line
    naming the setting and its bound (issue 22: sigmas are bounded where they are read), not C++ text; where a
    pose is indeterminate all the same, np-graph holds it with a weak prior and goes on (tests/test_held.py)."""
    sim = stages / "sim"
    _offset_frames(sim, 1000)
    fbf = stages / "fbf2"
    assert runner.invoke(app, ["fbf-init", str(sim), str(fbf)]).exit_code == 0
    line = cli_fails(["optimize", fbf, stages / "opt", "--method", method, *WEAK_ODOMETRY],
                     "optimize.noise.odom_sigma_xy", "less than or equal to 1000", outputs=[stages / "opt"])
    assert "Thrown when" not in line and "8646911" not in line


def test_unconstrained_object_named(stages, cli_fails):
    """A covariance PD but conditioned 1e12 leaves an object undetermined: the line names the ground-truth
    object (oracle) and the measurement whose covariance is near-singular."""
    sim = stages / "sim"
    _edit_meas(sim, lambda m: m.assign(cov=[np.diag([1e-9, 1e3, 1.0]).ravel().tolist()] * len(m)))
    fbf = stages / "fbf2"
    assert runner.invoke(app, ["fbf-init", str(sim), str(fbf)]).exit_code == 0
    cli_fails(["optimize", fbf, stages / "opt", "--method", "oracle"], "does not determine ground-truth object",
              "near-singular covariance", "det ", outputs=[stages / "opt"])


def test_other_runtime_errors_keep_their_traceback(stage_dirs):
    """Only gtsam's indeterminate-system text is translated; any other RuntimeError is a bug to see."""
    from npslam_cli.errors import SolverError

    log = read_log(stage_dirs / "sim")
    assert pipeline.explain_solver_error(RuntimeError("something else"), log, OptimizeConfig()) is None
    err = pipeline.explain_solver_error(
        RuntimeError("\nIndeterminate linear system detected while working near variable\n"
                     "8646911284551352324 (Symbol: x4).\n\nThrown when ..."), log, OptimizeConfig(method="ol"))
    assert isinstance(err, SolverError) and "pose x4 (log frame 4)" in str(err)


def test_second_writer_is_told_in_process(stages):
    """While a process holds an output (its lock), another writer of it fails at once, saying so."""
    out = stages / "opt"
    with output_folder(out):
        r = runner.invoke(app, ["optimize", str(stages / "fbf"), str(out), "--method", "ol"])
        assert r.exit_code == 1 and "another npslam process is writing" in r.stderr
    assert out.is_dir() and not (stages / ".opt.lock").exists()


def test_two_writers_in_the_work_at_once(stages, monkeypatch):
    """Two writers of one output whose work overlaps for certain (each waits inside the method until the
    other is there too, or has given up): exactly one result, the other writer told why."""
    import threading
    import time

    import npslam_cli.core.optimize as opt
    from npslam_cli.errors import NpslamError

    real = opt.METHODS["oracle"]
    inside, gate = [], threading.Event()

    def slow(*a, **k):
        inside.append(1)
        gate.wait(10)
        return real(*a, **k)

    monkeypatch.setitem(opt.METHODS, "oracle", slow)
    cfg = NpslamConfig.model_validate({"optimize": {"method": "oracle"}})
    outcome: list[object] = []

    def write() -> None:
        try:
            pipeline.optimize_run(cfg, stages / "fbf", stages / "opt")
            outcome.append("ok")
        except NpslamError as exc:
            outcome.append(exc)

    threads = [threading.Thread(target=write) for _ in range(2)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 10
    while len(inside) < 2 and not outcome and time.monotonic() < deadline:
        time.sleep(0.01)
    gate.set()
    for t in threads:
        t.join(30)
    assert outcome.count("ok") == 1 and len(outcome) == 2, outcome
    loser = str(next(o for o in outcome if o != "ok"))
    assert "another npslam process is writing" in loser or "already exists" in loser
    assert json.loads((stages / "opt" / "manifest.json").read_text())["stage"] == "optimize"
    assert not [p.name for p in stages.iterdir() if p.name.startswith(".opt")]


def test_two_writers_exactly_one_wins(stages):
    """Two `npslam optimize F O --method oracle` at once: one exits 0, the other exits 1 saying the output
    is being written or exists; O is one complete result, nothing else is left."""
    cmd = [sys.executable, "-m", "npslam_cli.cli", "optimize", str(stages / "fbf"), str(stages / "opt"),
           "--method", "oracle"]
    env = {**os.environ, "COLUMNS": "200"}
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    res = [(p.wait(timeout=120), p.stderr.read() if p.stderr else "") for p in procs]
    codes = sorted(c for c, _ in res)
    assert codes == [0, 1], res
    loser = next(e for c, e in res if c == 1)
    assert "another npslam process is writing" in loser or "already exists" in loser
    assert json.loads((stages / "opt" / "manifest.json").read_text())["stage"] == "optimize"
    assert not [p.name for p in stages.iterdir() if p.name.startswith(".opt")]


def test_pipeline_refuses_before_reading(stages):
    """The library call refuses an existing output before touching the (here: missing) inputs."""
    from npslam_cli.errors import OutputExistsError

    (stages / "opt").mkdir()
    with pytest.raises(OutputExistsError):
        pipeline.optimize_run(NpslamConfig(), stages / "fbf", stages / "opt", log_dir=stages / "missing")
