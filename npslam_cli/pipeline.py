"""The stages as plain typed functions: each reads artifacts from folders and writes a folder.

No CLI here: tests and notebooks call these directly; `cli.py` is a thin layer over them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from npslam_cli.artifacts import (
    LOG_FILES,
    MapResult,
    MeasurementLog,
    read_json,
    read_log,
    read_map,
    write_json,
    write_log,
    write_map,
)
from npslam_cli.config import NpslamConfig
from npslam_cli.errors import InputError
from npslam_cli.mcap_io import write_map_mcap, write_measurement_mcap
from npslam_cli.optimize import METHOD_ORDER, Progress, optimize, prepare, run_ol
from npslam_cli.report import Report

if TYPE_CHECKING:
    from npslam_cli.ingest.build import IngestResult
from npslam_cli.stage import output_folder, resolve_recorded, write_manifest


def simulate(cfg: NpslamConfig, out: Path, force: bool = False) -> MeasurementLog:
    """`npslam simulate`: the paper's simulation as a measurement log with ground truth."""
    from npslam_cli.simulate import simulate as run_simulation

    log = run_simulation(cfg.simulate)
    with output_folder(out, force) as tmp:
        write_log(log, tmp)
        write_measurement_mcap(log, tmp / "measurements.mcap")
        write_manifest(tmp, "simulate", [], cfg)
    return log


def detect_ingest(cfg: NpslamConfig, dataset: Path, out: Path, detections: Path | None = None,
                  intrinsics: str | None = None, groundtruth: Path | None = None, force: bool = False,
                  progress: Callable[[str, int, int], None] | None = None) -> IngestResult:
    """`npslam detect-ingest`: an RGB-D recording and its 2D detections to a measurement log."""
    import cv2
    import numpy as np

    from npslam_cli.ingest.build import ingest
    from npslam_cli.mcap_io import FrameMedia

    res = ingest(dataset, cfg.ingest, detections, intrinsics, groundtruth, progress)
    rec = res.recording
    assert rec is not None
    by_frame: dict[int, list[int]] = {}
    for n, c in enumerate(res.centroids):
        by_frame.setdefault(c.frame, []).append(n)
    media: dict[int, FrameMedia] = {}
    for f in rec.frames:
        rgb = f.load_rgb()
        jpeg = None
        if rgb is not None:
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
            jpeg = buf.tobytes() if ok else None
        dets = by_frame.get(f.index, [])
        cs = [res.centroids[n] for n in dets]
        pts = np.concatenate([c.points for c in cs]) if cs else np.zeros((0, 3), np.float32)
        ids = np.concatenate([np.full(len(c.points), n) for n, c in zip(dets, cs, strict=True)]) if cs else np.zeros(0)
        media[f.index] = FrameMedia(jpeg, [(n, *c.box, c.label) for n, c in zip(dets, cs, strict=True)], pts, ids)
    inputs = [Path(dataset)] + [Path(p) for p in (detections, groundtruth) if p is not None]
    with output_folder(out, force) as tmp:
        write_log(res.log, tmp)
        write_measurement_mcap(res.log, tmp / "measurements.mcap", media)
        write_json(res.summary, tmp / "ingest_summary.json")
        write_manifest(tmp, "detect-ingest", inputs, cfg)
    return res


def load_log(folder: Path) -> MeasurementLog:
    """A measurement log from a folder written by simulate/detect-ingest, or a registered dataset."""
    folder = Path(folder)
    if folder.is_dir() and all((folder / f).exists() for f in LOG_FILES[:1]):
        return read_log(folder)
    from npslam_cli.datasets import load_dataset

    return load_dataset(folder)


def fbf_init(cfg: NpslamConfig, log_dir: Path, out: Path, force: bool = False) -> MapResult:
    """`npslam fbf-init`: dead-reckoned poses and one object per detection."""
    log = load_log(log_dir)
    p = prepare(log, cfg.optimize)
    result = run_ol(p, p.odometry, cfg.optimize)
    with output_folder(out, force) as tmp:
        write_map(result, tmp)
        write_map_mcap(result, list(log.dataset["classes"]), tmp / "map.mcap")
        write_manifest(tmp, "fbf-init", [Path(log_dir)], cfg, log=Path(log_dir))
    return result


def _log_of(init_dir: Path) -> Path:
    manifest = read_json(Path(init_dir) / "manifest.json", "manifest")
    if "log" not in manifest:
        raise InputError(Path(init_dir) / "manifest.json", "no 'log' entry: pass --log")
    return resolve_recorded(str(manifest["log"]), Path(init_dir))


def optimize_run(cfg: NpslamConfig, init_dir: Path, out: Path, log_dir: Path | None = None,
                 force: bool = False, progress: Progress | None = None) -> MapResult:
    """`npslam optimize`: one method (np-graph or a baseline) from an initialization."""
    log_dir = Path(log_dir) if log_dir is not None else _log_of(init_dir)
    log = load_log(log_dir)
    init = read_map(Path(init_dir))
    result = optimize(log, init.poses, cfg.optimize, progress)
    with output_folder(out, force) as tmp:
        write_map(result, tmp)
        write_map_mcap(result, list(log.dataset["classes"]), tmp / "map.mcap")
        write_manifest(tmp, "optimize", [log_dir, Path(init_dir)], cfg, log=log_dir)
    return result


def report(cfg: NpslamConfig, runs: list[Path], out: Path, log_dir: Path | None = None,
           force: bool = False) -> Report:
    """`npslam report`: metrics, figures, report.html/md and map.mcap from one or more runs of one log."""
    from npslam_cli.report import build_report, collect_runs

    results, shared_log = collect_runs(runs)
    src = Path(log_dir) if log_dir is not None else shared_log
    if src is None:
        raise InputError(Path(runs[0]), "the runs do not name their measurement log: pass --log")
    if not Path(src).exists():
        raise InputError(Path(src), "the runs' measurement log is not there any more: pass --log")
    log = load_log(src)
    with output_folder(out, force) as tmp:
        rep = build_report(cfg, log, results, tmp)
        write_manifest(tmp, "report", [Path(r) for r in runs], cfg, log=Path(src))
    return rep


@dataclass
class RunSummary:
    log: MeasurementLog
    results: dict[str, MapResult]
    metrics: dict[str, dict[str, Any]]
    report: Report


DEFAULT_METHODS = METHOD_ORDER


def run(cfg: NpslamConfig, out: Path, log_dir: Path | None = None, methods: tuple[str, ...] = DEFAULT_METHODS,
        force: bool = False, progress: Progress | None = None) -> RunSummary:
    """`npslam run`: [simulate] -> fbf-init -> optimize (each method) -> report, under one folder."""
    from npslam_cli.report import build_report

    with output_folder(out, force) as tmp:
        if log_dir is None:
            log = simulate(cfg, tmp / "log")
            src = tmp / "log"
        else:
            log = load_log(log_dir)
            src = Path(log_dir)
        fbf_init(cfg, src, tmp / "fbf")
        results: dict[str, MapResult] = {}
        for m in methods:
            if m == "oracle" and "gt_object" not in log.measurements.columns:
                continue
            mcfg = cfg.model_copy(update={"optimize": cfg.optimize.model_copy(update={"method": m})})
            results[m] = optimize_run(mcfg, tmp / "fbf", tmp / f"optimize-{m}", log_dir=src, progress=progress)
        (tmp / "report").mkdir()
        rep = build_report(cfg, log, results, tmp / "report")
        write_manifest(tmp / "report", "report", [tmp / f"optimize-{m}" for m in results], cfg, log=src)
        write_json({"methods": rep.metrics, "skipped": rep.skipped}, tmp / "metrics.json")
        write_manifest(tmp, "run", [] if log_dir is None else [Path(log_dir)], cfg)
    return RunSummary(log, results, rep.metrics, rep)
