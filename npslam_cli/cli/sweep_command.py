"""`npslam sweep`: a spec file or one of the example specs the package carries, on Dask (`npslam_cli.sweep`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
import typer.core

if TYPE_CHECKING:
    pass
from npslam_cli.cli.typer_app import ConfigOpt, SetOpt, _config, _progress, _say, app, err_console, error_boundary, out_console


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
    folder = Path(__file__).resolve().parents[1] / "examples"  # npslam_cli/examples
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
