"""What every stage does around its work: a temporary output folder renamed at the end (under a lock,
never over an input, cleaned up after an interrupt or a killed writer), `manifest.json` and `config.yaml`
beside the artifacts, no overwrite without force, and the provenance check of what a stage reads (the
inputs its manifest hashed are unchanged, and a --log is the log it was made from).
The output folders themselves (temporary, renamed, locked) are `npslam_cli.output_folders`."""

from __future__ import annotations

import hashlib
import os
import re
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from npslam_cli import __version__
from npslam_cli.config import NpslamConfig, config_data
from npslam_cli.errors import InputError, StaleInputError, StaleInputWarning
from npslam_cli.io.artifacts import LOG_FILES, read_json, write_json
from npslam_cli.output_folders import (  # noqa: F401 (their public path is npslam_cli.stage)
    check_output,
    output_folder,
    output_lock,
    stale_temporaries,
    write_atomic,
    write_failure,
    writing,
)


def sha256(path: Path) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def recorded_path(path: Path, folder: Path) -> str:
    """A path as `folder`'s manifest records it: relative to `folder` when it lies beside it (under
    the same parent: `runs/sim` for `runs/np`, or `log/` inside a run folder), so the record stays
    true when the temporary output folder is renamed into place or the whole tree is moved;
    absolute otherwise."""
    p, f = Path(os.path.abspath(path)), Path(os.path.abspath(folder))
    return os.path.relpath(p, f) if p.is_relative_to(f.parent) else str(p)


def resolve_recorded(value: str, folder: Path) -> Path:
    """The path a manifest in `folder` recorded (see `recorded_path`)."""
    p = Path(value)
    return p if p.is_absolute() else Path(os.path.normpath(Path(folder) / p))


# what `npslam export` writes into a map folder by default: derived from its artifacts, not one of them
EXPORTED = re.compile(r"objects\.(csv|json|ply|mcap|ellipsoids\.ply)")


def input_hashes(paths: list[Path], folder: Path) -> dict[str, str]:
    """sha256 of every file under the given files or folders (manifest `inputs`, keyed by recorded path), but a
    folder's own manifest.json, config.yaml and timing.json (wall times, which differ between reruns) and its
    exports (`EXPORTED`: exporting a map, or deleting the export, changes nothing a later stage made from it)."""
    out: dict[str, str] = {}
    for p in paths:
        p = Path(p)
        files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
        for f in files:
            if f.parent == p and (f.name in ("manifest.json", "config.yaml", "timing.json") or EXPORTED.fullmatch(f.name)):
                continue
            out[recorded_path(f, folder)] = sha256(f)
    return out


def write_manifest(folder: Path, stage: str, inputs: list[Path], config: NpslamConfig,
                   log: Path | None = None, sections: Iterable[str] | None = None) -> None:
    """manifest.json (stage, version, inputs with sha256, resolved config) and config.yaml: both hold the
    config's `sections` (the ones the stage reads; default: every section), file settings relative to `folder`
    (`config.config_data`; the temporary folder lies beside the output, so they hold after its rename)."""
    outputs = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    data = config_data(config, sections, folder)
    manifest = {
        "stage": stage,
        "npslam_version": __version__,
        "inputs": input_hashes(inputs, folder),
        "config": data,
        "outputs": outputs,
    }
    if log is not None:
        manifest["log"] = recorded_path(log, folder)
    write_json(manifest, folder / "manifest.json", "manifest")
    (folder / "config.yaml").write_text(yaml.safe_dump(data, sort_keys=False))


# what the stages read from a measurement log: the files whose content ties an output to its log
# (ground_truth/trajectory.tum is not: it repeats ground_truth/poses.parquet for evo, and is hashed with the
# rest of the log folder among an output's inputs)
LOG_READ = (*LOG_FILES, "ground_truth/poses.parquet", "ground_truth/objects.parquet")


def read_manifest(folder: Path) -> dict[str, Any] | None:
    """A folder's manifest.json (validated: a known stage), or None when it has none."""
    path = Path(folder) / "manifest.json"
    return read_json(path, "manifest") if path.is_file() else None


def changed_inputs(folder: Path) -> list[Path]:
    """The inputs recorded in `folder`'s manifest that changed since: another sha256, or removed from a
    folder that is still there (inputs whose folder went too, e.g. a tree moved without them, are not
    counted: the stage reading them says so)."""
    meta = read_manifest(folder)
    if meta is None:
        return []
    changed = []
    for key, digest in meta["inputs"].items():
        p = resolve_recorded(str(key), Path(folder))
        if p.is_file():
            if sha256(p) != digest:
                changed.append(p)
        elif p.parent.is_dir():
            changed.append(p)
    return changed


def upstream_inputs(folder: Path) -> list[Path]:
    """Every input `folder`'s manifest records (each file it hashed, and its measurement log), and theirs in turn
    (an optimize output's fbf-init, the fbf-init's log, ...), with the stage folders they lie in (their
    manifest.json and config.yaml too): what no command may replace or write into, --force or not."""
    found: set[Path] = set()
    todo, seen = [Path(folder)], set()
    while todo:
        f = todo.pop()
        key = Path(os.path.realpath(f))
        if key in seen:
            continue
        seen.add(key)
        meta = read_manifest(f) if f.is_dir() else None
        if meta is None:
            continue
        if f != Path(folder):
            found.add(f)
        recorded = [resolve_recorded(str(k), f) for k in meta["inputs"]]
        if "log" in meta:
            recorded.append(resolve_recorded(str(meta["log"]), f))
        for p in recorded:
            found.add(p)
            todo.append(p if p.is_dir() else p.parent)  # the stage folder the input lies in has a manifest too
    return sorted(found)


def check_provenance(folder: Path, allow_stale: bool = False) -> None:
    """Stop (StaleInputError) when an input of the artifact in `folder` changed since it was made; with
    `allow_stale`, a StaleInputWarning instead."""
    changed = changed_inputs(folder)
    if not changed:
        return
    meta = read_manifest(folder) or {}
    stage = meta.get("stage", "the stage")
    what = "was removed" if not changed[0].exists() else "changed"
    more = f" (and {len(changed) - 1} more input(s))" if len(changed) > 1 else ""
    msg = f"its input {changed[0]}{more} {what} since {stage} made it"
    if allow_stale:
        warnings.warn(f"{folder}: {msg}; using it anyway (--allow-stale)", StaleInputWarning, stacklevel=2)
        return
    raise StaleInputError(folder, f"{msg}: rerun {stage} (or pass --allow-stale to use it anyway)")


def check_same_log(log_dir: Path, folder: Path) -> None:
    """Stop when `log_dir` is not the measurement log `folder` was made from (by the sha256 of the files
    the stages read; a copy of the log is the same log)."""
    meta = read_manifest(folder)
    if meta is None or "log" not in meta:
        return
    rec = resolve_recorded(str(meta["log"]), Path(folder))
    if os.path.realpath(rec) == os.path.realpath(log_dir):
        return
    expected: dict[str, str] = {}
    for key, digest in meta["inputs"].items():
        p = resolve_recorded(str(key), Path(folder))
        if p == rec:
            expected[rec.name] = digest
        elif p.is_relative_to(rec) and p.relative_to(rec).as_posix() in LOG_READ:
            expected[p.relative_to(rec).as_posix()] = digest
    log_dir = Path(log_dir)
    for rel, digest in sorted(expected.items()):
        f = log_dir if log_dir.is_file() and rel == rec.name else log_dir / rel
        if not f.is_file() or sha256(f) != digest:
            raise InputError(log_dir, f"not the measurement log {folder} was made from ({rel} differs from {rec}'s): "
                             "pass that log, or no --log to use the one recorded")
