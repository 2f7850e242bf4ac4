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
from functools import lru_cache
from pathlib import Path
from typing import Any

import pandas as pd
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from npslam_cli.config import METHOD_NAMES, Method, NpslamConfig, _merge, validate_config
from npslam_cli.errors import ConfigError, InputError, NpslamError
from npslam_cli.progress import Progress

CELL_FILE = "cell.json"
# the optimize settings fbf-init reads (tests/test_sweep.py checks that the others leave its output unchanged):
# one fbf-init serves every method and grid point that agree on these
FBF_SETTINGS = ("noise", "alpha_false", "alpha_class", "soft_counts")
# the optimize settings a method's map depends on, for the methods that read few (prepare's noise and p_detect, the
# class prior): its cells over a grid of other settings are one cell, computed once (a method not named: all)
METHOD_SETTINGS: dict[str, tuple[str, ...]] = {"ol": (*FBF_SETTINGS, "p_detect")}
# the metrics that count (with the n_* ones): integers in cells.parquet
COUNTS = ("seed", "matched", "iterations", "count_error", "false_objects", "missed_objects", "entry", "ate_poses")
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
    """`section.sub.key: value` as nested sections."""
    *path, last = key.split(".")
    out: dict[str, Any] = {last: value}
    for part in reversed(path):
        out = {part: out}
    return out


def _overlay(*layers: dict[str, Any]) -> dict[str, Any]:
    """The layers merged section by section, later ones winning (`config`'s own merge of overrides)."""
    data: dict[str, Any] = {}
    for layer in layers:
        _merge(data, json.loads(json.dumps(layer, default=str)), "sweep")
    return data


def folder_hash(path: Path) -> str:
    """sha256 over every file of a log, dataset or recording folder (relative path and content; a stage's
    manifest.json / config.yaml / timing.json left out, as a manifest hashes inputs) or of one file."""
    from npslam_cli.stage import input_hashes

    path = Path(path)
    return _digest(sorted(input_hashes([path], path if path.is_dir() else path.parent).items()))


@lru_cache(maxsize=1)
def code_digest() -> str:
    """The code a cell's result depends on: npslam's source and schemas, and the versions of the libraries that
    compute (a changed function gives new keys even when the version did not change)."""
    root = Path(__file__).resolve().parent
    files = sorted(root.rglob("*.py")) + sorted((root / "io" / "schemas").glob("*.json"))
    h = hashlib.sha256()
    for f in files:
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    for lib in ("gtsam", "evo", "numpy", "scipy", "open3d"):
        h.update(f"{lib}={_version_of(lib)}".encode())
    return h.hexdigest()


def _version_of(lib: str) -> str:
    """The installed version, or "absent" (open3d is the rgbd extra's)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(lib)
    except PackageNotFoundError:
        return "absent"


@dataclass(frozen=True)
class LogJob:
    """A log a simulate or ingest input makes (`make_log`), keyed by its resolved settings (and the recording's
    and named files' content)."""

    key: str
    folder: str
    kind: str  # simulate | ingest
    settings: dict[str, Any]  # the simulate or ingest section
    dataset: str | None = None  # ingest: the recording


@dataclass(frozen=True)
class FbfJob:
    """The fbf-init of a log under the optimize settings it reads (`FBF_SETTINGS`), shared by every cell that
    agrees on them."""

    key: str
    folder: str
    config: dict[str, Any]


@dataclass
class Cell:
    """One input x method x grid point: its config, log, fbf-init and folder."""

    entry: int  # the input's position in the spec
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
    fbf: FbfJob
    log_job: LogJob | None = None
    stored: dict[str, Any] = field(default_factory=dict)  # cell.json: status, error, metrics, times

    def head(self) -> dict[str, Any]:
        """What the current spec says of the cell (a reused cell.json may come from a sweep that named it
        otherwise)."""
        return {"cell": self.key, "entry": self.entry, "input": self.input, "kind": self.kind, "preset": self.preset,
                "seed": self.seed, "method": self.method, **self.params}


def _grid_points(grid: dict[str, list[Any]]) -> list[dict[str, Any]]:
    keys = list(grid)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(grid[k] for k in keys))]


def cell_key(log_key: str, cfg: NpslamConfig) -> str:
    """The cache key of a cell: its log's content (or simulation) hash, the resolved sections a cell reads, the
    code (`code_digest`)."""
    sections = {s: getattr(cfg, s).model_dump(mode="json") for s in CELL_SECTIONS}
    reads = METHOD_SETTINGS.get(cfg.optimize.method)
    if reads is not None:
        sections["optimize"] = {k: v for k, v in sections["optimize"].items() if k in (*reads, "method")}
    return _digest({"log": log_key, "code": code_digest(), **sections})


def _absolute_files(settings: dict[str, Any]) -> dict[str, Any]:
    """Ingest settings with the files they name absolute (workers on other machines, other folders)."""
    from npslam_cli.config import IngestConfig, names_file

    out = dict(settings)
    for key, keywords in IngestConfig.FILE_SETTINGS.items():
        value = out.get(key)
        if isinstance(value, str) and value and names_file(value, keywords):
            out[key] = os.path.abspath(value)
    return out


def plan(spec: SweepSpec, out: Path, base: dict[str, Any] | None = None, source: str = "spec") -> list[Cell]:
    """Every cell of the spec, in table order (inputs, then grid points, then methods), with its log, fbf-init
    and key. Settings are layered: the spec's `config`, then the input's own, then --config/--set (`base`), then
    the grid point. Two cells that would be the same run are refused."""
    from npslam_cli.pipeline import _sources, ingest_files

    out = Path(out).resolve()
    cells: list[Cell] = []
    points = _grid_points(spec.grid)
    hashed: dict[str, str] = {}

    def hash_of(path: Path) -> str:
        if str(path) not in hashed:
            hashed[str(path)] = folder_hash(path)
        return hashed[str(path)]

    code = code_digest()
    for n, inp in enumerate(spec.inputs):
        seeds: list[int | None] = list(inp.simulate.seeds) if inp.simulate is not None else [None]
        own: dict[str, Any] = {}
        if inp.simulate is not None:
            own = {"simulate": inp.simulate.settings()}
        elif inp.ingest is not None:
            own = {"ingest": _absolute_files(inp.ingest.settings())}
        for seed in seeds:
            for point in points:
                data = _overlay(spec.config, own, base or {}, *(_dotted(k, v) for k, v in point.items()))
                if inp.simulate is not None:
                    data["simulate"] = {**data.get("simulate", {}), "seed": seed}
                if inp.ingest is not None:
                    data["ingest"] = {**_absolute_files(data.get("ingest", {})), "workers": 1}  # a task may not fork
                cfg = validate_config(data, f"{source}: inputs.{n}")
                log_job = None
                if inp.simulate is not None:
                    resolved = cfg.simulate.model_dump(mode="json")
                    lkey = _digest({"simulate": resolved, "sources": [hash_of(p) for p in _sources(cfg)], "code": code})
                    name = inp.name or f"{cfg.simulate.preset}-s{seed}"
                    log_dir = str(out / "logs" / f"{cfg.simulate.preset}-s{seed}-{lkey[:12]}")
                    log_job = LogJob(lkey, log_dir, "simulate", data["simulate"])
                    kind, preset = "simulate", cfg.simulate.preset
                elif inp.ingest is not None:
                    rec = inp.ingest.dataset.resolve()
                    if not rec.exists():
                        raise InputError(inp.ingest.dataset, f"{source}: inputs.{n}.ingest.dataset: no such recording")
                    files = [rec, *(f.resolve() for f in ingest_files(cfg.ingest))]
                    resolved = cfg.ingest.model_dump(mode="json")
                    lkey = _digest({"ingest": {k: v for k, v in resolved.items() if k != "workers"},
                                    "files": [hash_of(f) for f in files], "code": code})
                    name = inp.name or rec.name
                    log_dir = str(out / "logs" / f"ingest-{lkey[:12]}")
                    log_job = LogJob(lkey, log_dir, "ingest", resolved, str(rec))
                    kind, preset = "ingest", None
                else:
                    assert inp.log is not None
                    log_path = inp.log.resolve()
                    if not log_path.exists():
                        raise InputError(inp.log, f"{source}: inputs.{n}.log: no such log or dataset folder")
                    lkey, log_dir, name, kind, preset = hash_of(log_path), str(log_path), inp.name or log_path.name, "log", None
                opt = cfg.optimize.model_dump(mode="json")
                fbf_cfg = {"optimize": {k: opt[k] for k in FBF_SETTINGS}}
                fkey = _digest({"log": lkey, "code": code, **fbf_cfg})
                fbf = FbfJob(fkey, str(out / "fbf" / fkey[:16]), fbf_cfg)
                for method in spec.methods:
                    mcfg = cfg.model_copy(update={"optimize": cfg.optimize.model_copy(update={"method": method})})
                    key = cell_key(lkey, mcfg)
                    folder = str(out / "cells" / f"{method}-{key[:16]}")  # by key alone: a renamed input reuses it
                    cells.append(Cell(n, name, kind, preset, seed, method, point, mcfg.model_dump(mode="json"), key, folder,
                                      log_dir, fbf, log_job))
    seen: dict[str, Cell] = {}
    for c in cells:
        if c.key in seen:
            o = seen[c.key]
            if (o.entry, o.seed, o.method) == (c.entry, c.seed, c.method) and c.method in METHOD_SETTINGS:
                continue  # grid points of settings the method does not read: one cell, a row per grid point
            raise ConfigError(f"{source}: the cells {o.input} {o.method} {o.params or ''} and {c.input} {c.method} "
                              f"{c.params or ''} are the same run (the same log and settings): a grid key or input "
                              "setting is overridden by another layer, or an input is listed twice")
        seen[c.key] = c
    return cells


# --- the tasks (run on Dask workers: plain functions of plain data) ----------------------------------------

def _once(folder: Path, make: Callable[[], object]) -> str:
    """`make()` the stage output `folder` unless it is there; another worker that made it meanwhile (the same
    key: the same output) is fine."""
    if not (folder / "manifest.json").exists():
        try:
            make()
        except NpslamError:
            if not (folder / "manifest.json").exists():
                raise
    return str(folder)


def make_log(job: LogJob) -> str:
    """Simulate or ingest a log into its folder (atomic; an existing one is the same log: its key is its name)."""
    from npslam_cli import pipeline

    folder = Path(job.folder)
    cfg = validate_config({job.kind: job.settings}, "sweep log")
    if job.kind == "ingest":
        assert job.dataset is not None
        dataset = Path(job.dataset)
        return _once(folder, lambda: pipeline.detect_ingest(cfg, dataset, folder))
    return _once(folder, lambda: pipeline.simulate(cfg, folder))


def make_fbf(job: FbfJob, log_dir: str) -> str:
    """fbf-init of a log into its folder (atomic; an existing one is the same initialization)."""
    from npslam_cli import pipeline

    folder = Path(job.folder)
    return _once(folder, lambda: pipeline.fbf_init(NpslamConfig.model_validate(job.config), Path(log_dir), folder))


def read_cell(folder: Path, key: str) -> dict[str, Any] | None:
    """What a finished cell folder holds (cell.json), or None when there is none for this key, or the folder is
    broken: its manifest gone, or a file cell.json hashed (`files`: the map, its manifest...) missing or changed,
    so the sweep computes the cell again rather than reuse a result it no longer has."""
    from npslam_cli.stage import sha256

    folder = Path(folder)
    try:
        stored = json.loads((folder / CELL_FILE).read_text())
    except (OSError, ValueError):
        return None
    if not (isinstance(stored, dict) and stored.get("cell") == key and "status" in stored):
        return None
    files = stored.get("files")
    if not isinstance(files, dict) or not (folder / "manifest.json").is_file():
        return None
    for rel, digest in files.items():
        f = folder / str(rel)
        if not f.is_file() or sha256(f) != digest:
            return None
    return stored


def _file_hashes(folder: Path) -> dict[str, str]:
    """sha256 of every file under a cell's temporary folder (what `read_cell` checks before reusing it)."""
    from npslam_cli.stage import sha256

    return {p.relative_to(folder).as_posix(): sha256(p) for p in sorted(folder.rglob("*")) if p.is_file()}


def canonical(row: dict[str, Any]) -> dict[str, Any]:
    """A record as cell.json holds it (keys sorted, NaN as null), so a computed cell and a reused one give the
    same cells.parquet."""
    from npslam_cli.reporting.pages import json_safe

    return dict(json.loads(json.dumps(json_safe(row), sort_keys=True)))


def run_cell(cell: Cell, log_dir: str, fbf_dir: str) -> dict[str, Any]:
    """optimize -> metrics of one cell into its folder (atomic, as every stage); returns what cell.json holds.
    A project error (bad input, solver failure) is the cell's `error`, not an exception: the sweep goes on. A
    cell the method cannot run (the oracle without gt_object) is `skipped`, and kept like a finished one."""
    from npslam_cli import pipeline
    from npslam_cli.io.artifacts import write_json
    from npslam_cli.reporting.metrics import evaluate
    from npslam_cli.stage import output_folder, write_manifest

    cfg = NpslamConfig.model_validate(cell.config)
    t0 = time.perf_counter()
    try:
        with output_folder(Path(cell.folder), True, [Path(log_dir), Path(fbf_dir)]) as tmp:
            log = pipeline.load_log(Path(log_dir))
            if cell.method == "oracle" and "gt_object" not in log.measurements.columns:
                stored = canonical({"cell": cell.key, "status": "skipped",
                                    "error": "the oracle needs gt_object in the log's measurements"})
            else:
                result = pipeline.optimize_run(cfg, Path(fbf_dir), tmp / "optimize", log_dir=Path(log_dir))
                t_opt = time.perf_counter() - t0
                rep = cfg.report
                met = evaluate(result, log, rep.match_gate, rep.rpe_delta, rep.align, rep.rpe_unit)
                metrics = pd.json_normalize({k: v for k, v in met.items() if k not in ("skipped", "method")}, sep=".")
                stored = canonical({"cell": cell.key, "status": "ok", "error": None,
                                    "metrics": {"n_detections": len(log.measurements), **metrics.iloc[0].to_dict()},
                                    "optimize_seconds": round(t_opt, 3), "seconds": round(time.perf_counter() - t0, 3)})
            stored["files"] = _file_hashes(tmp)
            write_json(stored, tmp / CELL_FILE)
            write_manifest(tmp, "sweep-cell", [Path(log_dir), Path(fbf_dir)], cfg, log=Path(log_dir), sections=CELL_SECTIONS)
    except NpslamError as exc:
        return canonical({"cell": cell.key, "status": "failed", "error": " ".join(str(exc).split()),
                          "seconds": round(time.perf_counter() - t0, 3)})
    return stored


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


def cell_table(cells: list[Cell], params: list[str]) -> pd.DataFrame:
    """cells.parquet: one row per cell in plan order: what the spec says of it, then what cell.json holds, and
    its folder relative to the sweep folder."""
    rows = []
    for c in cells:
        st = c.stored
        rows.append({**c.head(), "status": st.get("status"), "error": st.get("error"), **st.get("metrics", {}),
                     "optimize_seconds": st.get("optimize_seconds"), "seconds": st.get("seconds"),
                     "folder": os.path.relpath(c.folder, Path(c.folder).parent.parent)})
    table = pd.DataFrame(rows)
    for col in table.columns:  # counts stay integers where a failed or skipped cell leaves a gap (nullable Int64)
        v = table[col]
        counts = col in COUNTS or col.startswith("n_")
        if counts and v.dtype == float and v.notna().any() and bool((v.dropna() % 1 == 0).all()):
            table[col] = v.astype("Int64")
    return table


def _write_outputs(out: Path, spec: SweepSpec, table: pd.DataFrame, params: list[str]) -> None:
    """cells.parquet and report/ of this spec (each replaced atomically; the cells stay; spec.yaml came first)."""
    from npslam_cli.reporting.sweep import build_sweep_report
    from npslam_cli.stage import output_folder, write_atomic

    write_atomic(out / "cells.parquet", [], True, lambda p: table.to_parquet(p, index=False))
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
    if not result.params:
        from npslam_cli.reproduce import print_tables

        ok = result.table[result.table["status"] == "ok"]
        methods = tuple(dict.fromkeys(result.table["method"]))
        for _, rows in ok[ok["preset"].notna()].groupby("entry", sort=True):
            print_tables(console, {"rows": rows.to_dict("records")}, (str(rows["preset"].iloc[0]),), methods)
    else:
        for label, _, summ in acceptance(result.table, result.params):
            judged = {m: summ[m] for m in ("np-graph", "mu2016") if m in summ}
            verdict = "" if "accepted" not in summ else (" (np-graph accepted)" if summ["accepted"] else " (np-graph NOT accepted)")
            console.print(f"acceptance {label}, seeds passing of {summ['seeds']}{verdict}: " + "; ".join(
                f"{m} " + ", ".join(f"{k} {v}" for k, v in crit.items()) for m, crit in judged.items()))
    skipped = int((result.table["status"] == "skipped").sum())
    distinct = result.table["cell"].nunique()
    console.print(f"{len(result.table)} cells ({distinct} distinct): {result.computed} computed, {result.reused} reused, "
                  f"{result.failed} failed"
                  + (f", {skipped} skipped (the oracle needs ground-truth associations)" if skipped else ""))
    console.print(f"table: {result.folder / 'cells.parquet'}   report: {result.folder / 'report' / 'index.html'}")
