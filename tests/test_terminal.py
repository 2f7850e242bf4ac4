"""The terminal: the metrics table fits COLUMNS=100 and shows every number whole (read back from the printed text
in a real subprocess), --columns picks columns, -h is --help, help has readable metavars and defaults, shell
completion is offered."""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest
from helpers import copy_folders, npslam_command
from typer.testing import CliRunner

from npslam_cli import pipeline
from npslam_cli.cli import app
from npslam_cli.config import NpslamConfig
from npslam_cli.reporting.pages import _fmt, table_rows

runner = CliRunner()


@pytest.fixture(scope="module")
def runs(stage_dirs, tmp_path_factory) -> Path:
    root = copy_folders(stage_dirs, tmp_path_factory.mktemp("term"), "sim", "fbf")
    for m in ("np-graph", "mu2016"):
        pipeline.optimize_run(NpslamConfig.model_validate({"optimize": {"method": m}}), root / "fbf", root / m)
    return root


def _report(runs: Path, out: str, *extra: str, columns: int = 100) -> str:
    env = {**os.environ, "COLUMNS": str(columns)}
    r = subprocess.run([*npslam_command(), "report", str(runs / "np-graph"), str(runs / "mu2016"), str(runs / "fbf"),
                        "--out", str(runs / out), *extra], capture_output=True, text=True, env=env, timeout=1200)
    assert r.returncode == 0, r.stderr
    return r.stdout


def _cells(text: str) -> dict[str, list[str]]:
    """Every table row's cells, by method, over the parts the table was split into."""
    rows: dict[str, list[str]] = {}
    for line in text.splitlines():
        if line.startswith("│"):
            cells = [c.strip() for c in line.strip("│").split("│")]
            rows.setdefault(cells[0], []).extend(cells[1:])
    return rows


def test_the_table_fits_100_columns_and_shows_every_number(runs):
    """At COLUMNS=100 no line is longer than 100 and nothing is cut (no ellipsis); each method's cells, read back
    from the text, are exactly the values metrics.json holds, formatted as the table formats them."""
    text = _report(runs, "r100")
    assert max(len(line) for line in text.splitlines()) <= 100
    assert "…" not in text
    metrics = json.loads((runs / "r100" / "metrics.json").read_text())["methods"]
    head, rows = table_rows(metrics)
    printed = _cells(text)
    assert set(printed) == set(metrics)
    for row in rows:
        assert printed[row[0]] == row[1:], row[0]
    numbers = [c for r in printed.values() for c in r if re.fullmatch(r"-?\d+(\.\d+)?", c)]
    assert len(numbers) >= 3 * 15  # three methods, most columns numeric
    assert printed["np-graph"][head.index("ATE [m]") - 1] == _fmt(metrics["np-graph"]["ate_rmse"])


def test_columns_picks_and_orders_them(runs):
    """--columns by metric key or header, in the order given: one table of those; a wrong name is one line."""
    text = _report(runs, "rcols", "--columns", "matched,ate_rmse,ARI")
    heads = [c.strip() for c in next(line for line in text.splitlines() if line.startswith("┃") and "method" in line).strip("┃").split("┃")]
    assert heads[0] == "method" and heads[1:] == ["matched", "[m]", "ARI"]  # "ATE [m]" wraps at its word
    assert "(1 of" not in text
    r = runner.invoke(app, ["report", str(runs / "np-graph"), "--out", str(runs / "rbad"), "--columns", "atee"])
    assert r.exit_code == 1 and "--columns: atee: not a column" in r.stderr and not (runs / "rbad").exists()


def test_help_is_readable():
    """-h is --help; no Python type names as metavars; options without a fixed default say what they default to;
    shell completion is offered."""
    top = runner.invoke(app, ["-h"], env={"COLUMNS": "140"})
    assert top.exit_code == 0 and "--install-completion" in top.output and "import" in top.output
    for cmd in ("simulate", "detect-ingest", "import", "fbf-init", "optimize", "report", "export", "run", "sweep"):
        r = runner.invoke(app, [cmd, "-h"], env={"COLUMNS": "140"})
        assert r.exit_code == 0, cmd
        assert not re.search(r"<(bool|path|str|int|float|list\[\w+\])>", r.output), (cmd, r.output)
        for line in r.output.splitlines():
            opt = re.match(r"│ (--[\w-]+)", line)
            if opt and opt.group(1) not in ("--help", "--force", "--allow-stale", "--recompute", "--dump", "--set"):
                block = r.output[r.output.index(line):].split("\n│ --")[0]
                assert "default" in block, (cmd, opt.group(1), block)
