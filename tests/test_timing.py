"""Wall times per part (npslam_cli.timing) and their place outside the artifacts that identify a result."""

from __future__ import annotations

import json
import time
from pathlib import Path

from typer.testing import CliRunner

from npslam_cli.cli import app
from npslam_cli.timing import collect, current_parts, part, timed


def test_nested_parts_are_exclusive():
    """An inner part's time leaves the outer one; parts outside `collect` cost nothing and record nothing."""
    with part("ignored"):
        pass
    with collect() as t:
        with part("outer"):
            time.sleep(0.02)
            with part("inner"):
                time.sleep(0.05)
        assert set(current_parts()) == {"outer", "inner"}
    assert 0.045 <= t.seconds["inner"] < 0.2
    assert 0.015 <= t.seconds["outer"] < t.seconds["inner"]
    assert current_parts() == {}


def test_timed_decorator_adds_up():
    @timed("work")
    def work() -> int:
        time.sleep(0.01)
        return 7

    with collect() as t:
        assert work() + work() == 14
    assert t.seconds["work"] >= 0.02


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_run_artifacts_are_byte_identical_across_reruns(tmp_path):
    """Same input, config and seed: every artifact of `npslam run` is the same bytes; only timing.json differs
    (and no manifest hashes it)."""
    args = ["--methods", "ol,np-graph,oracle", "--set", "simulate.n_poses=120", "--set", "simulate.seed=3"]
    runner = CliRunner()
    for name in ("a", "b"):
        res = runner.invoke(app, ["run", "--out", str(tmp_path / name), *args])
        assert res.exit_code == 0, res.output
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a.keys() == b.keys()
    timing = [k for k in a if k.endswith("timing.json")]
    assert timing and all("seconds" in json.loads(a[k]) and "parts" in json.loads(a[k]) for k in timing)
    differ = [k for k in a if a[k] != b[k] and not k.endswith("timing.json")]
    assert differ == []
    for k in a:
        if k.endswith("manifest.json"):
            assert "timing.json" not in json.loads(a[k]).get("inputs", {}).__repr__()
