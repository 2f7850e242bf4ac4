"""The command line: a thin typer layer over `npslam_cli.pipeline`, and the one error boundary.

The parts: `typer_app` (the Typer app, the error boundary and the shared options), `stage_commands` (one command per
stage, and run), `sweep_command`; importing this package registers every command.
"""

from __future__ import annotations

from npslam_cli.cli.stage_commands import (  # noqa: F401
    config_cmd,
    detect_ingest_cmd,
    export_cmd,
    fbf_init_cmd,
    import_cmd,
    optimize_cmd,
    report_cmd,
    run_cmd,
    simulate_cmd,
)
from npslam_cli.cli.sweep_command import _raw_config, _spec_path, example_specs, sweep_cmd  # noqa: F401
from npslam_cli.cli.typer_app import (  # noqa: F401
    METHODS_HELP,
    PROGRESS_LINE_SECONDS,
    ColumnsOpt,
    ConfigOpt,
    ForceOpt,
    SetOpt,
    StaleOpt,
    ViewerOpt,
    _columns,
    _config,
    _OneLineGroup,
    _progress,
    _readable_types,
    _say,
    _signals_as_interrupts,
    _version,
    app,
    entry,
    err_console,
    error_boundary,
    main,
    out_console,
)
