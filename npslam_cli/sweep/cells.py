"""One cell on a worker: its log and fbf-init made once (`make_log`, `make_fbf`), fbf-init -> optimize ->
metrics written atomically into the cell's folder (`run_cell`), and a finished cell read back only when
its files hash as recorded (`read_cell`)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd

from npslam_cli.config import NpslamConfig, validate_config
from npslam_cli.errors import NpslamError
from npslam_cli.sweep.cell_keys import CELL_SECTIONS
from npslam_cli.sweep.planning import Cell, FbfJob, LogJob

CELL_FILE = "cell.json"


# the metrics that count (with the n_* ones): integers in cells.parquet
COUNTS = ("seed", "matched", "iterations", "count_error", "false_objects", "missed_objects", "entry", "ate_poses")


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
