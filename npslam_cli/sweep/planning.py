"""The cells of a spec (`plan`): every input x method x grid point, with the log it reads (a simulate input's
log is a job of its own, `LogJob`) and the fbf-init it starts from (`FbfJob`, shared by the cells that
agree on its settings); cells of a method that reads none of the grid's keys are one cell."""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from npslam_cli.config import validate_config
from npslam_cli.errors import ConfigError, InputError
from npslam_cli.sweep.cell_keys import FBF_SETTINGS, METHOD_SETTINGS, _digest, _dotted, _overlay, cell_key, code_digest, folder_hash
from npslam_cli.sweep.spec import SweepSpec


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
