"""The Python API for notebooks: the stages on in-memory artifacts, writing only when asked.

    import npslam_cli as npslam
    log = npslam.simulate(preset="aliasing", seed=1)
    init = npslam.fbf_init(log)
    maps = {m: npslam.optimize(log, init, method=m) for m in ("np-graph", "oracle")}
    print(npslam.report(log, maps)["np-graph"]["ate_rmse"])

Settings are the config's (`npslam config --dump`): keyword arguments of the stage's own section
(`simulate.*` for simulate, `optimize.*` for fbf_init and optimize, `report.*` for report), or a
whole `config=NpslamConfig(...)`. The CLI's stages are `npslam_cli.pipeline`; these functions
are the same computations without the folders.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from npslam_cli.config import NpslamConfig, validate_config
from npslam_cli.errors import InputError, UsageError
from npslam_cli.io.artifacts import MapResult, MeasurementLog, log_digest


def _cfg(config: NpslamConfig | None, section: str, settings: dict[str, Any], where: str) -> NpslamConfig:
    """The config of a call: `config` (or the defaults) with the keyword `settings` of `section`, checked as the
    CLI checks --set (a ConfigError naming the setting, with the hint of a close name)."""
    if config is not None and not isinstance(config, NpslamConfig):
        raise UsageError(f"npslam.{where}: config must be an NpslamConfig, not {type(config).__name__}")
    cfg = config or NpslamConfig()
    if not settings:
        return cfg
    data = cfg.model_dump(exclude_unset=True)  # unset keys stay unset, so a preset's own defaults apply
    data[section] = {**data.get(section, {}), **settings}
    return validate_config(data, f"npslam.{where}")


def _checked_log(log: Any, where: str) -> MeasurementLog:
    """`log`, checked as a log folder's reader checks it (unit quaternions, covariances, labels, dataset.json...)."""
    from npslam_cli.io.checks import check_log

    if not isinstance(log, MeasurementLog):
        raise UsageError(f"npslam.{where}: log must be a MeasurementLog (npslam.load(folder) reads one), "
                         f"not {type(log).__name__}")
    return check_log(log, Path("log"))


def _of_log(result: Any, digest: str, what: str, where: str) -> MapResult:
    """`result`, a map made from the log of `digest` (or one whose log is not known: read from a folder)."""
    if not isinstance(result, MapResult):
        raise UsageError(f"npslam.{where}: {what} must be a MapResult (what fbf_init or optimize return), "
                         f"not {type(result).__name__}")
    if result.log_digest is not None and result.log_digest != digest:
        raise InputError(what, "made from another measurement log than this one: pass the log it was made from")
    return result


def simulate(config: NpslamConfig | None = None, **settings: Any) -> MeasurementLog:
    """A simulated measurement log, with ground truth, as `npslam simulate` makes it (nothing written).

    `settings` are the simulate section's (`npslam config --dump`): preset (paper, hard, aliasing, tiles, mu2016),
    seed, tiles, n_poses, the noise sigmas...; `config` a whole NpslamConfig under them.

    Example: `log = npslam.simulate(preset="aliasing", seed=1)`; `log` shows its frames, measurements and classes.
    """
    from npslam_cli.sources.simulate import simulate as run

    return run(_cfg(config, "simulate", settings, "simulate").simulate)


def load(folder: Path | str) -> MeasurementLog:
    """A measurement log from a folder (simulate, detect-ingest or import output, or `save`'s), or a dataset npslam
    reads (`../shared/data/mu2016_stata_objects`), checked as `npslam fbf-init` checks it.

    Example: `log = npslam.load("runs/sim")`
    """
    from npslam_cli.pipeline import load_log

    return load_log(Path(folder))


def import_detections(detections: Path | str, trajectory: Path | str, groundtruth: Path | str | None = None,
                      config: NpslamConfig | None = None, **settings: Any) -> MeasurementLog:
    """A measurement log from your own 3D detections and trajectory, as `npslam import` makes it (nothing written).

    `detections`: a CSV/Parquet table stamp, label, score, x, y, z (sensor frame) and optionally cov; `trajectory`
    and `groundtruth`: TUM, KITTI, EuRoC, or a ROS 1 bag / rosbag2 folder / MCAP (with `trajectory_topic`). `settings`
    are the imports section's (sensor_to_body, frame_id, sync_tolerance, meas_sigma, ...).

    Example: `log = npslam.import_detections("dets.csv", "odom.tum", sensor_to_body=(0.1, 0, 0.3, 0, 0, 0, 1))`
    """
    from npslam_cli.io.checks import check_log
    from npslam_cli.sources.table_import import import_log

    cfg = _cfg(config, "imports", settings, "import_detections")
    res = import_log(Path(detections), Path(trajectory), cfg.imports, Path(groundtruth) if groundtruth is not None else None)
    return check_log(res.log, Path(detections))


def fbf_init(log: MeasurementLog, config: NpslamConfig | None = None, **settings: Any) -> MapResult:
    """The frame-by-frame initialization, as `npslam fbf-init`: dead-reckoned poses and one object per detection.

    `settings` are the optimize section's (its noise and class prior are read here).

    Example: `init = npslam.fbf_init(log)`; `init` shows its method, objects and classes.
    """
    from npslam_cli.core.optimize import prepare, run_ol, with_placement

    cfg = _cfg(config, "optimize", settings, "fbf_init")
    log = _checked_log(log, "fbf_init")
    p = prepare(log, cfg.optimize)
    result = with_placement(p, run_ol(p, p.odometry, cfg.optimize))
    result.log_digest = log_digest(log)
    result.config = cfg.optimize.model_dump(mode="json")
    return result


def optimize(log: MeasurementLog, init: MapResult | None = None, method: str = "np-graph",
             config: NpslamConfig | None = None, **settings: Any) -> MapResult:
    """One method's map, as `npslam optimize`: np-graph (the paper's) or a baseline (ol, r-slam, nn, mu2016, oracle).

    It starts from `init`'s poses (default: the log's dead reckoning, as fbf_init gives); `settings` are the
    optimize section's (tau, dp_concentration, max_iters, ...).

    Example: `maps = {m: npslam.optimize(log, init, method=m) for m in ("np-graph", "oracle")}`
    """
    from npslam_cli.core.optimize import optimize as run

    cfg = _cfg(config, "optimize", {**settings, "method": method}, "optimize")
    log = _checked_log(log, "optimize")
    digest = log_digest(log)
    poses = _of_log(init, digest, "init", "optimize").poses if init is not None else log.odometry
    result = run(log, poses, cfg.optimize)
    result.log_digest = digest
    result.config = cfg.optimize.model_dump(mode="json")
    return result


def report(log: MeasurementLog, results: dict[str, MapResult], out: Path | str | None = None,
           config: NpslamConfig | None = None, **settings: Any) -> dict[str, dict[str, Any]]:
    """Every metric per method (evo's ATE and RPE, objects matched, ARI...), as `npslam report` computes them.

    With `out`, also the report folder (figures, report.html, map.mcap, evo's archives and plots); `settings` are
    the report section's (align, match_gate, rpe_delta, rpe_unit).

    Example: `npslam.report(log, maps)["np-graph"]["ate_rmse"]`
    """
    cfg = _cfg(config, "report", settings, "report")
    log = _checked_log(log, "report")
    if not isinstance(results, dict):
        raise UsageError(f"npslam.report: results must be a dict of name -> MapResult, not {type(results).__name__}")
    digest = log_digest(log)
    for name, res in results.items():
        _of_log(res, digest, f"results[{name!r}]", "report")
    if out is None:
        from npslam_cli.reporting.metrics import evaluate

        r = cfg.report
        return {name: evaluate(res, log, r.match_gate, r.rpe_delta, r.align, r.rpe_unit) for name, res in results.items()}
    from npslam_cli.reporting.pages import build_report
    from npslam_cli.stage import output_folder

    with output_folder(Path(out), False) as tmp:
        rep = build_report(cfg, log, results, tmp)
    return rep.metrics


def save(artifact: MeasurementLog | MapResult, folder: Path | str, force: bool = False,
         log: MeasurementLog | Path | str | None = None) -> Path:
    """Write a log or a map as the CLI's stages do (atomically; an existing folder needs `force`).

    A map gets a manifest.json and config.yaml as `npslam optimize` writes them (its method and the settings it was
    made with, and the measurement log it came from: `log`, a folder or a log read from one, default the map's own
    when it was loaded), so `npslam report` and `npslam export` take the folder with the right method.

    Example: `npslam.save(log, "runs/log")`, then `npslam.save(maps["np-graph"], "runs/np", log="runs/log")`
    """
    from npslam_cli.io.artifacts import write_log, write_map
    from npslam_cli.stage import output_folder, write_manifest

    source = log.source if isinstance(log, MeasurementLog) else Path(log) if log is not None else None
    if isinstance(artifact, MapResult) and isinstance(log, MeasurementLog) and source is None:
        from npslam_cli.errors import ConfigError

        raise ConfigError("the log has no folder: save it first (npslam.save(log, FOLDER)) and pass that folder")
    with output_folder(Path(folder), force, [source] if source is not None else []) as tmp:
        if isinstance(artifact, MeasurementLog):
            write_log(artifact, tmp)
        else:
            write_map(artifact, tmp)
            cfg = NpslamConfig.model_validate({"optimize": {**(artifact.config or {}), "method": artifact.method}})
            write_manifest(tmp, "optimize", [source] if source is not None else [], cfg, log=source, sections=("optimize",))
    return Path(folder)
