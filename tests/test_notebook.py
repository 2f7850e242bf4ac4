"""The package in a notebook: completion lists the API, artifacts show short text and HTML views, every API
function has a docstring with an example, and a map saved from the API is a run the CLI's report and export take."""

from __future__ import annotations

import inspect
import json

from typer.testing import CliRunner

import npslam_cli as npslam
from npslam_cli.cli import app

runner = CliRunner()


def test_dir_lists_the_api_and_every_function_has_an_example():
    """dir() names every API function (the lazy __getattr__ imports them on first use); each has a docstring whose
    first paragraph says what it does and an `Example:` line."""
    names = [n for n in dir(npslam) if not n.startswith("_")]
    assert names == sorted(npslam._API), names
    for name in names:
        doc = inspect.getdoc(getattr(npslam, name)) or ""
        assert doc.split("\n\n")[0].strip() and "Example: `" in doc, name


def test_artifacts_show_counts_not_tables(small_log):
    """repr is one short line of counts and names; the HTML view a facts table and the first 5 rows."""
    init = npslam.fbf_init(small_log)
    for art, kind, rows in ((small_log, "MeasurementLog", small_log.measurements), (init, "MapResult", init.objects)):
        text = repr(art)
        assert text.startswith(f"{kind}(") and len(text) < 400 and "\n" not in text, text
        page = art._repr_html_()
        assert f"first 5 of {len(rows)} rows" in page
        assert page.split("rows</p>")[1].count("<tr") == 6  # the table's header and its first 5 rows
        assert len(page) < 5000
    assert "classes=['" in repr(small_log) and "frames=120" in repr(small_log)
    assert f"objects={len(init.objects)}" in repr(init)


def test_a_map_saved_from_the_api_is_a_run_report_and_export_take(small_log, tmp_path):
    """npslam.save writes the map's manifest (stage optimize, its method and settings, the log): `npslam report`
    names the method from it, and `npslam export` records it."""
    npslam.save(small_log, tmp_path / "log")
    log = npslam.load(tmp_path / "log")
    init = npslam.fbf_init(log)
    m = npslam.optimize(log, init, method="nn", tau=0.6)
    npslam.save(m, tmp_path / "nn", log=log)
    manifest = json.loads((tmp_path / "nn" / "manifest.json").read_text())
    assert manifest["stage"] == "optimize" and manifest["config"]["optimize"]["method"] == "nn"
    assert manifest["config"]["optimize"]["tau"] == 0.6 and manifest["log"] == "../log"
    r = runner.invoke(app, ["report", str(tmp_path / "nn"), "--out", str(tmp_path / "report")])
    assert r.exit_code == 0, r.output
    assert list(json.loads((tmp_path / "report" / "metrics.json").read_text())["methods"]) == ["nn"]
    r = runner.invoke(app, ["export", str(tmp_path / "nn"), "-f", "json"])
    assert r.exit_code == 0 and "(nn, frame map)" in r.output, r.output
    assert json.loads((tmp_path / "nn" / "objects.json").read_text())["method"] == "nn"
