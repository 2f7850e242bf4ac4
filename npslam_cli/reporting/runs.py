"""The runs a report is made of: the map folders given (optimize or fbf-init outputs, or a run folder of them),
the measurement log they were made from, and the fbf-init output Figure 2 draws (`collect_runs`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from npslam_cli.config import METHOD_NAMES
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import MapResult, MeasurementLog, read_json, read_map
from npslam_cli.stage import read_manifest, resolve_recorded


@dataclass
class Report:
    """What `report` computed and wrote."""

    log: MeasurementLog
    results: dict[str, MapResult]
    metrics: dict[str, dict[str, Any]]
    figures: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)


def _stage_of(folder: Path) -> dict[str, Any]:
    manifest = folder / "manifest.json"
    if not manifest.exists():
        raise InputError(folder, "no manifest.json (expected an npslam optimize, fbf-init or run output)")
    return read_json(manifest, "manifest")


def collect_runs(paths: list[Path]) -> tuple[dict[str, MapResult], Path | None]:
    """The map results named by method (folder name added on a clash), and the log they share."""
    found: list[tuple[str, Path]] = []
    for p in map(Path, paths):
        meta = _stage_of(p)
        if meta["stage"] == "run":
            subs = sorted(p.glob("optimize-*"))
            if not subs:
                raise InputError(p, "an npslam run folder without optimize-* results")
            named = [(str(_stage_of(s)["config"]["optimize"]["method"]), s) for s in subs]
            order = list(METHOD_NAMES)
            found += sorted(named, key=lambda ns: order.index(ns[0]) if ns[0] in order else len(order))
        elif meta["stage"] == "optimize":
            found.append((str(meta["config"]["optimize"]["method"]), p))
        elif meta["stage"] == "fbf-init":
            found.append(("fbf", p))
        else:
            raise InputError(p, f"a {meta['stage']} output, not a run (pass optimize, fbf-init or run outputs)")
    results: dict[str, MapResult] = {}
    logs: set[str] = set()
    for name, folder in found:
        key = name if name not in results else f"{name} ({folder.name})"
        results[key] = read_map(folder)
        log = _stage_of(folder).get("log")
        if log is not None:
            logs.add(str(resolve_recorded(str(log), folder).resolve()))
    if len(logs) > 1:
        raise InputError(paths[0], f"the runs come from different logs ({', '.join(sorted(logs))}): report one log at a time")
    return results, Path(logs.pop()) if logs else None


def map_folders(runs: list[Path]) -> list[Path]:
    """The map folders `report` reads: each run, a `run` folder standing for its optimize-* results."""
    out: list[Path] = []
    for p in runs:
        meta = read_manifest(p) if Path(p).is_dir() else None
        out += sorted(Path(p).glob("optimize-*")) if meta is not None and meta["stage"] == "run" else [Path(p)]
    return out


def recorded_logs(folders: list[Path]) -> list[Path]:
    """The measurement logs these map folders' manifests name."""
    logs = []
    for f in folders:
        meta = read_manifest(f) if f.is_dir() else None
        if meta is not None and "log" in meta:
            logs.append(resolve_recorded(str(meta["log"]), f))
    return logs


def _manifest(folder: Path) -> dict[str, Any] | None:
    """A folder's manifest, or None when it has none or an unreadable one (`collect_runs` says why, for a run)."""
    try:
        return read_manifest(folder) if folder.is_dir() else None
    except InputError:
        return None


def fbf_init_of(folders: list[Path]) -> Path | None:
    """The fbf-init output among these map folders, else the one the first optimize output started from (a
    folder among its manifest's inputs) if it is still there."""
    metas = [(f, _manifest(f)) for f in folders]
    for f, meta in metas:
        if meta is not None and meta["stage"] == "fbf-init":
            return f
    for f, meta in metas:
        if meta is None or meta["stage"] != "optimize":
            continue
        for parent in dict.fromkeys(resolve_recorded(str(k), f).parent for k in meta["inputs"]):
            init = _manifest(parent)
            if init is not None and init["stage"] == "fbf-init":
                return parent
    return None
