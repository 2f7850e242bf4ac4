"""A sweep run on Dask (`run_sweep`): the folder checked and locked (one sweep at a time; spec.yaml written
first, so an interrupted sweep resumes), the finished cells reused, the others computed on a
LocalCluster or the scheduler given, then cells.parquet and the report."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd
import yaml

from npslam_cli.errors import ConfigError
from npslam_cli.progress import Progress
from npslam_cli.sweep.cells import canonical, make_fbf, make_log, read_cell, run_cell
from npslam_cli.sweep.planning import Cell, plan
from npslam_cli.sweep.spec import SweepSpec
from npslam_cli.sweep.tables import SweepResult, cell_table


def _client(scheduler: str | None, workers: int | None) -> tuple[Any, Any]:
    from distributed import Client, LocalCluster

    for name in ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.worker", "bokeh", "tornado"):
        logging.getLogger(name).setLevel(logging.ERROR)
    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except Exception as exc:  # unreachable, refused, a malformed address: Dask raises several kinds
            raise ConfigError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({' '.join(str(exc).split())})") from exc
    try:
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                               dashboard_address=":8787", silence_logs=logging.CRITICAL)
    except Exception as exc:
        raise ConfigError(f"cannot start a Dask LocalCluster here ({type(exc).__name__}: {' '.join(str(exc).split())})") from exc
    return Client(cluster), cluster


SPEC_FILE = "spec.yaml"


def check_sweep_folder(out: Path, spec: SweepSpec, force: bool) -> None:
    """The output is a new folder, or a sweep's (it has spec.yaml): with the same spec, a rerun; with another,
    only with `force` (its table and report are replaced; its cells stay and are reused)."""
    from npslam_cli.errors import OutputError

    if out.exists() and not out.is_dir():
        raise OutputError(out, "is a file: the sweep output is a folder")
    if not out.is_dir() or not any(out.iterdir()):
        return
    old = out / SPEC_FILE
    if not old.exists():
        raise OutputError(out, "exists and is not a sweep's folder (no spec.yaml): choose another --out")
    if not force and yaml.safe_load(old.read_text()) != spec.model_dump(mode="json"):
        raise OutputError(out, "holds the sweep of another spec: pass --force to replace its cells.parquet and report "
                          "(its cells are kept and reused), or choose another --out")


def run_sweep(spec: SweepSpec, out: Path, base: dict[str, Any] | None = None, scheduler: str | None = None,
              workers: int | None = None, recompute: bool = False, progress: Progress | None = None,
              announce: Callable[[str], None] | None = None, source: str = "spec", force: bool = False) -> SweepResult:
    """Plan the cells, reuse the finished ones (unless `recompute`; a broken one is computed again), run the others
    as Dask tasks, then write DIR/cells.parquet and DIR/report/. Refused before anything is written: a DIR inside an
    input, or one another sweep holds (its lock, for the whole run); DIR/spec.yaml comes first, so an interrupted
    sweep resumes by running it again."""
    from npslam_cli.stage import output_lock

    out = Path(out)
    check_out_of_inputs(out, spec)
    with output_lock(out):  # one sweep per folder at a time: a second one is refused, not mixed in
        return _run_locked(spec, out, base, scheduler, workers, recompute, progress, announce, source, force)


def check_out_of_inputs(out: Path, spec: SweepSpec) -> None:
    """Refuse a sweep folder that is, or lies inside, one of its inputs (a `log:` folder, an ingest recording),
    before anything is written there."""
    from npslam_cli.errors import OutputError

    real = Path(os.path.realpath(out))
    for n, inp in enumerate(spec.inputs):
        src = inp.log if inp.log is not None else inp.ingest.dataset if inp.ingest is not None else None
        if src is None:
            continue
        folder = Path(os.path.realpath(src))
        if real == folder or real.is_relative_to(folder):
            raise OutputError(out, f"lies inside the input {src} (inputs.{n}): choose a sweep folder outside it")


def _run_locked(spec: SweepSpec, out: Path, base: dict[str, Any] | None, scheduler: str | None, workers: int | None,
                recompute: bool, progress: Progress | None, announce: Callable[[str], None] | None, source: str,
                force: bool) -> SweepResult:
    from npslam_cli.stage import write_atomic, writing

    check_sweep_folder(out, spec, force)
    cells = plan(spec, out, base, source)
    with writing(out, setup=True):
        out.mkdir(parents=True, exist_ok=True)
    # spec.yaml first: a sweep interrupted (SIGTERM, SIGKILL) before its table is still this spec's, resumable
    text = yaml.safe_dump(spec.model_dump(mode="json"), sort_keys=False)
    write_atomic(out / SPEC_FILE, [], True, lambda p: None if p.write_text(text) else None)
    todo = []
    for c in cells:
        stored = None if recompute else read_cell(Path(c.folder), c.key)
        if stored is not None:
            c.stored = stored
        else:
            todo.append(c)
    reused = len(cells) - len(todo)
    dashboard = None
    computed = len({c.key for c in todo})
    if todo:
        client, cluster = _client(scheduler, workers)
        try:
            dashboard = client.dashboard_link
            if announce:
                announce(f"Dask dashboard: {dashboard}  ({computed} cells to compute, {reused} reused)")
            _compute(client, todo, progress, len(cells), reused)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    elif progress:
        progress("cells", len(cells), len(cells))
    table = cell_table(cells, list(spec.grid))
    _write_outputs(out, spec, table, list(spec.grid))
    failed = int((table["status"] == "failed").sum())
    return SweepResult(table, computed, reused, failed, out, dashboard, list(spec.grid))


def _compute(client: Any, todo: list[Cell], progress: Progress | None, total: int, reused: int) -> None:
    """Submit every log, fbf-init and cell task (each once, dependencies as futures) and collect the cells."""
    from distributed import as_completed

    logs: dict[str, Any] = {}
    fbfs: dict[str, Any] = {}
    futures: dict[Any, list[Cell]] = {}
    by_key: dict[str, list[Cell]] = {}
    for c in todo:
        if c.key in by_key:  # the same cell at another grid point (METHOD_SETTINGS): computed once
            by_key[c.key].append(c)
            continue
        by_key[c.key] = [c]
        log_arg: Any = c.log
        if c.log_job is not None:
            if c.log_job.key not in logs:
                logs[c.log_job.key] = client.submit(make_log, c.log_job, key=f"log-{c.log_job.key[:16]}", pure=False)
            log_arg = logs[c.log_job.key]
        if c.fbf.key not in fbfs:
            fbfs[c.fbf.key] = client.submit(make_fbf, c.fbf, log_arg, key=f"fbf-{c.fbf.key[:16]}", pure=False)
        futures[client.submit(run_cell, c, log_arg, fbfs[c.fbf.key], key=f"cell-{c.key[:16]}", pure=False)] = by_key[c.key]
    done = reused
    if progress:
        progress("cells", done, total)
    for fut in as_completed(list(futures)):
        same = futures[fut]
        try:
            stored = fut.result()
        except Exception as exc:  # a task Dask gave up on (a worker died too often, a log or fbf-init that failed)
            stored = canonical({"cell": same[0].key, "status": "failed",
                                "error": " ".join(f"{type(exc).__name__}: {exc}".split())})
        for c in same:
            c.stored = stored
        done += len(same)
        if progress:
            progress("cells", done, total)


def _write_outputs(out: Path, spec: SweepSpec, table: pd.DataFrame, params: list[str]) -> None:
    """cells.parquet and report/ of this spec (each replaced atomically; the cells stay; spec.yaml came first)."""
    from npslam_cli.reporting.sweep import build_sweep_report
    from npslam_cli.stage import output_folder, write_atomic

    write_atomic(out / "cells.parquet", [], True, lambda p: table.to_parquet(p, index=False))
    with output_folder(out / "report", True) as rep:
        build_sweep_report(table, params, rep, spec.heatmap.x, spec.heatmap.y)
