"""The Python API (npslam_cli.api): the README's notebook example, run as written."""

from __future__ import annotations

import re
from pathlib import Path

import npslam_cli as npslam
from npslam_cli.io.artifacts import read_log, read_map

README = Path(__file__).resolve().parent.parent / "README.md"


def test_readme_notebook_example_runs(capsys):
    block = re.search(r"```python\n(import npslam_cli as npslam\n.*?)```", README.read_text(), re.S)
    assert block is not None
    exec(compile(block.group(1), "README.md", "exec"), {})  # noqa: S102 - the README's own example
    ate = float(capsys.readouterr().out.split()[-1])
    assert ate < 0.2


def test_presets_apply_and_save_writes_only_when_asked(tmp_path):
    log = npslam.simulate(preset="aliasing", seed=1)
    assert len(log.odometry) == 970 and log.dataset["noise"]["odom_sigma_xy"] == 0.015  # the preset's own settings
    res = npslam.optimize(log, npslam.fbf_init(log), method="oracle")
    assert not any(tmp_path.iterdir())
    npslam.save(log, tmp_path / "log")
    npslam.save(res, tmp_path / "oracle")
    assert len(read_log(tmp_path / "log").measurements) == len(log.measurements)
    assert len(read_map(tmp_path / "oracle").objects) == len(res.objects)
    metrics = npslam.report(npslam.load(tmp_path / "log"), {"oracle": res})
    assert metrics["oracle"]["matched"] == 17
