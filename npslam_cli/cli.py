"""The command line: a thin typer layer over `npslam_cli.pipeline`, and the one error boundary."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
import typer.core
from rich.console import Console

from npslam_cli import __version__

if TYPE_CHECKING:
    from npslam_cli.config import NpslamConfig
    from npslam_cli.progress import Progress

class _OneLineGroup(typer.core.TyperGroup):
    """npslam's command group: a usage error (an unknown option, a missing argument, a bad value) is one line
    on stderr and exit code 1, as every other error, instead of click's box; the rest as click does it."""

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None, complete_var: str | None = None,
             standalone_mode: bool = True, windows_expand_args: bool = True, **extra: Any) -> Any:
        # click's exceptions, wherever this typer takes click from (its own copy since typer 0.22)
        click = sys.modules[typer.BadParameter.__module__]
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, False, windows_expand_args, **extra)
        try:
            code = super().main(args, prog_name, complete_var, False, windows_expand_args, **extra)
        except click.ClickException as exc:
            if type(exc).__name__ == "NoArgsIsHelpError":  # `npslam` alone: its help, as before
                exc.show()
                sys.exit(exc.exit_code)
            ctx = getattr(exc, "ctx", None)
            where = ctx.command_path if ctx is not None else "npslam"
            _say("error", f"{where}: {exc.format_message()} (see {where} --help)")
            sys.exit(1)
        except typer.Abort:
            _say("error", "aborted")
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)




def _readable_types() -> None:
    """typer 0.29 prints a parameter's Python type (`<bool>`, `<path>`) in the help beside its metavar: flags and
    arguments show none (their names say it), options their metavar."""
    from typer import core

    if not hasattr(core.TyperOption, "display_type_rich"):
        return
    option_type = core.TyperOption.display_type_rich

    def flag_or_metavar(self: Any, ctx: Any) -> str | None:
        return "" if getattr(self, "is_flag", False) and self.metavar is None else option_type(self, ctx)

    core.TyperOption.display_type_rich = flag_or_metavar  # type: ignore[method-assign]
    core.TyperArgument.display_type_rich = lambda self, ctx: None  # type: ignore[method-assign]


_readable_types()

app = typer.Typer(
    cls=_OneLineGroup,
    name="npslam",
    help="Object-level SLAM over recorded data with a nonparametric pose graph (Mu et al., IROS 2016).\n\n"
    "Example: [bold]npslam run --out runs/demo[/bold] simulates the paper's scene and runs every stage.",
    rich_markup_mode="rich",
    no_args_is_help=True,
    add_completion=True,  # --install-completion / --show-completion for bash, zsh, fish, PowerShell
    context_settings={"help_option_names": ["-h", "--help"]},
    pretty_exceptions_enable=False,
)
# without a terminal, COLUMNS (when set) or 200 columns: the metrics table fits the width it is given
out_console = Console() if sys.stdout.isatty() or "COLUMNS" in os.environ else Console(width=200)
err_console = Console(stderr=True)

ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", metavar="FILE",
    help="YAML config (see config.yaml in any output; default: none)",
                                                 rich_help_panel="Config")]
SetOpt = Annotated[list[str] | None, typer.Option("--set", metavar="KEY=VALUE", help="override one setting: section.key=value "
                                                  "(repeatable), e.g. --set optimize.tau=0.6", rich_help_panel="Config")]
ForceOpt = Annotated[bool, typer.Option("--force", help="replace an existing output folder", rich_help_panel="Output")]
ViewerOpt = Annotated[bool, typer.Option("--viewer/--no-viewer", help="write the MCAP viewer files (--no-viewer: "
                                         "only the tables)", rich_help_panel="Output")]
ColumnsOpt = Annotated[str | None, typer.Option(metavar="COL,COL,...", help="the table's columns, comma-separated: metric "
                                               "keys (ate_rmse, matched, ...) or headers (default: all; the table "
                                               "fits the terminal, in parts when it must)", rich_help_panel="Output")]
StaleOpt = Annotated[bool, typer.Option("--allow-stale", help="use inputs made from files that changed since (warn, "
                                        "do not stop)", rich_help_panel="Input")]
# config.Method's names for the help (config is not imported for --help, which stays instant; test_config checks them)
METHODS_HELP = "ol | r-slam | nn | mu2016 | np-graph | oracle"


def _version(value: bool) -> None:
    if value:
        out_console.print(f"npslam {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[bool, typer.Option("--version", "-V", callback=_version, is_eager=True, help="print the version")] = False,
) -> None:
    """npslam: DP data association + factor graph SLAM with objects."""


def _say(kind: str, text: str) -> None:
    err_console.print(f"npslam: {kind}: {' '.join(str(text).split())}", markup=False, highlight=False, soft_wrap=True)


@contextmanager
def _signals_as_interrupts() -> Iterator[None]:
    """SIGTERM and SIGHUP raise Interrupted (a KeyboardInterrupt) in the main thread, as Ctrl-C does, so
    every stage's temporary output is removed on the way out."""
    import signal
    import threading

    from npslam_cli.errors import Interrupted

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: object) -> None:
        raise Interrupted(signum)

    old = {s: signal.signal(s, interrupt) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextmanager
def error_boundary() -> Iterator[None]:
    """The project's own errors become one line on stderr and exit code 1; an interrupt (Ctrl-C, SIGTERM,
    SIGHUP) one line and 128 + the signal; the project's warnings one line each; others keep their traceback."""
    import signal
    import warnings

    from npslam_cli.errors import Interrupted, NpslamError, NpslamWarning

    shown = warnings.showwarning

    def show(message: Warning | str, category: type[Warning], *args: Any, **kwargs: Any) -> None:
        if issubclass(category, NpslamWarning):
            _say("warning", str(message))
        else:
            shown(message, category, *args, **kwargs)

    try:
        with warnings.catch_warnings(), _signals_as_interrupts():
            warnings.showwarning = show
            warnings.simplefilter("always", NpslamWarning)
            yield
    except NpslamError as exc:
        _say("error", str(exc))
        raise typer.Exit(1) from None
    except KeyboardInterrupt as exc:
        signum = exc.signum if isinstance(exc, Interrupted) else signal.SIGINT
        _say("interrupted", f"{signal.Signals(signum).name}: stopped (no partial output is left)")
        raise typer.Exit(128 + signum) from None


def _columns(text: str | None) -> list[str] | None:
    """--columns as names, checked before any work (a wrong name lists the columns)."""
    if text is None:
        return None
    from npslam_cli.reporting.pages import pick_columns

    names = [c.strip() for c in text.split(",") if c.strip()]
    pick_columns(names)
    return names


def _config(path: Path | None, sets: list[str] | None = None, **sections: dict[str, Any]) -> NpslamConfig:
    """The config file, then the command's own options, then every --set section.key=value."""
    from npslam_cli.config import load_config, parse_sets

    return load_config(path, parse_sets(sets or [], {k: dict(v) for k, v in sections.items()}))


PROGRESS_LINE_SECONDS = 5.0  # without a terminal: a progress line on stderr every this many seconds (NPSLAM_PROGRESS_SECONDS)


@contextmanager
def _progress() -> Iterator[Progress]:
    """The one progress bar (on stderr, gone when done): each report names its step, and the bar shows
    that step's `done` of `total`. Without a terminal (CI logs, pipes) a plain line `step: done/total`
    goes to stderr every PROGRESS_LINE_SECONDS, the first after that long, so a long run's log shows
    life while a quick one (or a quick error, one line) prints nothing more."""
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
    from rich.progress import Progress as Bar

    tty = sys.stderr.isatty()
    every = float(os.environ.get("NPSLAM_PROGRESS_SECONDS", PROGRESS_LINE_SECONDS))
    with Bar(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
             console=err_console, transient=True, disable=not tty) as bar:
        task = bar.add_task("", total=None)
        last_t = [time.monotonic()]

        def update(step: str, done: int, total: int, /) -> None:
            bar.update(task, description=step, completed=done, total=total)
            if tty:
                return
            now = time.monotonic()
            if now - last_t[0] >= every:
                print(f"{step}: {done}/{total}", file=sys.stderr, flush=True)
                last_t[0] = now

        yield update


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


@app.command("sweep")
def sweep_cmd(
    spec: Annotated[Path | None, typer.Argument(metavar="SPEC",
        help="SPEC.yaml: inputs x methods x grid (see examples/; or --example)")] = None,
    out: Annotated[Path, typer.Option("--out", "-o", metavar="DIR",
        help="sweep folder: cells/, cells.parquet, report/")] = Path("runs/sweep"),
    example: Annotated[str | None, typer.Option(metavar="NAME", help="an example spec the package carries instead of "
                                                "SPEC (sweep-grid, aliasing-drift, ...; a wrong name lists them; default: none)")] = None,
    scheduler: Annotated[str | None, typer.Option(metavar="tcp://HOST:PORT", help="a running Dask scheduler, tcp://HOST:8786 (default: a "
                                                  "LocalCluster on this machine)")] = None,
    workers: Annotated[int | None, typer.Option(min=1, metavar="N", help="LocalCluster worker processes (default: one per core)")] = None,
    recompute: Annotated[bool, typer.Option("--recompute", help="compute every cell again (replacing cached ones)")] = False,
    config: ConfigOpt = None,
    sets: SetOpt = None,
    force: Annotated[bool, typer.Option("--force", help="replace the table and report of a sweep of another spec in "
                                        "--out (its cells are kept and reused)", rich_help_panel="Output")] = False,
) -> None:
    """Every input x method x grid point as Dask tasks; finished cells are reused by later sweeps.

    Example: [bold]npslam sweep examples/sweep-grid.yaml --out runs/sweep-grid[/bold]
    (from an installed wheel: [bold]npslam sweep --example sweep-grid --out runs/sweep-grid[/bold])
    """
    from npslam_cli import sweep

    with error_boundary():
        spec = _spec_path(spec, example)
        if scheduler and workers:
            from npslam_cli.errors import ConfigError

            raise ConfigError("--workers sets up a LocalCluster: with --scheduler, the cluster's own workers run the cells")
        base = _raw_config(config, sets)
        plan = sweep.load_spec(spec)
        sweep.check_heatmap(plan, str(spec))
        with _progress() as progress:
            result = sweep.run_sweep(plan, out, base, scheduler, workers, recompute, progress,
                                     lambda text: err_console.print(text, markup=False, highlight=False), str(spec), force)
        sweep.print_sweep(out_console, result)
        if result.failed:
            first = result.table.loc[result.table["status"] == "failed", "error"].iloc[0]
            _say("error", f"{result.failed} of {len(result.table)} cells failed (first: {first}); the others are in "
                 f"{out / 'cells.parquet'}")
            raise typer.Exit(1)


def example_specs() -> dict[str, Path]:
    """The sweep specs the package carries (npslam_cli/examples, the checkout's examples/), by name."""
    folder = Path(__file__).resolve().parent / "examples"
    return {p.stem: p for p in sorted(folder.glob("*.yaml"))}


def _spec_path(spec: Path | None, example: str | None) -> Path:
    from npslam_cli.errors import ConfigError

    if (spec is None) == (example is None):
        raise ConfigError("give a SPEC.yaml or --example NAME (one of them)")
    if example is None:
        return Path(spec)  # type: ignore[arg-type]
    specs = example_specs()
    if example.removesuffix(".yaml") not in specs:
        raise ConfigError(f"--example {example}: not an example spec (the package has: {', '.join(specs) or 'none'})")
    return specs[example.removesuffix(".yaml")]


def _raw_config(path: Path | None, sets: list[str] | None) -> dict[str, Any]:
    """The config file and --set items as plain sections (validated as a whole first): a sweep resolves each
    cell's config from them, so a simulate preset's own defaults still apply to what they leave unset."""
    import yaml

    from npslam_cli.config import _files_from, parse_sets

    _config(path, sets)
    data = (yaml.safe_load(Path(path).read_text(encoding="utf-8")) or {}) if path is not None else {}
    data = {k: dict(v or {}) for k, v in data.items()}
    if path is not None:
        _files_from(data, Path(path).parent)  # its file settings are relative to it, as for every stage
    return parse_sets(sets or [], data)


if __name__ == "__main__":
    app()
