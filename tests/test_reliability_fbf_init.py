"""Reliability of `npslam fbf-init` (and of reading a measurement log, which every later stage does):
a log that would give a wrong map, a traceback or C++ text is refused with one line; an output never
replaces its own input; nothing is left behind."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from npslam_cli.cli import app
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import read_log, read_tum

runner = CliRunner()


def _edit(folder: Path, table: str, fn) -> None:
    path = folder / table
    df = fn(pd.read_parquet(path))
    df.to_parquet(path)


def _const_stamps(o):
    return o.assign(stamp=1.0)


def _backwards_stamps(o):
    return o.assign(stamp=o["stamp"].to_numpy()[::-1].copy())


def _quat_times(k):
    def f(o):
        o[["qx", "qy", "qz", "qw"]] *= k
        return o
    return f


def _zero_quat(o):
    o.loc[5, ["qx", "qy", "qz", "qw"]] = 0.0
    return o


def _cov(c):
    return lambda m: m.assign(cov=[np.asarray(c, dtype=float).ravel().tolist()] * len(m))


def _set(row, col, value):
    def f(df):
        df.loc[row, col] = value
        return df
    return f


ODOM = "odometry.parquet"
MEAS = "measurements.parquet"
CASES = {
    "constant stamps": (ODOM, _const_stamps, ["odometry.parquet", "frame 1", "increase strictly"]),
    "backwards stamps": (ODOM, _backwards_stamps, ["odometry.parquet", "increase strictly"]),
    "quaternion norm 3": (ODOM, _quat_times(3.0), ["odometry.parquet", "norm is 3", "unit quaternion"]),
    "zero quaternion": (ODOM, _zero_quat, ["frame 5", "norm is 0"]),
    "zero covariance": (MEAS, _cov(np.zeros((3, 3))), ["measurements.parquet", "column cov", "eigenvalues 0, 0"]),
    "indefinite covariance": (MEAS, _cov(-np.eye(3)), ["column cov", "eigenvalues -1, -1"]),
    "asymmetric covariance": (MEAS, _cov([[0.01, 0.005, 0], [0, 0.01, 0], [0, 0, 0.01]]), ["not symmetric"]),
    "huge covariance": (MEAS, _cov(np.eye(3) * 1e9), ["column cov", "1e+06"]),
    "unknown gt_object": (MEAS, _set(3, "gt_object", 999), ["row 3", "gt_object 999", "ground_truth/objects.parquet"]),
    "x = 1e300": (MEAS, _set(3, "x", 1e300), ["row 3, column x", "bounded"]),
    "odometry x = -1e300": (ODOM, _set(2, "x", -1e300), ["column x", "bounded"]),
    "nan score": (MEAS, _set(2, "score", np.nan), ["row 2, column score", "not a finite number"]),
    "measurement at the sensor": (MEAS, lambda m: _set(4, "y", 0.0)(_set(4, "x", 0.0)(m)), ["row 4", "sensor's origin"]),
    "no odometry rows": (ODOM, lambda o: o.iloc[0:0], ["odometry.parquet", "no poses"]),
    "no measurements": (MEAS, lambda m: m.iloc[0:0], ["measurements.parquet", "no measurements"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_log_one_line(stages, cli_fails, case):
    """Each defect of the log: one line naming the file and the row or frame, exit 1, no output, log intact."""
    table, fn, needles = CASES[case]
    sim = stages / "sim"
    _edit(sim, table, fn)
    out = stages / "out"
    cli_fails(["fbf-init", sim, out], *needles, outputs=[out], inputs=[sim])


def test_zero_odometry_and_measurements_together(stages, cli_fails):
    """Both tables empty (a log of nothing): the poses are named first."""
    sim = stages / "sim"
    _edit(sim, ODOM, lambda o: o.iloc[0:0])
    _edit(sim, MEAS, lambda m: m.iloc[0:0])
    cli_fails(["fbf-init", sim, stages / "out"], "no poses", outputs=[stages / "out"], inputs=[sim])


def test_bad_ground_truth_poses(stages, cli_fails):
    """The ground-truth poses are held to the same rules (report aligns and scores against them)."""
    sim = stages / "sim"
    _edit(sim, "ground_truth/poses.parquet", _quat_times(2.0))
    cli_fails(["fbf-init", sim, stages / "out"], "ground_truth/poses.parquet", "norm is 2", outputs=[stages / "out"])


def test_duplicate_class_names(stages, cli_fails):
    """dataset.json listing a class twice: one line, not a schema traceback when the map is written."""
    sim = stages / "sim"
    ds = json.loads((sim / "dataset.json").read_text())
    ds["classes"].append(ds["classes"][0])
    (sim / "dataset.json").write_text(json.dumps(ds))
    cli_fails(["fbf-init", sim, stages / "out"], "dataset.json", "non-unique", outputs=[stages / "out"], inputs=[sim])


def test_binary_dataset_json(stages, cli_fails):
    """Binary bytes where dataset.json should be: one line."""
    sim = stages / "sim"
    (sim / "dataset.json").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    cli_fails(["fbf-init", sim, stages / "out"], "dataset.json", "not valid JSON", outputs=[stages / "out"])


def test_near_unit_quaternions_are_normalised(stages):
    """A quaternion within the tolerance (rounding) is normalised on read; the map's poses are unit."""
    sim = stages / "sim"
    _edit(sim, ODOM, _quat_times(1.004))
    log = read_log(sim)
    q = log.odometry[["qx", "qy", "qz", "qw"]].to_numpy()
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    r = runner.invoke(app, ["fbf-init", str(sim), str(stages / "out")])
    assert r.exit_code == 0, r.output
    poses = pd.read_parquet(stages / "out" / "poses.parquet")
    assert np.allclose(np.linalg.norm(poses[["qx", "qy", "qz", "qw"]].to_numpy(), axis=1), 1.0, atol=1e-9)


def test_tum_quaternion_off_unit_refused(tmp_path):
    """A TUM trajectory row with a quaternion of norm 3 is refused; one rounded to 4 decimals is not."""
    f = tmp_path / "t.txt"
    f.write_text("0 0 0 0 0 0 0 3\n1 0 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match="norm is 3"):
        read_tum(f)
    f.write_text("0 0 0 0 0.7071 0 0 0.7071\n")
    assert abs(np.linalg.norm(read_tum(f)[["qx", "qy", "qz", "qw"]].to_numpy()) - 1.0) < 1e-12


def test_garbage_mat(tmp_path, cli_fails):
    """A .mat of random bytes: one line naming it."""
    bad = tmp_path / "stata01162016obj.mat"
    bad.write_bytes(np.random.default_rng(0).integers(0, 256, 2000, dtype=np.uint8).tobytes())
    cli_fails(["fbf-init", bad, tmp_path / "out"], str(bad), outputs=[tmp_path / "out"], inputs=[bad])


@pytest.mark.parametrize("out_of", [lambda s: s, lambda s: s / "sub", lambda s: s.parent])
def test_output_never_replaces_its_input(stages, cli_fails, out_of):
    """`fbf-init S S --force`, an output inside the log, or one that contains it: refused, the log intact."""
    sim = stages / "sim"
    out = out_of(sim)
    line = cli_fails(["fbf-init", sim, out, "--force"], "input", inputs=[sim])
    assert "choose" in line
    assert (sim / "measurements.parquet").exists()


def test_output_through_a_symlink_is_still_the_input(stages, cli_fails):
    """A symlink to the log is the log."""
    link = stages / "link"
    link.symlink_to(stages / "sim")
    cli_fails(["fbf-init", stages / "sim", link, "--force"], "is also an input", inputs=[stages / "sim"])


def test_output_exists_checked_before_the_work(stages, monkeypatch):
    """An existing output is refused before the log is read."""
    import npslam_cli.pipeline as pl

    called = []
    monkeypatch.setattr(pl, "load_log", lambda d: called.append(d))
    r = runner.invoke(app, ["fbf-init", str(stages / "sim"), str(stages / "fbf")])
    assert r.exit_code == 1 and "already exists" in r.stderr and not called


def test_force_onto_a_plain_file_leaves_nothing(stages):
    """--force onto a file replaces it by the folder and leaves no `.NAME.old-*` behind."""
    target = stages / "out"
    target.write_text("not a folder")
    r = runner.invoke(app, ["fbf-init", str(stages / "sim"), str(target), "--force"])
    assert r.exit_code == 0, r.output
    assert (target / "poses.parquet").exists()
    assert not [p.name for p in stages.iterdir() if p.name.startswith(".out.")]


def test_stale_temporaries_of_dead_writers_are_removed(stages):
    """A killed writer's `.NAME.partial-PID-*` / `.NAME.old-PID-*` go on the next run of that output; a
    live process's, and other outputs', stay."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = [stages / f".out.partial-{dead.pid}-0123abcd", stages / f".out.old-{dead.pid}-89abcdef"]
    stale[0].mkdir()
    (stale[0] / "poses.parquet").write_text("half")
    stale[1].write_text("old")
    live = stages / f".out.partial-{os.getppid()}-0123abcd"
    live.mkdir()
    other = stages / f".other.partial-{dead.pid}-0123abcd"
    other.mkdir()
    r = runner.invoke(app, ["fbf-init", str(stages / "sim"), str(stages / "out")])
    assert r.exit_code == 0, r.output
    assert not any(p.exists() for p in stale)
    assert live.exists() and other.exists()
    assert not (stages / ".out.lock").exists()
