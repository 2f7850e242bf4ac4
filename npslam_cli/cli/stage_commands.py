"""The stage commands, each a thin layer over `npslam_cli.pipeline`: config, simulate, detect-ingest,
import, fbf-init, optimize, report, export and run."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
import typer.core

if TYPE_CHECKING:
    pass
from npslam_cli.cli.typer_app import (
    METHODS_HELP,
    ColumnsOpt,
    ConfigOpt,
    ForceOpt,
    SetOpt,
    StaleOpt,
    ViewerOpt,
    _columns,
    _config,
    _progress,
    app,
    error_boundary,
    out_console,
)


@app.command("config")
def config_cmd(
    dump: Annotated[bool, typer.Option("--dump", help="print every setting as YAML, each with its description as a comment")] = False,
    config: ConfigOpt = None,
    sets: SetOpt = None,
) -> None:
    """The settings: --dump prints the defaults (or those --config / --set give) as a commented config.yaml.

    Example: [bold]npslam config --dump > my.yaml[/bold]  (edit, then [bold]npslam run --config my.yaml[/bold])
    """
    from npslam_cli.config import dump_config_commented

    with error_boundary():
        cfg = _config(config, sets)
        if not dump:
            from npslam_cli.errors import ConfigError

            raise ConfigError("npslam config: nothing to do: pass --dump to print the settings")
        typer.echo(dump_config_commented(cfg), nl=False)


@app.command("simulate")
def simulate_cmd(
    out: Annotated[Path, typer.Argument(metavar="OUT", help="output folder (a measurement log)")],
    seed: Annotated[int | None, typer.Option(metavar="N", help="random seed (default: 0)")] = None,
    preset: Annotated[str | None, typer.Option(metavar="PRESET",
        help="paper | hard | aliasing | tiles (K: --set simulate.tiles=K) | mu2016 (default: paper)")] = None,
    config: ConfigOpt = None,
    sets: SetOpt = None,
    force: ForceOpt = False,
    viewer: ViewerOpt = True,
) -> None:
    """The paper's simulation as a measurement log with ground truth.

    Example: [bold]npslam simulate runs/sim --seed 3 --preset hard[/bold]
    """
    from npslam_cli import pipeline
    from npslam_cli.reporting.tables import print_log_summary

    with error_boundary():
        cfg = _config(config, sets, simulate={"seed": seed, "preset": preset})
        log = pipeline.simulate(cfg, out, force, viewer=viewer)
        print_log_summary(out_console, log, out)


@app.command("detect-ingest")
def detect_ingest_cmd(
    dataset: Annotated[Path, typer.Argument(metavar="RECORDING",
                                            help="a TUM RGB-D folder, a ROS 2 .mcap, a ROS 1 .bag or a rosbag2 folder")],
    out: Annotated[Path, typer.Argument(metavar="OUT", help="output folder (a measurement log)")],
    detections: Annotated[Path | None, typer.Option(metavar="FILE",
        help="detection log: folder of per-frame .txt, COCO .json, .csv/.parquet (default: found in the recording's folder)")] = None,
    detections_format: Annotated[str | None, typer.Option(metavar="FORMAT",
        help="yolo-txt | cubeslam-txt | coco-json | table (default: detected)")] = None,
    intrinsics: Annotated[str | None, typer.Option(metavar="fx,fy,cx,cy|PRESET|FILE",
        help="fx,fy,cx,cy | tum-fr1/2/3 | YAML/JSON file (default: the recording's CameraInfo, or intrinsics.yaml beside it)")] = None,
    classes: Annotated[str | None, typer.Option(metavar="coco80|coco91|FILE",
        help="class-id names: coco80 | coco91 | a file (default: coco80)")] = None,
    label: Annotated[str | None, typer.Option(metavar="NAME", help="label for detections without a class column (default: object)")] = None,
    odometry: Annotated[str | None, typer.Option(metavar="FILE|rgbd|groundtruth|recording",
        help="TUM file | rgbd | groundtruth | recording (default: the recording's own, else rgbd)")] = None,
    groundtruth: Annotated[Path | None, typer.Option(metavar="FILE", help="TUM ground-truth trajectory (default: none)")] = None,
    groundtruth_objects: Annotated[Path | None, typer.Option(
        "--groundtruth-objects", metavar="FILE", help="ground-truth objects in the ground truth's frame: cuboid rows 'x y z yaw sx sy sz' "
        "or a CSV/Parquet table object,label,x,y,z (default: none)")] = None,
    detector: Annotated[Path | None, typer.Option(metavar="MODEL.onnx", help="ONNX detector (YOLOX / YOLOv5 / YOLOv8 head) run "
                                                 "on the colour images instead of a detection log; class names: --classes "
                                                 "(default: none)")] = None,
    fmt: Annotated[str | None, typer.Option("--format", metavar="tum|7scenes|ros2-mcap|rosbag",
                                            help="tum | 7scenes | ros2-mcap | rosbag (default: detected)")] = None,
    config: ConfigOpt = None,
    sets: SetOpt = None,
    force: ForceOpt = False,
) -> None:
    """RGB-D frames and 2D detections to object centroid measurements (open3d), with odometry.

    Example: [bold]npslam detect-ingest ../shared/data/tum_fr3_cabinet_cubeslam runs/cabinet --intrinsics tum-fr3
    --label cabinet --groundtruth ../shared/data/tum_fr3_cabinet_cubeslam/truth_cam_poses.txt[/bold]

    Again, the same: [bold]npslam detect-ingest ../shared/data/tum_fr3_cabinet_cubeslam runs/cabinet2 -c runs/cabinet/config.yaml[/bold]
    (config.yaml records every option; options given now replace its settings)
    """
    from npslam_cli import pipeline
    from npslam_cli.reporting.tables import print_ingest_summary

    with error_boundary():
        files = {"detections": detections, "intrinsics": intrinsics, "groundtruth": groundtruth,
                 "groundtruth_objects": groundtruth_objects, "detector": detector}
        cfg = _config(config, sets, ingest={"format": fmt, "detections_format": detections_format, "classes": classes,
                                            "label": label, "odometry": odometry,
                                            **{k: str(v) for k, v in files.items() if v is not None}})
        with _progress() as progress:
            res = pipeline.detect_ingest(cfg, dataset, out, force=force, progress=progress)
        print_ingest_summary(out_console, res.summary, out, res.timing)
        if "ground_truth_objects" in res.summary:
            out_console.print(f"ground truth: {res.summary['ground_truth_objects']} object(s); gt_object "
                              f"{res.summary['gt_object']}")


@app.command("import")
def import_cmd(
    detections: Annotated[Path, typer.Argument(metavar="DETECTIONS", help="3D detection table (CSV/Parquet): stamp, label, score, x, y, z "
                                               "in the sensor frame, optionally cov (9 numbers) or cov_xx..cov_zz")],
    trajectory: Annotated[Path, typer.Argument(metavar="TRAJECTORY",
        help="the body's trajectory: TUM, KITTI, EuRoC .csv, ROS 1 .bag, rosbag2 "
                                               "folder or .mcap")],
    out: Annotated[Path, typer.Argument(metavar="OUT", help="output folder (a measurement log)")],
    groundtruth: Annotated[Path | None, typer.Option(metavar="FILE",
        help="ground-truth trajectory (same formats), for ATE / RPE (default: none)")] = None,
    trajectory_format: Annotated[str | None, typer.Option(metavar="tum|kitti|euroc|bag", help="default: from the file")] = None,
    trajectory_topic: Annotated[str | None, typer.Option(metavar="TOPIC", help="the bag's pose topic (default: its only one)")] = None,
    groundtruth_format: Annotated[str | None, typer.Option(metavar="tum|kitti|euroc|bag", help="default: from the file")] = None,
    groundtruth_topic: Annotated[str | None, typer.Option(metavar="TOPIC",
        help="the ground truth bag's pose topic (default: its only one)")] = None,
    sensor_to_body: Annotated[str | None, typer.Option(metavar="x,y,z,qx,qy,qz,qw", help="T_body_sensor (default: identity)")] = None,
    frame_id: Annotated[str | None, typer.Option(metavar="NAME", help="the body frame's name (default: base_link)")] = None,
    config: ConfigOpt = None,
    sets: SetOpt = None,
    force: ForceOpt = False,
) -> None:
    """Your own 3D detections (LiDAR, stereo, any 3D detector) and odometry to a measurement log, without RGB-D.

    Example: [bold]npslam import dets.csv odom.tum runs/mylog --sensor-to-body 0.1,0,0.3,0,0,0,1[/bold], then
    [bold]npslam fbf-init runs/mylog runs/fbf[/bold] and [bold]npslam optimize runs/fbf runs/np[/bold]
    """
    from npslam_cli import pipeline
    from npslam_cli.reporting.tables import print_log_summary

    with error_boundary():
        cfg = _config(config, sets, imports={
            "trajectory_format": trajectory_format, "trajectory_topic": trajectory_topic,
            "groundtruth_format": groundtruth_format, "groundtruth_topic": groundtruth_topic,
            "sensor_to_body": sensor_to_body, "frame_id": frame_id})
        res = pipeline.import_detections(cfg, detections, trajectory, out, groundtruth, force)
        print_log_summary(out_console, res.log, out)
        out_console.print(f"trajectory: {res.summary['trajectory']}; covariance: {res.summary['covariance']}"
                          + (f"; dropped below min_score: {res.summary['dropped_low_score']}" if res.summary["dropped_low_score"] else ""))


@app.command("fbf-init")
def fbf_init_cmd(
    log: Annotated[Path, typer.Argument(metavar="LOG", help="measurement log folder (simulate / detect-ingest output) or dataset")],
    out: Annotated[Path, typer.Argument(metavar="OUT", help="output folder")],
    config: ConfigOpt = None,
    sets: SetOpt = None,
    force: ForceOpt = False,
    viewer: ViewerOpt = True,
) -> None:
    """Frame-by-frame initialization: dead reckoning, one object per detection.

    Example: [bold]npslam fbf-init runs/sim runs/sim-fbf[/bold]
    """
    from npslam_cli import pipeline
    from npslam_cli.reporting.tables import print_map_summary

    with error_boundary():
        result = pipeline.fbf_init(_config(config, sets), log, out, force, viewer=viewer)
        print_map_summary(out_console, {"fbf": result}, out)


@app.command("optimize")
def optimize_cmd(
    init: Annotated[Path, typer.Argument(metavar="INIT", help="fbf-init output folder")],
    out: Annotated[Path, typer.Argument(metavar="OUT", help="output folder")],
    method: Annotated[str | None, typer.Option(metavar="METHOD", help=f"{METHODS_HELP} (default: np-graph)")] = None,
    log: Annotated[Path | None, typer.Option(metavar="LOG", help="measurement log (default: the one fbf-init used)")] = None,
    config: ConfigOpt = None,
    sets: SetOpt = None,
    force: ForceOpt = False,
    allow_stale: StaleOpt = False,
    viewer: ViewerOpt = True,
) -> None:
    """The nonparametric pose graph (DP association + gtsam) or one of its baselines.

    Example: [bold]npslam optimize runs/sim-fbf runs/sim-np --method np-graph[/bold]
    """
    from npslam_cli import pipeline
    from npslam_cli.reporting.tables import print_map_summary

    with error_boundary():
        cfg = _config(config, sets, optimize={"method": method})
        with _progress() as progress:
            result = pipeline.optimize_run(cfg, init, out, log_dir=log, force=force, progress=progress,
                                           allow_stale=allow_stale, viewer=viewer)
        print_map_summary(out_console, {cfg.optimize.method: result}, out)


@app.command("report")
def report_cmd(
    runs: Annotated[list[Path], typer.Argument(metavar="RUN...", help="optimize / fbf-init / run output folders (one log)")],
    out: Annotated[Path, typer.Option("--out", "-o", metavar="DIR", help="output folder")] = Path("runs/report"),
    log: Annotated[Path | None, typer.Option(metavar="LOG", help="measurement log (default: the one the runs used)")] = None,
    config: ConfigOpt = None,
    sets: SetOpt = None,
    force: ForceOpt = False,
    allow_stale: StaleOpt = False,
    columns: ColumnsOpt = None,
) -> None:
    """Metrics table, the paper's figures, report.html / report.md and map.mcap from one or more runs.

    Example: [bold]npslam report runs/np runs/ol --out runs/report[/bold]
    """
    from npslam_cli import pipeline
    from npslam_cli.reporting.tables import print_metrics

    with error_boundary():
        cols = _columns(columns)
        rep = pipeline.report(_config(config, sets), runs, out, log_dir=log, force=force, allow_stale=allow_stale)
        print_metrics(out_console, rep.metrics, out, rep.skipped, cols)
        out_console.print(f"report: {out / 'report.html'}  ({len(rep.figures)} figures, map.mcap for Foxglove)")


@app.command("export")
def export_cmd(
    run: Annotated[Path, typer.Argument(metavar="RUN", help="optimize / fbf-init output folder")],
    fmt: Annotated[str | None, typer.Option("--format", "-f", metavar="FORMAT",
        help="csv | json | ply | mcap | ellipsoids (a PLY mesh of the covariances; default: --out's extension)")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", metavar="DIR", help="output file (default: RUN/objects.<format>)")] = None,
    force: Annotated[bool, typer.Option("--force", help="replace an existing file", rich_help_panel="Output")] = False,
) -> None:
    """The object map (class, position, covariance, posterior) for other tools: CSV, JSON, PLY, or MCAP
    (vision_msgs/Detection3DArray).

    Example: [bold]npslam export runs/np --format ply[/bold]  (writes runs/np/objects.ply)
    """
    from npslam_cli import export

    with error_boundary():
        path, m = export.export(run, fmt, out, force)
        out_console.print(f"exported {len(m.objects)} objects ({m.method}, frame {m.frame_id}) to {path}")


@app.command("run")
def run_cmd(
    log: Annotated[Path | None, typer.Argument(metavar="LOG",
        help="measurement log or dataset (default: simulate the paper preset)")] = None,
    out: Annotated[Path, typer.Option("--out", "-o", metavar="DIR", help="output folder")] = Path("runs/latest"),
    methods: Annotated[str | None, typer.Option(metavar="M1,M2,...", help=f"comma-separated, of {METHODS_HELP} (default: all)")] = None,
    seed: Annotated[int | None, typer.Option(metavar="N", help="simulation seed (no LOG; default: 0)")] = None,
    preset: Annotated[str | None, typer.Option(metavar="PRESET", help="simulation preset (no LOG; default: paper)")] = None,
    config: ConfigOpt = None,
    sets: SetOpt = None,
    force: ForceOpt = False,
    viewer: ViewerOpt = True,
    columns: ColumnsOpt = None,
) -> None:
    """All stages: \\[simulate] -> fbf-init -> optimize (each method) -> metrics table.

    Example: [bold]npslam run --out runs/demo[/bold]  (the paper's simulation, every method)
    """
    from npslam_cli import pipeline
    from npslam_cli.reporting.tables import print_metrics

    with error_boundary():
        if log is not None and (seed is not None or preset is not None):
            from npslam_cli.errors import ConfigError

            raise ConfigError(f"--seed and --preset choose a simulation: with the log {log} nothing is simulated "
                              "(drop them, or drop the log)")
        cols = _columns(columns)
        cfg = _config(config, sets, simulate={"seed": seed, "preset": preset}, run={"methods": methods})
        with _progress() as progress:
            summary = pipeline.run(cfg, out, log, force=force, progress=progress, viewer=viewer)
        print_metrics(out_console, summary.metrics, out, summary.report.skipped, cols)
        out_console.print(f"report: {out / 'report' / 'report.html'}")
