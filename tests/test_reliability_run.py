"""Reliability of `npslam run`: SIGTERM / SIGHUP while it writes leave nothing behind, a SIGKILL's leftovers
go on the next run, and the run folder never replaces its log."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

RUN = ["--methods", "ol", "--set", "simulate.n_poses=100"]


def _start(tmp_path: Path, out: str = "run") -> subprocess.Popen:
    cmd = [sys.executable, "-m", "npslam_cli.cli", "run", "--out", out, *RUN]
    return subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "COLUMNS": "200"})


def _wait_writing(tmp_path: Path, proc: subprocess.Popen, name: str = "run") -> None:
    """Until the run has written its log into its temporary folder (it is then in fbf-init / optimize)."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if list(tmp_path.glob(f".{name}.partial-*/log/manifest.json")):
            return
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        time.sleep(0.02)
    raise AssertionError("the run never started writing")


def _leftovers(tmp_path: Path, name: str = "run") -> list[str]:
    return sorted(p.name for p in tmp_path.iterdir() if p.name == name or p.name.startswith(f".{name}."))


def _rerun(tmp_path: Path) -> None:
    """The same command again (in this process: the imports are paid for), completing."""
    from typer.testing import CliRunner

    from npslam_cli.cli import app

    r = CliRunner().invoke(app, ["run", "--out", str(tmp_path / "run"), *RUN])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["methods"]
    assert _leftovers(tmp_path) == ["run"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_signal_while_writing_leaves_nothing(tmp_path, sig):
    """SIGTERM or SIGHUP during `run`: exit 128 + signal, one line, no output and no `.run.*` left; then a
    rerun completes (SIGTERM case)."""
    proc = _start(tmp_path)
    _wait_writing(tmp_path, proc)
    proc.send_signal(sig)
    code = proc.wait(timeout=60)
    err = proc.stderr.read() if proc.stderr else ""
    assert code == 128 + sig, err
    assert err.strip().splitlines() == [f"npslam: interrupted: {signal.Signals(sig).name}: stopped (no partial output is left)"]
    assert _leftovers(tmp_path) == []
    if sig == signal.SIGTERM:
        _rerun(tmp_path)


def test_sigkill_leftovers_cleaned_by_the_next_run(tmp_path):
    """SIGKILL cannot be handled: its `.run.partial-*` stays until the next run of the same output removes it
    (its process is gone) and completes."""
    proc = _start(tmp_path)
    _wait_writing(tmp_path, proc)
    proc.kill()
    proc.wait(timeout=30)
    assert any(n.startswith(".run.partial-") for n in _leftovers(tmp_path))
    _rerun(tmp_path)


def test_run_never_replaces_its_log(stages, cli_fails):
    """`run LOG --out LOG --force`, or an output inside the log: refused, the log intact."""
    sim = stages / "sim"
    cli_fails(["run", sim, "--out", sim, "--force", "--methods", "ol"], "is also an input", inputs=[sim])
    cli_fails(["run", sim, "--out", sim / "run", "--methods", "ol"], "lies inside the input", inputs=[sim])


def test_run_output_exists_checked_first(stages, monkeypatch):
    """An existing run folder is refused before the simulation (or anything) runs."""
    from typer.testing import CliRunner

    import npslam_cli.sources.simulate as sim
    from npslam_cli.cli import app

    (stages / "run").mkdir()
    called = []
    monkeypatch.setattr(sim, "simulate", lambda cfg: called.append(cfg))
    r = CliRunner().invoke(app, ["run", "--out", str(stages / "run"), "--methods", "ol"])
    assert r.exit_code == 1 and "already exists" in r.stderr and not called
