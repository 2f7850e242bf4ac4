"""Issue 22, the third reliability pass: no lost input through export, full and read-only disks as one line,
bounded noise and simulation settings, no silent shrinking of an evaluation, an API that checks as the CLI
does, sweeps that resume, refuse a folder inside an input or in use, and never reuse a broken cell, and
workers that die with their parent. One test (or more) per case of the issue, numbered as there."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

import npslam_cli as npslam
from npslam_cli import pipeline
from npslam_cli.cli import app
from npslam_cli.config import NpslamConfig
from npslam_cli.errors import ConfigError, InputError, NpslamError, OutputBusyError, OutputError
from npslam_cli.io.artifacts import read_log, read_map

runner = CliRunner()


@pytest.fixture(scope="module")
def np_dirs(stage_dirs, tmp_path_factory) -> Path:
    """sim, fbf and `np` (an nn optimize of fbf) side by side, made once; copy before changing."""
    root = tmp_path_factory.mktemp("np")
    for name in ("sim", "fbf"):
        shutil.copytree(stage_dirs / name, root / name)
    cfg = NpslamConfig.model_validate({"optimize": {"method": "nn"}})
    pipeline.optimize_run(cfg, root / "fbf", root / "np")
    return root


@pytest.fixture
def runs(np_dirs, tmp_path) -> Path:
    for name in ("sim", "fbf", "np"):
        shutil.copytree(np_dirs / name, tmp_path / name)
    return tmp_path


def _digests(folder: Path) -> dict[str, bytes]:
    return {str(p): p.read_bytes() for p in sorted(Path(folder).rglob("*")) if p.is_file()}


# --- 1. export never replaces what any manifest lists as an input ------------------------------------------

@pytest.mark.parametrize("target", ["sim/measurements.parquet", "fbf/objects.parquet", "sim/ground_truth/poses.parquet",
                                    "sim/notes.csv"])
def test_1_export_refuses_the_upstream_inputs_even_with_force(runs, cli_fails, target):
    """The log the map was made from and the fbf-init it started from are inputs of the run: never replaced."""
    cli_fails(["export", runs / "np", "--out", runs / target, "--format", "csv", "--force"], "input",
              inputs=[runs / "sim", runs / "fbf", runs / "np"])


def test_1_export_refuses_another_runs_files_even_with_force(runs, cli_fails):
    """Exporting the fbf map over a file of the optimize run (not an input of fbf) is refused too: an artifact's
    files are never replaced (a hypothesis draw found `export fbf --out np/manifest.json --force` replacing it)."""
    cli_fails(["export", runs / "fbf", "--out", runs / "np" / "manifest.json", "--format", "mcap", "--force"],
              "artifact", inputs=[runs / "sim", runs / "fbf", runs / "np"])


# --- 2, 3. read-only and full file systems: one line, nothing left, an earlier output kept ----------------

def _raise_on_lock(monkeypatch, code: int) -> None:
    real = os.open

    def fake(path, flags, *args, **kwargs):
        if str(path).endswith(".lock"):
            raise OSError(code, os.strerror(code), str(path))
        return real(path, flags, *args, **kwargs)

    monkeypatch.setattr(os, "open", fake)


def test_2_a_read_only_output_is_one_line(runs, cli_fails, monkeypatch):
    """EROFS at the lock file (where a read-only mount fails first): simulate, optimize and report say so."""
    _raise_on_lock(monkeypatch, errno.EROFS)
    cli_fails(["simulate", runs / "ro-sim", "--set", "simulate.n_poses=50"], "Read-only file system",
              outputs=[runs / "ro-sim"])
    cli_fails(["optimize", runs / "fbf", runs / "ro-np", "--method", "ol"], "Read-only file system", outputs=[runs / "ro-np"])
    cli_fails(["report", runs / "np", "--out", runs / "ro-rep"], "Read-only file system", outputs=[runs / "ro-rep"])


@pytest.mark.parametrize("message", [None, "[Errno 28] Error writing bytes to file. Detail: [errno 28] No space left on device"])
def test_3_a_full_disk_is_one_line_and_keeps_the_earlier_output(runs, cli_fails, monkeypatch, message):
    """ENOSPC while a stage writes (Python's OSError, or pyarrow's with the errno only in its text): one line,
    no partial output, and the output --force would have replaced is still there."""
    from npslam_cli.io import artifacts

    before = _digests(runs / "np")

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)) if message is None else OSError(message)

    monkeypatch.setattr(artifacts.pq, "write_table", full)
    cli_fails(["optimize", runs / "fbf", runs / "np", "--method", "ol", "--force"], "No space left on device",
              inputs=[runs / "sim", runs / "fbf"])
    assert _digests(runs / "np") == before
    cli_fails(["simulate", runs / "full-sim", "--set", "simulate.n_poses=50"], "No space left on device",
              outputs=[runs / "full-sim"])


def test_3_export_on_a_full_disk_is_one_line(runs, cli_fails, monkeypatch):
    from npslam_cli import export

    def full(m, path):
        Path(path).write_text("half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setitem(export.WRITERS, "csv", full)
    cli_fails(["export", runs / "np", "--out", runs / "objects.csv"], "No space left on device", outputs=[runs / "objects.csv"])


def _mount_tmpfs(path: Path, options: str) -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    path.mkdir(parents=True, exist_ok=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True).returncode == 0


@pytest.fixture
def tmpfs(tmp_path):
    """mount(options) -> a small tmpfs under tmp_path (skips where this process cannot mount: not root, a sandbox)."""
    mounted: list[Path] = []

    def mount(options: str) -> Path:
        path = tmp_path / f"mnt{len(mounted)}"
        if not _mount_tmpfs(path, options):
            pytest.skip("cannot mount a tmpfs here (needs root and mount)")
        mounted.append(path)
        return path

    yield mount
    for p in mounted:
        subprocess.run(["umount", "-l", str(p)], capture_output=True)


def test_2_3_real_read_only_and_full_file_systems(runs, cli_fails, tmpfs):
    """A read-only tmpfs and a 200 KB one: simulate, optimize, export and report exit 1 with one line."""
    ro = tmpfs("ro,size=200k")
    for args in (["simulate", ro / "sim", "--set", "simulate.n_poses=50"], ["optimize", runs / "fbf", ro / "np", "--method", "ol"],
                 ["export", runs / "np", "--out", ro / "objects.csv"], ["report", runs / "np", "--out", ro / "rep"]):
        cli_fails(args, "Read-only file system")
    full = tmpfs("size=200k")
    cli_fails(["simulate", full / "sim"], "No space left on device", outputs=[full / "sim"])
    (full / "ballast").write_bytes(b"\0" * (200 * 1024 - 16384))  # 16 KB left: less than a map
    cli_fails(["optimize", runs / "fbf", full / "np", "--method", "ol"], "No space left on device", outputs=[full / "np"])
    with contextlib.suppress(OSError), open(full / "ballast", "ab", buffering=0) as f:  # and then nothing left
        while True:
            f.write(b"\0" * 4096)
    cli_fails(["export", runs / "np", "--out", full / "objects.json"], "No space left on device", outputs=[full / "objects.json"])


# --- 4. noise sigmas bounded where they are read -------------------------------------------------------------

@pytest.mark.parametrize("setting", ["optimize.noise.odom_sigma_xy=1e300", "optimize.noise.meas_sigma=1e-300",
                                     "optimize.noise.odom_sigma_theta=.inf"])
def test_4_extreme_config_sigmas_are_refused_naming_the_setting(runs, cli_fails, setting):
    name = setting.split("=")[0]
    cli_fails(["optimize", runs / "fbf", runs / "out", "--set", setting], name, outputs=[runs / "out"])


@pytest.mark.parametrize("value", ["1e300", "1e-300", "Infinity", "NaN", "1e999"])
def test_4_extreme_dataset_sigmas_are_refused_naming_the_file(runs, cli_fails, value):
    path = runs / "sim" / "dataset.json"
    text = json.dumps(json.loads(path.read_text()), indent=2)
    path.write_text(text.replace(f'"odom_sigma_xy": {json.loads(path.read_text())["noise"]["odom_sigma_xy"]}',
                                 f'"odom_sigma_xy": {value}'))
    assert value in path.read_text()
    cli_fails(["fbf-init", runs / "sim", runs / "out"], "dataset.json", "odom_sigma_xy", outputs=[runs / "out"])


# --- 5. simulation settings that would run for minutes or overflow ---------------------------------------------

@pytest.mark.parametrize("setting, needle", [("simulate.step=100000", "simulate.step"), ("simulate.area=1e300", "simulate.area")])
def test_5_runaway_simulation_settings_are_refused_at_once(tmp_path, cli_fails, setting, needle):
    t0 = time.perf_counter()
    cli_fails(["simulate", tmp_path / "h", "--set", setting], needle, outputs=[tmp_path / "h"])
    assert time.perf_counter() - t0 < 10


# --- 6. a dump does not defeat a preset ----------------------------------------------------------------------

def test_6_a_dumped_config_keeps_the_preset_given_with_it(tmp_path):
    from npslam_cli.cli import _config
    from npslam_cli.config import SimulateConfig

    dump = runner.invoke(app, ["config", "--dump"])
    path = tmp_path / "my.yaml"
    path.write_text(dump.stdout)
    cfg = _config(path, None, simulate={"preset": "aliasing", "seed": None})
    assert cfg.simulate == SimulateConfig(preset="aliasing")
    assert (cfg.simulate.n_poses, cfg.simulate.p_detect) == (970, 0.9)
    # what the user sets in the file still wins over the preset's own value
    path.write_text(dump.stdout.replace("# n_poses: 850", "n_poses: 500"))
    assert _config(path, None, simulate={"preset": "aliasing"}).simulate.n_poses == 500


# --- 7. a map without manifest is not called ol ------------------------------------------------------------

def test_7_a_map_without_manifest_is_exported_without_a_made_up_method(runs):
    (runs / "np" / "manifest.json").unlink()
    r = runner.invoke(app, ["export", str(runs / "np"), "--out", str(runs / "objects.json")])
    assert r.exit_code == 0, r.output
    assert json.loads((runs / "objects.json").read_text())["method"] == "unknown"


# --- 8. run --methods oracle on a log without truth ----------------------------------------------------------

def test_8_run_refuses_an_oracle_asked_for_on_a_log_without_gt_object(runs, cli_fails):
    meas = pd.read_parquet(runs / "sim" / "measurements.parquet").drop(columns=["gt_object"])
    meas.to_parquet(runs / "sim" / "measurements.parquet", index=False)
    cli_fails(["run", runs / "sim", "--methods", "ol,oracle", "--out", runs / "out"], "oracle", "gt_object",
              outputs=[runs / "out"])


# --- 10. metrics on part of the data say so ---------------------------------------------------------------

def test_10_a_ground_truth_cut_short_leaves_the_trajectory_and_objects_out(runs):
    from npslam_cli.reporting.metrics import evaluate

    log, result = read_log(runs / "sim"), read_map(runs / "np")
    whole = evaluate(result, log)
    assert whole["ate_poses"] == whole["n_poses"] == len(result.poses) and "trajectory" not in whole["skipped"]
    log.gt_poses = log.gt_poses.iloc[:10].reset_index(drop=True)
    cut = evaluate(result, log)
    assert "ate_rmse" not in cut and "matched" not in cut and "rpe_rmse" not in cut
    assert f"10 of the {len(result.poses)} poses" in cut["skipped"]["trajectory"]
    assert "objects" in cut["skipped"] and cut["ate_poses"] == 10


def test_10_an_rpe_delta_beyond_the_log_is_said(runs):
    from npslam_cli.reporting.metrics import evaluate

    met = evaluate(read_map(runs / "np"), read_log(runs / "sim"), rpe_delta=100000)
    assert "rpe_rmse" not in met and "100000" in met["skipped"]["rpe"]


# --- 11. the API checks what the CLI checks ----------------------------------------------------------------

@pytest.fixture(scope="module")
def two_logs():
    return npslam.simulate(seed=0, n_poses=60), npslam.simulate(seed=1, n_poses=60)


def test_11_the_api_refuses_a_map_of_another_log(two_logs):
    l0, l1 = two_logs
    with pytest.raises(InputError, match="another measurement log"):
        npslam.optimize(l0, npslam.fbf_init(l1), method="ol")
    with pytest.raises(InputError, match="another measurement log"):
        npslam.report(l1, {"ol": npslam.optimize(l0, method="ol")})
    assert npslam.report(l0, {"ol": npslam.optimize(l0, npslam.fbf_init(l0), method="ol")})["ol"]["ate_poses"] == 60


def test_11_the_api_checks_an_in_memory_log_as_the_readers_do(two_logs):
    import copy

    bad = copy.deepcopy(two_logs[0])
    bad.odometry.loc[3, ["qx", "qy", "qz", "qw"]] = [0.0, 0.0, 0.0, 5.0]
    with pytest.raises(InputError, match="norm is 5"):
        npslam.fbf_init(bad)


# --- 12. ground-truth labels must be classes -------------------------------------------------------------------

def test_12_a_ground_truth_label_outside_the_classes_is_refused(runs, cli_fails):
    path = runs / "sim" / "ground_truth" / "objects.parquet"
    gt = pd.read_parquet(path)
    gt.loc[2, "label"] = "martian"
    gt.to_parquet(path, index=False)
    cli_fails(["fbf-init", runs / "sim", runs / "out"], "ground_truth/objects.parquet", "row 2", "'martian'",
              outputs=[runs / "out"])


# --- 9, 13, 14, 15. sweeps --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def threads_cluster():
    """A small in-process Dask cluster (threads) for the sweep tests of this module."""
    from distributed import LocalCluster

    c = LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0", silence_logs=50)
    yield c
    c.close()


def _small_spec(tmp_path: Path, **extra):
    from npslam_cli.sweep import load_spec

    data = {"inputs": [{"simulate": {"preset": "paper", "seeds": [0], "n_poses": 120}}], "methods": ["ol", "nn"], **extra}
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_spec(path)


def test_9_a_reused_cell_whose_map_is_gone_is_computed_again(tmp_path, threads_cluster):
    from npslam_cli.sweep import run_sweep

    spec, out = _small_spec(tmp_path), tmp_path / "sweep"
    first = run_sweep(spec, out, scheduler=threads_cluster.scheduler_address)
    assert (first.computed, first.failed) == (2, 0)
    broken = out / first.table["folder"].iloc[0]
    for f in (broken / "optimize").glob("*.parquet"):
        f.unlink()
    again = run_sweep(spec, out, scheduler=threads_cluster.scheduler_address)
    assert (again.computed, again.reused, again.failed) == (1, 1, 0)
    assert (broken / "optimize" / "objects.parquet").is_file()
    assert (again.table.drop(columns=["seconds", "optimize_seconds"]).equals(
        first.table.drop(columns=["seconds", "optimize_seconds"])))


def test_13_an_interrupted_first_sweep_resumes(tmp_path, threads_cluster, monkeypatch):
    """Interrupted after its cells, before its table (as SIGTERM or SIGKILL would): the rerun is no stranger's
    folder, and reuses the finished cells."""
    from npslam_cli.sweep import execute as sweep  # run_sweep and the _write_outputs it calls

    spec, out = _small_spec(tmp_path), tmp_path / "sweep"

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(sweep, "_write_outputs", interrupted)
        with pytest.raises(KeyboardInterrupt):
            sweep.run_sweep(spec, out, scheduler=threads_cluster.scheduler_address)
    assert not (out / "cells.parquet").exists()
    again = sweep.run_sweep(spec, out, scheduler=threads_cluster.scheduler_address)
    assert (again.computed, again.reused, again.failed) == (0, 2, 0)


def test_14_a_sweep_inside_its_log_input_is_refused_before_writing(runs, threads_cluster):
    from npslam_cli.sweep import load_spec, run_sweep

    path = runs / "spec.yaml"
    path.write_text(yaml.safe_dump({"inputs": [{"log": str(runs / "sim")}], "methods": ["ol"]}))
    before = _digests(runs / "sim")
    for out in (runs / "sim" / "sweep", runs / "sim"):
        with pytest.raises(OutputError, match="lies inside the input"):
            run_sweep(load_spec(path), out, scheduler=threads_cluster.scheduler_address)
    assert _digests(runs / "sim") == before


def test_15_a_second_sweep_on_a_folder_in_use_is_refused(tmp_path, threads_cluster):
    from npslam_cli.stage import output_lock
    from npslam_cli.sweep import run_sweep

    spec, out = _small_spec(tmp_path), tmp_path / "sweep"
    with output_lock(out), pytest.raises(OutputBusyError, match="another npslam process"):
        run_sweep(spec, out, scheduler=threads_cluster.scheduler_address)
    assert not out.exists()


def test_15_two_cli_sweeps_on_one_new_folder_one_is_refused(tmp_path):
    """Two `npslam sweep` processes at once on one new --out: one computes, the other exits 1 with one line."""
    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump({"inputs": [{"simulate": {"preset": "paper", "seeds": [0], "n_poses": 60}}],
                                    "methods": ["ol"]}))
    cmd = [sys.executable, "-m", "npslam_cli.cli", "sweep", str(spec), "--out", str(tmp_path / "sweep"), "--workers", "1"]
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lock = tmp_path / ".sweep.lock"
    deadline = time.monotonic() + 60
    while not lock.exists() and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    out1, err1 = first.communicate(timeout=180)
    assert first.returncode == 0, err1
    assert second.returncode == 1, second.stderr
    lines = second.stderr.strip().splitlines()
    assert len(lines) == 1 and "another npslam process" in lines[0], second.stderr


# --- 16. workers die with their parent ----------------------------------------------------------------------

WORKER_PARENT = """
import multiprocessing, os, sys, time
from concurrent.futures import ProcessPoolExecutor
from npslam_cli.sources.ingest.build import _worker_init
pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("fork"), initializer=_worker_init,
                           initargs=(os.getpid(),))
print(pool.submit(os.getpid).result(), flush=True)
time.sleep(120)
"""


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")  # a zombie no one reaps is dead too


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="forked workers and PR_SET_PDEATHSIG are Linux's")
def test_16_a_forked_ingest_worker_dies_with_its_killed_parent():
    """The ingest's worker pool (its initializer): SIGKILL of the parent takes the worker with it."""
    parent = subprocess.Popen([sys.executable, "-c", WORKER_PARENT], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = parent.stdout.readline()
        assert line.strip().isdigit(), parent.stderr.read()
        worker = int(line)
        assert not _gone(worker)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 10
        while not _gone(worker) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _gone(worker), f"worker {worker} outlived its parent"
    finally:
        parent.kill()


# --- 17. smaller: ignored options, empty values, usage errors, the API's errors ----------------------------------

@pytest.mark.parametrize("extra", [["--seed", "3"], ["--preset", "hard"]])
def test_17_run_with_a_log_refuses_simulation_options(runs, cli_fails, extra):
    cli_fails(["run", runs / "sim", "--out", runs / "out", *extra], extra[0], outputs=[runs / "out"])


def test_17_an_empty_set_value_is_refused(runs, cli_fails):
    cli_fails(["optimize", runs / "fbf", runs / "out", "--set", "optimize.tau="], "optimize.tau=", "no value",
              outputs=[runs / "out"])


@pytest.mark.parametrize("args", [["config"], ["simulate"], ["simulate", "x", "--bogus"], ["simulate", "x", "--seed", "abc"],
                                  ["nosuchcommand"], ["sweep"]])
def test_17_usage_errors_are_one_line_and_exit_1(args):
    r = runner.invoke(app, args)
    assert r.exit_code == 1, (r.exit_code, r.output)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("npslam: error: "), r.stderr


def test_17_the_api_gives_the_projects_errors(two_logs):
    with pytest.raises(NpslamError, match="MeasurementLog"):
        npslam.fbf_init("runs/sim")  # type: ignore[arg-type]
    with pytest.raises(TypeError):  # a UsageError is a TypeError too
        npslam.optimize(two_logs[0], init="fbf")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"simulate\.n_pose: unknown setting \(did you mean simulate\.n_poses\?\)"):
        npslam.simulate(n_pose=5)
    with pytest.raises(ConfigError, match="optimize.tau"):
        npslam.fbf_init(two_logs[0], tau=2.0)
