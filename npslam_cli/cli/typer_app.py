"""The `npslam` Typer app and what every command shares: one-line errors (`error_boundary`, the one place
that prints them), SIGTERM and SIGHUP as interrupts, the config of a command (`_config`), the progress
display, the consoles, and the options several commands take."""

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


def entry() -> None:
    """The `npslam` command (the console script and `python -m npslam_cli.cli`): the app, then the process ends
    without the interpreter's teardown. Freeing the ~1,300 modules a stage imports (gtsam, pandas, scipy,
    pyarrow) took 0.2-0.4 s of a 2.5 s `npslam optimize` on the paper scene and does nothing a finished
    command needs: its files are closed and renamed and its worker threads joined before the app returns, so
    only the consoles are flushed. A process that imported Dask's `distributed` (a sweep), or runs under a
    profiler or tracer (pyinstrument, cProfile, coverage: they write at exit), exits the usual way. Tests call
    `app` itself and never reach this."""
    try:
        app()
        code = 0
    except SystemExit as exc:
        usual = "distributed" in sys.modules or sys.gettrace() is not None or sys.getprofile() is not None
        if usual or not isinstance(exc.code, int | None):
            raise
        code = exc.code or 0
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (BrokenPipeError, ValueError):  # a closed pipe (`npslam ... | head`) or console: nothing left to say
        pass
    os._exit(code)
