"""The stages as plain typed functions: each reads artifacts from folders and writes a folder.

No CLI here: tests and notebooks call these directly; `npslam_cli.cli` is a thin layer over them.
A solver failure is explained by `npslam_cli.solver_errors`."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from npslam_cli.config import IngestConfig, NpslamConfig, OptimizeConfig
from npslam_cli.core.optimize import optimize, prepare, run_ol, with_placement
from npslam_cli.errors import ConfigError, InputError, MethodError
from npslam_cli.io.artifacts import (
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
from npslam_cli.io.checks import check_log
from npslam_cli.progress import Progress
from npslam_cli.stage import (
    check_provenance,
    check_same_log,
    output_folder,
    resolve_recorded,
    write_manifest,
)

if TYPE_CHECKING:
    from collections.abc import Mapping

    from npslam_cli.io.mcap import FrameMedia
    from npslam_cli.reporting.pages import Report
    from npslam_cli.sources.ingest.build import IngestResult
    from npslam_cli.sources.table_import import ImportResult
from npslam_cli.solver_errors import explain_solver_error

# The config sections each stage reads: its config.yaml and manifest.json hold these and no others (run
# reads simulate only when it simulates its log).
SECTIONS: dict[str, tuple[str, ...]] = {
    "simulate": ("simulate",), "detect-ingest": ("ingest",), "import": ("imports",), "fbf-init": ("optimize",), "optimize": ("optimize",),
    "report": ("report",), "run": ("simulate", "optimize", "report", "run")}


def _sources(cfg: NpslamConfig) -> list[Path]:
    """The files a simulation reads (the authors' simulation.mat for the mu2016 preset)."""
    if cfg.simulate.preset != "mu2016":
        return []
    from npslam_cli.sources.simulate import mu2016_source

    return [mu2016_source(cfg.simulate)]


def gt_alignment(poses: Any, log: MeasurementLog) -> Any:
    """The 4x4 taking `poses`' frame to the ground truth's, as the report aligns by default (`report.align`
    always, which these stages do not read): the MCAPs tie their ground_truth frame to map by it. None
    without ground truth or when nothing can be aligned (no stamps in common)."""
    if log.gt_poses is None:
        return None
    from evo import EvoException

    from npslam_cli.config import ReportConfig
    from npslam_cli.reporting.metrics import alignment

    try:
        return alignment(poses, log.gt_poses, ReportConfig().align, log.planar)[1]
    except EvoException:
        return None


def _measurement_mcap(log: MeasurementLog, path: Path, media: Mapping[int, FrameMedia] | None = None) -> None:
    """measurements.mcap of a log, its ground truth tied by `gt_alignment` (MCAP's writers imported here: a
    stage that writes no viewer file does not load them)."""
    from npslam_cli.io.mcap import write_measurement_mcap

    write_measurement_mcap(log, path, media, gt_alignment(log.odometry, log))


def _map_mcap(result: MapResult, log: MeasurementLog, path: Path) -> None:
    """map.mcap of a map (its writers imported here, as `_measurement_mcap`'s)."""
    from npslam_cli.io.mcap import write_map_mcap

    write_map_mcap(result, log, path, gt_alignment(result.poses, log))


def simulate(cfg: NpslamConfig, out: Path, force: bool = False, viewer: bool = True) -> MeasurementLog:
    """`npslam simulate`: the paper's simulation as a measurement log with ground truth (`viewer`: with
    measurements.mcap)."""
    from npslam_cli.sources.simulate import simulate as run_simulation

    inputs = _sources(cfg)
    with output_folder(out, force, inputs) as tmp:
        log = run_simulation(cfg.simulate)
        if log.measurements.empty:
            raise ConfigError("simulate: the scene gives no measurements (raise simulate.max_range, fov_deg or p_detect)")
        log = check_log(log, inputs[0] if inputs else Path(out))
        write_log(log, tmp)
        if viewer:
            _measurement_mcap(log, tmp / "measurements.mcap")
        write_manifest(tmp, "simulate", inputs, cfg, sections=SECTIONS["simulate"])
    return log


def detect_ingest(cfg: NpslamConfig, dataset: Path, out: Path, detections: Path | None = None,
                  intrinsics: str | None = None, groundtruth: Path | None = None, force: bool = False,
                  progress: Progress | None = None, groundtruth_objects: Path | None = None) -> IngestResult:
    """`npslam detect-ingest`: an RGB-D recording and its 2D detections to a measurement log, with
    measurements.mcap (each frame's image, boxes and point clouds). The files given here replace the
    `ingest` settings of those names; config.yaml records every one (relative to the output folder), so
    `npslam detect-ingest DATASET OUT2 -c OUT/config.yaml` repeats the ingest."""
    from npslam_cli.sources.ingest.build import ingest
    from npslam_cli.sources.ingest.media import frame_media

    given = {"detections": detections, "intrinsics": intrinsics, "groundtruth": groundtruth,
             "groundtruth_objects": groundtruth_objects}
    cfg = cfg.model_copy(update={"ingest": cfg.ingest.model_copy(
        update={k: str(v) for k, v in given.items() if v is not None})})
    inputs = [Path(dataset)] + ingest_files(cfg.ingest)
    with output_folder(out, force, inputs) as tmp:
        res = ingest(dataset, cfg.ingest, progress=progress)
        res.log = check_log(res.log, Path(dataset))
        media = frame_media(res)
        write_log(res.log, tmp)
        _measurement_mcap(res.log, tmp / "measurements.mcap", media)
        write_json(res.summary, tmp / "ingest_summary.json")
        write_json(res.timing, tmp / "timing.json")  # wall times: beside the result, never hashed
        if cfg.ingest.detector is not None and res.detections is not None and res.recording is not None:
            from npslam_cli.sources.ingest.detections import class_names
            from npslam_cli.sources.ingest.detector import coco_results, sha256

            # the boxes beside the log: `--detections OUT/detections.json` repeats the ingest without the model
            names = class_names(cfg.ingest.classes, "table")
            write_json(coco_results(res.detections, names, [f.name for f in res.recording.frames]),
                       tmp / "detections.json")
            cfg = cfg.model_copy(update={"ingest": cfg.ingest.model_copy(
                update={"detector_sha256": sha256(Path(cfg.ingest.detector))})})
        write_manifest(tmp, "detect-ingest", inputs, cfg, sections=SECTIONS["detect-ingest"])
    return res


def import_detections(cfg: NpslamConfig, detections: Path, trajectory: Path, out: Path, groundtruth: Path | None = None,
                      force: bool = False) -> ImportResult:
    """`npslam import`: a 3D detection table and a trajectory to a measurement log (`sources.table_import`), with
    measurements.mcap and import_summary.json; the files are the manifest's inputs, the `imports` settings its config."""
    from npslam_cli.sources.table_import import import_log

    inputs = [Path(detections), Path(trajectory)] + ([Path(groundtruth)] if groundtruth is not None else [])
    with output_folder(out, force, inputs) as tmp:
        res = import_log(detections, trajectory, cfg.imports, groundtruth)
        res.log = check_log(res.log, Path(detections))
        write_log(res.log, tmp)
        _measurement_mcap(res.log, tmp / "measurements.mcap")
        write_json(res.summary, tmp / "import_summary.json")
        write_manifest(tmp, "import", inputs, cfg, sections=SECTIONS["import"])
    return res


def ingest_files(cfg: IngestConfig) -> list[Path]:
    """The files the ingest settings name (detections, intrinsics, ground truth, its objects, an odometry
    trajectory, class names) that exist: inputs of the stage, hashed in its manifest."""
    from npslam_cli.config import names_file

    out = []
    for key, keywords in IngestConfig.FILE_SETTINGS.items():
        value = getattr(cfg, key)
        if value is not None and names_file(value, keywords) and Path(value).exists():
            out.append(Path(value))
    return out


def load_log(folder: Path) -> MeasurementLog:
    """A measurement log from a folder written by simulate/detect-ingest, or a registered dataset."""
    folder = Path(folder)
    if folder.is_dir() and all((folder / f).exists() for f in LOG_FILES[:1]):
        return read_log(folder)
    from npslam_cli.sources.datasets import load_dataset

    return check_log(load_dataset(folder), folder)


def fbf_init(cfg: NpslamConfig, log_dir: Path, out: Path, force: bool = False, viewer: bool = True) -> MapResult:
    """`npslam fbf-init`: dead-reckoned poses and one object per detection (`viewer`: with map.mcap)."""
    with output_folder(out, force, [Path(log_dir)]) as tmp:
        log = load_log(log_dir)
        p = prepare(log, cfg.optimize)
        result = with_placement(p, run_ol(p, p.odometry, cfg.optimize))
        write_map(result, tmp)
        if viewer:
            _map_mcap(result, log, tmp / "map.mcap")
        write_manifest(tmp, "fbf-init", [Path(log_dir)], cfg, log=Path(log_dir), sections=SECTIONS["fbf-init"])
    return result


def _log_of(init_dir: Path) -> Path:
    if not Path(init_dir).is_dir():
        raise InputError(Path(init_dir), "not a folder (expected an fbf-init or optimize output)")
    manifest = read_json(Path(init_dir) / "manifest.json", "manifest")
    if "log" not in manifest:
        raise InputError(Path(init_dir) / "manifest.json", "no 'log' entry: pass --log")
    return resolve_recorded(str(manifest["log"]), Path(init_dir))


def optimize_run(cfg: NpslamConfig, init_dir: Path, out: Path, log_dir: Path | None = None,
                 force: bool = False, progress: Progress | None = None, allow_stale: bool = False,
                 viewer: bool = True) -> MapResult:
    """`npslam optimize`: one method (np-graph or a baseline) from an initialization (stops when the
    initialization's inputs changed since it was made, or `log_dir` is not its log; `allow_stale`: warn;
    `viewer`: with map.mcap)."""
    log_dir = Path(log_dir) if log_dir is not None else _log_of(init_dir)
    with output_folder(out, force, [log_dir, Path(init_dir)]) as tmp:
        check_provenance(Path(init_dir), allow_stale)
        check_same_log(log_dir, Path(init_dir))
        t0 = time.perf_counter()
        log = load_log(log_dir)
        init = read_map(Path(init_dir))
        t_read = time.perf_counter() - t0
        result = solve_or_explain(log, init.poses, cfg.optimize, progress)
        t0 = time.perf_counter()
        write_map(result, tmp)
        if viewer:
            _map_mcap(result, log, tmp / "map.mcap")
        timing = dict(result.timing or {})
        timing["parts"] = {"read": round(t_read, 6), **timing.get("parts", {}), "write": round(time.perf_counter() - t0, 6)}
        write_json(timing, tmp / "timing.json")  # wall times: beside the result, never hashed
        write_manifest(tmp, "optimize", [log_dir, Path(init_dir)], cfg, log=log_dir, sections=SECTIONS["optimize"])
    result.timing = timing
    return result


def report(cfg: NpslamConfig, runs: list[Path], out: Path, log_dir: Path | None = None,
           force: bool = False, allow_stale: bool = False) -> Report:
    """`npslam report`: metrics, figures, report.html/md and map.mcap from one or more runs of one log
    (stops when a run's inputs changed since it was made, or `log_dir` is not the runs' log). Figure 2 is
    the fbf-init output among the runs, or the one they started from: report runs no solver."""
    from npslam_cli.reporting.pages import build_report, collect_runs, fbf_init_of, map_folders, recorded_logs

    runs = [Path(r) for r in runs]
    folders = map_folders(runs)
    init_dir = fbf_init_of(folders)  # its files are inputs of the optimize run, so that run's provenance covers them
    fbf_dirs = [init_dir] if init_dir is not None and init_dir not in runs else []
    inputs = runs + fbf_dirs + recorded_logs(folders) + ([Path(log_dir)] if log_dir is not None else [])
    with output_folder(out, force, inputs) as tmp:
        results, shared_log = collect_runs(runs)
        for f in folders:
            check_provenance(f, allow_stale)
        src = Path(log_dir) if log_dir is not None else shared_log
        if src is None:
            raise InputError(Path(runs[0]), "the runs do not name their measurement log: pass --log")
        if not Path(src).exists():
            raise InputError(Path(src), "the runs' measurement log is not there any more: pass --log")
        if log_dir is not None:
            for f in folders:
                check_same_log(Path(log_dir), f)
        log = load_log(src)
        fbf = read_map(init_dir) if init_dir is not None and "fbf" not in results else None
        rep = build_report(cfg, log, results, tmp, fbf)
        write_manifest(tmp, "report", runs + fbf_dirs, cfg, log=Path(src), sections=SECTIONS["report"])
    return rep


@dataclass
class RunSummary:
    log: MeasurementLog
    results: dict[str, MapResult]
    metrics: dict[str, dict[str, Any]]
    report: Report


def run(cfg: NpslamConfig, out: Path, log_dir: Path | None = None, methods: Sequence[str] | None = None,
        force: bool = False, progress: Progress | None = None, viewer: bool = True) -> RunSummary:
    """`npslam run`: [simulate] -> fbf-init -> optimize (each of `run.methods`, or `methods`) -> report, under
    one folder (`viewer`: with the MCAP files)."""
    from npslam_cli.config import with_methods
    from npslam_cli.reporting.pages import build_report

    if methods is not None:
        cfg = with_methods(cfg, list(methods))
    with output_folder(out, force, [Path(log_dir)] if log_dir is not None else _sources(cfg)) as tmp:
        if log_dir is None:
            log = simulate(cfg, tmp / "log", viewer=viewer)
            src = tmp / "log"
        else:
            log = load_log(log_dir)
            src = Path(log_dir)
        no_truth = "oracle" in cfg.run.methods and "gt_object" not in log.measurements.columns
        if no_truth and (methods is not None or "methods" in cfg.run.model_fields_set):
            raise MethodError(f"{log_dir}: the oracle needs a log with a gt_object column (true object of each "
                              "measurement): drop it from --methods")
        init = fbf_init(cfg, src, tmp / "fbf", viewer=viewer)
        results: dict[str, MapResult] = {}
        for m in cfg.run.methods:
            if m == "oracle" and no_truth:  # of every method (the default): the ones the log allows, and say so
                continue
            mcfg = cfg.model_copy(update={"optimize": cfg.optimize.model_copy(update={"method": m})})
            results[m] = optimize_run(mcfg, tmp / "fbf", tmp / f"optimize-{m}", log_dir=src, progress=progress,
                                      viewer=viewer)
        (tmp / "report").mkdir()
        rep = build_report(cfg, log, results, tmp / "report", init, viewer=viewer)
        if no_truth:
            rep.skipped["oracle"] = "the log has no gt_object column (true object of each measurement)"
        write_manifest(tmp / "report", "report", [tmp / f"optimize-{m}" for m in results] + [tmp / "fbf"], cfg, log=src,
                       sections=SECTIONS["report"])
        write_json({"methods": rep.metrics, "skipped": rep.skipped}, tmp / "metrics.json")
        used = [s for s in SECTIONS["run"] if s != "simulate" or log_dir is None]
        write_manifest(tmp, "run", [] if log_dir is None else [Path(log_dir)], cfg, sections=used)
    return RunSummary(log, results, rep.metrics, rep)


def solve_or_explain(log: MeasurementLog, init_poses: Any, cfg: OptimizeConfig, progress: Progress | None = None) -> MapResult:
    """`optimize`, with gtsam's "indeterminate linear system" turned into a SolverError that names the pose
    (as the log's frame) or object its factors do not determine, and why."""
    try:
        return optimize(log, init_poses, cfg, progress)
    except RuntimeError as exc:
        err = explain_solver_error(exc, log, cfg)
        if err is None:
            raise
        raise err from None
