"""`npslam sweep SPEC.yaml --out DIR`: inputs x methods x parameter grids as Dask tasks, cached per cell.

A SPEC (YAML) names the inputs (simulate presets with seeds, measurement logs or dataset folders), the methods
and a grid of settings (`optimize.tau: [0.5, 0.6]`); every combination is a cell. Each cell runs fbf-init ->
optimize -> metrics (`run_cell`) on its log, which a simulate input makes first (`make_log`, one task per log
that its cells depend on). Tasks run on a Dask `LocalCluster` of this machine's cores, or on the scheduler
given. A cell's folder is keyed by the hash of its inputs and resolved config (`cell_key`), written atomically
(`stage.output_folder`), and reused by any later sweep that asks for the same cell; a worker that dies
mid-cell leaves only a temporary folder, and Dask runs the task again elsewhere.

DIR/cells.parquet has one row per cell (inputs, parameters, every metric, time); DIR/report/ compares them
(`reporting.sweep`); DIR/spec.yaml is the spec as resolved.

The parts, in the order a sweep runs: `spec` (the YAML model), `planning` (the cells), `cell_keys` (what a cell
depends on, hashed), `cells` (one cell on a worker), `execute` (on Dask, cached and resumed), `tables` (the
table and what is printed).
"""

from __future__ import annotations

from npslam_cli.sweep.cell_keys import (  # noqa: F401
    CELL_SECTIONS,
    FBF_SETTINGS,
    METHOD_SETTINGS,
    _digest,
    _dotted,
    _overlay,
    _version_of,
    cell_key,
    code_digest,
    folder_hash,
)
from npslam_cli.sweep.cells import CELL_FILE, COUNTS, _file_hashes, _once, canonical, make_fbf, make_log, read_cell, run_cell  # noqa: F401
from npslam_cli.sweep.execute import (  # noqa: F401
    SPEC_FILE,
    _client,
    _compute,
    _run_locked,
    _write_outputs,
    check_out_of_inputs,
    check_sweep_folder,
    run_sweep,
)
from npslam_cli.sweep.planning import Cell, FbfJob, LogJob, _absolute_files, _grid_points, plan  # noqa: F401
from npslam_cli.sweep.spec import (  # noqa: F401
    HeatmapSpec,
    IngestInput,
    InputSpec,
    SimulateInput,
    SweepSpec,
    _first_error,
    _Strict,
    check_heatmap,
    load_spec,
)
from npslam_cli.sweep.tables import SweepResult, _cell_text, cell_table, print_sweep  # noqa: F401
