"""`npslam sweep SPEC.yaml --out DIR`: inputs x methods x parameter grids as Dask tasks, cached per cell.

A SPEC (YAML) names the inputs (simulate presets with seeds, measurement logs or dataset folders), the methods
and a grid of settings (`optimize.tau: [0.5, 0.6]`); every combination is a cell. Each cell runs fbf-init ->
optimize -> metrics (`run_cell`) on its log, which a simulate input makes first (`make_log`, one task per log
that its cells depend on). Tasks run on a Dask `LocalCluster` of this machine's cores, or on the scheduler
given. A cell's folder is keyed by the hash of its inputs and resolved config (`cell_key`), written atomically
(`stage.output_folder`), and reused by any later sweep that asks for the same cell; a worker that dies
mid-cell leaves only a temporary folder, and Dask runs the task again elsewhere.

DIR/cells.parquet has one row per cell (inputs, parameters, every metric, time); DIR/report/ compares them
(`reporting.sweep`); DIR/spec.yaml is the spec as resolved.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from npslam_cli import __version__
from npslam_cli.config import METHOD_NAMES, Method, NpslamConfig, validate_config
from npslam_cli.errors import ConfigError, InputError, NpslamError
from npslam_cli.progress import Progress

CELL_FILE = "cell.json"
# the sections a cell's result depends on (simulate only through its log, which is hashed on its own)
CELL_SECTIONS = ("optimize", "report")


# --- the spec --------------------------------------------------------------------------------------------

class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SimulateInput(BaseModel):
    """`simulate: {preset: paper, seeds: [0, 1], ...}`: one log per seed; other keys are simulate settings."""

    model_config = ConfigDict(extra="allow")
    preset: str = "paper"
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1)

    @field_validator("seeds", mode="before")
    @classmethod
    def _range(cls, value: Any) -> Any:
        if isinstance(value, int):
            return [value]
        if isinstance(value, str):
            from npslam_cli.reproduce import parse_seeds

            return parse_seeds(value, "seeds")
        return value

    def settings(self) -> dict[str, Any]:
        return {"preset": self.preset, **(self.model_extra or {})}


class IngestInput(BaseModel):
    """`ingest: {dataset: REC, intrinsics: tum-fr3, ...}`: detect-ingest of an RGB-D recording; the other keys
    are ingest settings (those naming files relative to the current folder)."""

    model_config = ConfigDict(extra="allow")
    dataset: Path

    def settings(self) -> dict[str, Any]:
        return dict(self.model_extra or {})


class InputSpec(_Strict):
    """One entry of `inputs`: exactly one of `simulate`, `ingest` or `log`."""

    simulate: SimulateInput | None = None
    ingest: IngestInput | None = None
    log: Path | None = Field(None, description="a measurement log folder or a dataset folder a dataloader reads")
    name: str | None = Field(None, description="the input's name in tables (default: preset-sSEED or the folder name)")


class HeatmapSpec(_Strict):
    x: str | None = None
    y: str | None = None


class SweepSpec(_Strict):
    inputs: list[InputSpec] = Field(min_length=1)
    methods: list[Method] = Field(default_factory=lambda: list(METHOD_NAMES), min_length=1)
    grid: dict[str, list[Any]] = Field(default_factory=dict, description="section.key: [values]; every combination")
    config: dict[str, Any] = Field(default_factory=dict, description="settings applied to every cell (sections)")
    heatmap: HeatmapSpec = Field(default_factory=HeatmapSpec, description="the two parameters of the heat maps")

    @field_validator("grid")
    @classmethod
    def _grid(cls, grid: dict[str, list[Any]]) -> dict[str, list[Any]]:
        for key, values in grid.items():
            if len(key.split(".")) < 2:
                raise ValueError(f"{key}: expected section.key (e.g. optimize.tau)")
            if not values:
                raise ValueError(f"{key}: give at least one value")
        return grid


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"])
    msg = str(err["msg"]).removeprefix("Value error, ")
    return f"{where}: {msg}" if where else msg


def load_spec(path: Path) -> SweepSpec:
    """The spec from a YAML file (a ConfigError naming the file and the first bad entry)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: sweep spec not found") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the sweep spec ({exc})") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({' '.join(str(exc).split())})") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a sweep spec is a mapping with inputs, methods and grid")
    try:
        spec = SweepSpec.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{path}: {_first_error(exc)}") from exc
    for n, inp in enumerate(spec.inputs):
        if sum(x is not None for x in (inp.simulate, inp.ingest, inp.log)) != 1:
            raise ConfigError(f"{path}: inputs.{n}: give exactly one of simulate, ingest or log")
    return spec


# --- cells -----------------------------------------------------------------------------------------------

def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def _dotted(key: str, value: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    node = out
    parts = key.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return out


def _overlay(*layers: dict[str, Any]) -> dict[str, Any]:
    """The layers merged section by section (later ones win; nested settings such as optimize.noise too)."""
    data: dict[str, Any] = {}

    def merge(into: dict[str, Any], over: dict[str, Any]) -> None:
        for k, v in over.items():
            if isinstance(v, dict) and isinstance(into.get(k), dict):
                merge(into[k], v)
            else:
                into[k] = v

    for layer in layers:
        merge(data, json.loads(json.dumps(layer, default=str)))
    return data


def folder_hash(folder: Path) -> str:
    """sha256 over every file of a log or dataset folder (relative path and content)."""
    from npslam_cli.stage import sha256

    folder = Path(folder)
    files = sorted(f for f in folder.rglob("*") if f.is_file()) if folder.is_dir() else [folder]
    return _digest([[str(f.relative_to(folder)) if folder.is_dir() else f.name, sha256(f)] for f in files])


@dataclass(frozen=True)
class LogJob:
    """A log a simulate or ingest input makes (`make_log`), keyed by its resolved settings (and the recording's
    and named files' content)."""

    key: str
    folder: str
    kind: str  # simulate | ingest
    settings: dict[str, Any]  # the simulate or ingest section
    dataset: str | None = None  # ingest: the recording


@dataclass
class Cell:
    """One input x method x grid point: its config, log and folder."""

    input: str
    kind: str
    preset: str | None
    seed: int | None
    method: str
    params: dict[str, Any]
    config: dict[str, Any]
    key: str
    folder: str
    log: str
    log_job: LogJob | None = None
    row: dict[str, Any] = field(default_factory=dict)


def _grid_points(grid: dict[str, list[Any]]) -> list[dict[str, Any]]:
    keys = list(grid)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(grid[k] for k in keys))]


def cell_key(log_key: str, cfg: NpslamConfig) -> str:
    """The cache key of a cell: its log's content (or simulation) hash, the resolved sections a cell reads, the
    npslam version."""
    return _digest({"log": log_key, "version": __version__, **{s: getattr(cfg, s).model_dump(mode="json") for s in CELL_SECTIONS}})


def plan(spec: SweepSpec, out: Path, base: dict[str, Any] | None = None, source: str = "spec") -> list[Cell]:
    """Every cell of the spec, in table order (inputs, then grid points, then methods), with its log and key."""
    out = Path(out).resolve()
    cells: list[Cell] = []
    points = _grid_points(spec.grid)
    hashed: dict[str, str] = {}
    for n, inp in enumerate(spec.inputs):
        seeds: list[int | None] = list(inp.simulate.seeds) if inp.simulate is not None else [None]
        for seed in seeds:
            for point in points:
                layers = [spec.config, base or {}, *(_dotted(k, v) for k, v in point.items())]  # the grid last
                data = _overlay(*layers)
                if inp.simulate is not None:
                    sim = _overlay(data.get("simulate", {}), inp.simulate.settings(), {"seed": seed})
                    data["simulate"] = sim
                if inp.ingest is not None:
                    data["ingest"] = _overlay(data.get("ingest", {}), inp.ingest.settings(), {"workers": 1})
                cfg = validate_config(data, f"{source}: inputs.{n}")
                log_job = None
                if inp.simulate is not None:
                    from npslam_cli.pipeline import _sources

                    resolved = cfg.simulate.model_dump(mode="json")
                    sources = [folder_hash(p) for p in _sources(cfg)]
                    lkey = _digest({"simulate": resolved, "sources": sources, "version": __version__})
                    name = inp.name or f"{cfg.simulate.preset}-s{seed}"
                    log_dir = str(out / "logs" / f"{cfg.simulate.preset}-s{seed}-{lkey[:12]}")
                    log_job = LogJob(lkey, log_dir, "simulate", sim)
                    kind, preset = "simulate", cfg.simulate.preset
                elif inp.ingest is not None:
                    from npslam_cli.pipeline import ingest_files

                    rec = inp.ingest.dataset.resolve()
                    if not rec.exists():
                        raise InputError(inp.ingest.dataset, f"{source}: inputs.{n}.ingest.dataset: no such recording")
                    files = [str(rec), *(str(f.resolve()) for f in ingest_files(cfg.ingest))]
                    for f in files:
                        if f not in hashed:
                            hashed[f] = folder_hash(Path(f))
                    resolved = cfg.ingest.model_dump(mode="json")
                    lkey = _digest({"ingest": {k: v for k, v in resolved.items() if k != "workers"},
                                    "files": [hashed[f] for f in files], "version": __version__})
                    name = inp.name or rec.name
                    log_dir = str(out / "logs" / f"ingest-{lkey[:12]}")
                    log_job = LogJob(lkey, log_dir, "ingest", resolved, str(rec))
                    kind, preset = "ingest", None
                else:
                    assert inp.log is not None
                    log_path = inp.log.resolve()
                    if not log_path.exists():
                        raise InputError(inp.log, f"{source}: inputs.{n}.log: no such log or dataset folder")
                    if str(log_path) not in hashed:
                        hashed[str(log_path)] = folder_hash(log_path)
                    lkey, log_dir, name, kind, preset = hashed[str(log_path)], str(log_path), inp.name or log_path.name, "log", None
                for method in spec.methods:
                    mcfg = cfg.model_copy(update={"optimize": cfg.optimize.model_copy(update={"method": method})})
                    key = cell_key(lkey, mcfg)
                    folder = str(out / "cells" / f"{method}-{key[:16]}")  # by key alone: a renamed input reuses it
                    cells.append(Cell(name, kind, preset, seed, method, point, mcfg.model_dump(mode="json"), key, folder,
                                      log_dir, log_job))
    return cells


# --- the tasks (run on Dask workers: plain functions of plain data) ----------------------------------------

def make_log(job: LogJob) -> str:
    """Simulate or ingest a log into its folder (atomic; an existing one is the same log: its key is its name).
    An ingest runs on one process here (a Dask worker's tasks may not fork)."""
    from npslam_cli import pipeline

    folder = Path(job.folder)
    if (folder / "manifest.json").exists():
        return job.folder
    cfg = validate_config({job.kind: job.settings}, "sweep log")
    try:
        if job.kind == "ingest":
            assert job.dataset is not None
            pipeline.detect_ingest(cfg, Path(job.dataset), folder)
        else:
            pipeline.simulate(cfg, folder)
    except NpslamError as exc:  # another worker made it meanwhile (the same key: the same log)
        if not (folder / "manifest.json").exists():
            raise exc
    return job.folder


def read_cell(folder: Path, key: str) -> dict[str, Any] | None:
    """The row a finished cell folder holds, or None when there is none for this key."""
    try:
        row = json.loads((Path(folder) / CELL_FILE).read_text())
    except (OSError, ValueError):
        return None
    return row if isinstance(row, dict) and row.get("cell") == key else None


def _flat(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flat(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = value


def canonical(row: dict[str, Any]) -> dict[str, Any]:
    """A row as cell.json holds it (keys sorted, NaN as null), so a computed cell and a reused one give the same
    cells.parquet."""
    from npslam_cli.reporting.pages import json_safe

    return dict(json.loads(json.dumps(json_safe(row), sort_keys=True)))


def run_cell(cell: Cell, log_dir: str) -> dict[str, Any]:
    """fbf-init -> optimize -> metrics of one cell into its folder (atomic, as every stage); returns its row.
    A project error (bad input, solver failure) is the row's `error`, not an exception: the sweep goes on."""
    from npslam_cli import pipeline
    from npslam_cli.io.artifacts import write_json
    from npslam_cli.reporting.metrics import evaluate
    from npslam_cli.stage import output_folder, write_manifest

    cfg = NpslamConfig.model_validate(cell.config)
    head = {"cell": cell.key, "input": cell.input, "kind": cell.kind, "preset": cell.preset, "seed": cell.seed,
            "method": cell.method, **cell.params}
    t0 = time.perf_counter()
    try:
        log = pipeline.load_log(Path(log_dir))
        if cell.method == "oracle" and "gt_object" not in log.measurements.columns:
            return canonical({**head, "status": "skipped", "error": "the oracle needs gt_object in the log's measurements"})
        with output_folder(Path(cell.folder), True, [Path(log_dir)]) as tmp:
            pipeline.fbf_init(cfg, Path(log_dir), tmp / "fbf")
            t1 = time.perf_counter()
            result = pipeline.optimize_run(cfg, tmp / "fbf", tmp / "optimize", log_dir=Path(log_dir))
            t_opt = time.perf_counter() - t1
            rep = cfg.report
            met = evaluate(result, log, rep.match_gate, rep.rpe_delta, rep.align, rep.rpe_unit)
            metrics: dict[str, Any] = {}
            _flat("", {k: v for k, v in met.items() if k not in ("skipped", "method")}, metrics)
            row = canonical({**head, "status": "ok", "error": None, "n_detections": len(log.measurements), **metrics,
                             "optimize_seconds": round(t_opt, 3), "seconds": round(time.perf_counter() - t0, 3)})
            write_json(row, tmp / CELL_FILE)
            write_manifest(tmp, "sweep-cell", [Path(log_dir)], cfg, log=Path(log_dir), sections=CELL_SECTIONS)
    except NpslamError as exc:
        return canonical({**head, "status": "failed", "error": " ".join(str(exc).split()),
                          "seconds": round(time.perf_counter() - t0, 3)})
    return row


# --- the sweep ---------------------------------------------------------------------------------------------

@dataclass
class SweepResult:
    table: pd.DataFrame
    computed: int
    reused: int
    failed: int
    folder: Path
    dashboard: str | None
    params: list[str]


def _client(scheduler: str | None, workers: int | None) -> tuple[Any, Any]:
    from distributed import Client, LocalCluster

    for name in ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.worker", "bokeh", "tornado"):
        logging.getLogger(name).setLevel(logging.ERROR)
    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({exc})") from exc
    cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                           dashboard_address=":8787", silence_logs=logging.CRITICAL)
    return Client(cluster), cluster


def run_sweep(spec: SweepSpec, out: Path, base: dict[str, Any] | None = None, scheduler: str | None = None,
              workers: int | None = None, recompute: bool = False, progress: Progress | None = None,
              announce: Callable[[str], None] | None = None, source: str = "spec") -> SweepResult:
    """Plan the cells, reuse the finished ones (unless `recompute`), run the others as Dask tasks, then write
    DIR/cells.parquet, DIR/spec.yaml and DIR/report/."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "is a file: the sweep output is a folder")
    cells = plan(spec, out, base, source)
    todo = []
    for c in cells:
        row = None if recompute else read_cell(Path(c.folder), c.key)
        if row is not None:
            c.row = row
        else:
            todo.append(c)
    reused = len(cells) - len(todo)
    dashboard = None
    if todo:
        client, cluster = _client(scheduler, workers)
        try:
            dashboard = client.dashboard_link
            if announce:
                announce(f"Dask dashboard: {dashboard}  ({len(todo)} cells to compute, {reused} reused)")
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
    return SweepResult(table, len(todo), reused, failed, out, dashboard, list(spec.grid))


def _compute(client: Any, todo: list[Cell], progress: Progress | None, total: int, reused: int) -> None:
    from distributed import as_completed

    logs: dict[str, Any] = {}
    futures = {}
    for c in todo:
        log_arg: Any = c.log
        if c.log_job is not None:
            if c.log_job.key not in logs:
                logs[c.log_job.key] = client.submit(make_log, c.log_job, key=f"log-{c.log_job.key[:16]}", pure=False)
            log_arg = logs[c.log_job.key]
        futures[client.submit(run_cell, c, log_arg, key=f"cell-{c.key[:16]}", pure=False)] = c
    done = reused
    if progress:
        progress("cells", done, total)
    for fut in as_completed(list(futures)):
        c = futures[fut]
        try:
            c.row = fut.result()
        except Exception as exc:  # a task Dask gave up on (a worker died too often, an unexpected error)
            c.row = canonical({"cell": c.key, "input": c.input, "kind": c.kind, "preset": c.preset, "seed": c.seed,
                               "method": c.method, **c.params, "status": "failed",
                               "error": " ".join(f"{type(exc).__name__}: {exc}".split())})
        done += 1
        if progress:
            progress("cells", done, total)


def cell_table(cells: list[Cell], params: list[str]) -> pd.DataFrame:
    """cells.parquet: one row per cell in plan order, the cell's folder relative to the sweep folder."""
    rows = []
    for c in cells:
        row = dict(c.row)
        row["folder"] = os.path.relpath(c.folder, Path(c.folder).parent.parent)
        rows.append(row)
    table = pd.DataFrame(rows)
    front = ["cell", "input", "kind", "preset", "seed", "method", *params, "status", "error"]
    cols = [c for c in front if c in table.columns] + [c for c in table.columns if c not in front]
    return table[cols]


def _write_outputs(out: Path, spec: SweepSpec, table: pd.DataFrame, params: list[str]) -> None:
    """cells.parquet, spec.yaml and report/ of this spec (each replaced atomically; the cells stay)."""
    from npslam_cli.reporting.sweep import build_sweep_report
    from npslam_cli.stage import output_folder

    out.mkdir(parents=True, exist_ok=True)
    tmp = out / f".cells.parquet.partial-{os.getpid()}"
    table.to_parquet(tmp, index=False)
    os.replace(tmp, out / "cells.parquet")
    tmp = out / f".spec.yaml.partial-{os.getpid()}"
    tmp.write_text(yaml.safe_dump(spec.model_dump(mode="json"), sort_keys=False))
    os.replace(tmp, out / "spec.yaml")
    with output_folder(out / "report", True) as rep:
        build_sweep_report(table, params, rep, spec.heatmap.x, spec.heatmap.y)


def check_heatmap(spec: SweepSpec, source: str) -> None:
    """The heat map axes must be grid keys, `input`, `seed` or `method`."""
    allowed = [*spec.grid, "input", "method", "seed"]
    for axis in ("x", "y"):
        value = getattr(spec.heatmap, axis)
        if value is not None and value not in allowed:
            raise ConfigError(f"{source}: heatmap.{axis}: {value!r} is not a grid key, input, seed or method "
                              f"(grid: {', '.join(spec.grid) or 'none'})")


def _cell_text(v: Any) -> str:
    if isinstance(v, float):
        return str(int(v)) if v.is_integer() and abs(v) < 1e9 else f"{v:.3f}"
    return str(v)


def print_sweep(console: Any, result: SweepResult) -> None:
    """A table per method over the grid (the presets' acceptance tables for a sweep without a grid), then
    the counts and where everything is."""
    from rich.table import Table

    from npslam_cli.reporting.sweep import acceptance, method_tables

    for method, t in method_tables(result.table, result.params).items():
        rt = Table(title=f"{method}: mean over inputs per grid point")
        for col in t.columns:
            rt.add_column(str(col), justify="right")
        for row in t.itertuples(index=False):
            rt.add_row(*[_cell_text(v) for v in row])
        console.print(rt)
    if not result.params and "preset" in result.table.columns:
        from npslam_cli.reproduce import print_tables

        rows = result.table[result.table["status"] == "ok"].to_dict("records")
        presets = tuple(dict.fromkeys(str(p) for p in result.table["preset"].dropna()))
        if presets:
            print_tables(console, {"rows": rows}, presets, tuple(dict.fromkeys(result.table["method"])))
    else:
        for label, summ in acceptance(result.table, result.params):
            judged = {m: summ[m] for m in ("np-graph", "mu2016") if m in summ}
            verdict = "" if "accepted" not in summ else (" (np-graph accepted)" if summ["accepted"] else " (np-graph NOT accepted)")
            console.print(f"acceptance {label}, seeds passing of {summ['seeds']}{verdict}: " + "; ".join(
                f"{m} " + ", ".join(f"{k} {v}" for k, v in crit.items()) for m, crit in judged.items()))
    skipped = int((result.table["status"] == "skipped").sum())
    console.print(f"{len(result.table)} cells: {result.computed} computed, {result.reused} reused, {result.failed} failed"
                  + (f", {skipped} skipped (the oracle needs ground-truth associations)" if skipped else ""))
    console.print(f"table: {result.folder / 'cells.parquet'}   report: {result.folder / 'report' / 'index.html'}")
