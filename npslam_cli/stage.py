"""What every stage does around its work: a temporary output folder renamed at the end,
`manifest.json` and `config.yaml` beside the artifacts, and no overwrite without force."""

from __future__ import annotations

import hashlib
import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from npslam_cli import __version__
from npslam_cli.artifacts import write_json
from npslam_cli.config import NpslamConfig, dump_config
from npslam_cli.errors import OutputExistsError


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


def input_hashes(paths: list[Path], folder: Path) -> dict[str, str]:
    """sha256 of every file under the given files or folders (manifest `inputs`, keyed by recorded path)."""
    out: dict[str, str] = {}
    for p in paths:
        p = Path(p)
        files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
        for f in files:
            if f.name in ("manifest.json", "config.yaml") and f.parent == p:
                continue
            out[recorded_path(f, folder)] = sha256(f)
    return out


@contextmanager
def output_folder(out: Path, force: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside `out`; rename it to `out` only when the block succeeds."""
    out = Path(out)
    if out.exists() and not force:
        raise OutputExistsError(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


def write_manifest(folder: Path, stage: str, inputs: list[Path], config: NpslamConfig,
                   log: Path | None = None) -> None:
    """manifest.json (stage, version, inputs with sha256, resolved config) and config.yaml."""
    outputs = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    manifest = {
        "stage": stage,
        "npslam_version": __version__,
        "inputs": input_hashes(inputs, folder),
        "config": config.model_dump(mode="json"),
        "outputs": outputs,
    }
    if log is not None:
        manifest["log"] = recorded_path(log, folder)
    write_json(manifest, folder / "manifest.json", "manifest")
    (folder / "config.yaml").write_text(dump_config(config))
