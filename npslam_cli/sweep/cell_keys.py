"""What a cell's result depends on, as hashes: its log's content or simulation, the resolved settings a
cell reads (only those a method reads, `METHOD_SETTINGS`), npslam's code and the versions of the
libraries that compute (`cell_key`, `code_digest`), and the hash of a finished folder."""

from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from pathlib import Path
from typing import Any

from npslam_cli.config import NpslamConfig, _merge

# the optimize settings fbf-init reads (tests/test_sweep.py checks that the others leave its output unchanged):
# one fbf-init serves every method and grid point that agree on these
FBF_SETTINGS = ("noise", "alpha_false", "alpha_class", "soft_counts")


# the optimize settings a method's map depends on, for the methods that read few (prepare's noise and p_detect, the
# class prior): its cells over a grid of other settings are one cell, computed once (a method not named: all)
METHOD_SETTINGS: dict[str, tuple[str, ...]] = {"ol": (*FBF_SETTINGS, "p_detect")}


# the sections a cell's result depends on (simulate only through its log, which is hashed on its own)
CELL_SECTIONS = ("optimize", "report")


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
    root = Path(__file__).resolve().parents[1]  # npslam_cli/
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


def cell_key(log_key: str, cfg: NpslamConfig) -> str:
    """The cache key of a cell: its log's content (or simulation) hash, the resolved sections a cell reads, the
    code (`code_digest`)."""
    sections = {s: getattr(cfg, s).model_dump(mode="json") for s in CELL_SECTIONS}
    reads = METHOD_SETTINGS.get(cfg.optimize.method)
    if reads is not None:
        sections["optimize"] = {k: v for k, v in sections["optimize"].items() if k in (*reads, "method")}
    return _digest({"log": log_key, "code": code_digest(), **sections})
