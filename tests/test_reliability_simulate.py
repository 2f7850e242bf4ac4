"""Reliability of `npslam simulate` and of the configuration every stage reads: one line and exit 1 for a
user's mistake, no output, no hang; the config allows what the artifact schemas allow."""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from typer.testing import CliRunner

from npslam_cli.cli import app
from npslam_cli.config import IngestConfig, SimulateConfig
from npslam_cli.errors import ConfigError
from npslam_cli.io.artifacts import schema

runner = CliRunner()
SMALL = ["--set", "simulate.n_poses=60"]


@pytest.mark.parametrize("args, needle", [
    (["--seed", "-1"], "simulate.seed"),
    (["--set", "simulate.meas_sigma=0"], "simulate.meas_sigma"),
    (["--set", "simulate.odom_sigma_xy=0"], "simulate.odom_sigma_xy"),
    (["--set", "simulate.odom_sigma_theta=0"], "simulate.odom_sigma_theta"),
    (["--set", "simulate.max_range=0.1"], "no measurements"),
    (["--set", "simulate.meas_sigma=[1"], "not valid YAML"),
])
def test_bad_settings_one_line(tmp_path, cli_fails, args, needle):
    """A seed numpy refuses, a zero sigma dataset.json's schema refuses, a scene nothing is seen in, a
    value that is not YAML: one line naming it, exit 1, no output."""
    out = tmp_path / "sim"
    cli_fails(["simulate", out, *SMALL, *args], needle, outputs=[out])


@contextmanager
def _deadline(seconds: int) -> Iterator[None]:
    """Fail (instead of hanging the suite) when the block runs longer than `seconds`."""
    def expire(signum: int, frame: object) -> None:
        raise TimeoutError(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def test_crowded_scene_fails_instead_of_hanging(tmp_path, cli_fails):
    """100 objects 1 m apart in a 1 m square cannot be placed: a message within seconds, not a hang."""
    out = tmp_path / "sim"
    t0 = time.perf_counter()
    with _deadline(20):
        cli_fails(["simulate", out, "--set", "simulate.area=1", "--set", "simulate.objects_per_class=20"],
                  "could not place 100 objects", "simulate.area", outputs=[out])
    assert time.perf_counter() - t0 < 10


def test_crowded_tiles_fail_too(tmp_path, cli_fails):
    """The tiles preset places objects per tile with the same bounded sampler."""
    out = tmp_path / "sim"
    with _deadline(20):
        cli_fails(["simulate", out, "--preset", "tiles", "--set", "simulate.area=2",
                   "--set", "simulate.objects_per_class=5"], "could not place", outputs=[out])


@pytest.mark.parametrize("case", ["folder", "binary", "section not a mapping", "not a mapping", "bad yaml"])
def test_bad_config_file_one_line(tmp_path, cli_fails, case):
    """--config that is a folder, binary bytes, `optimize: 5`, a list, broken YAML: one line, exit 1."""
    cfg = tmp_path / "cfg.yaml"
    if case == "folder":
        cfg.mkdir()
        needle = "a folder"
    elif case == "binary":
        cfg.write_bytes(b"\x00\xff\xfe\x89PNG\r\n")
        needle = "not a text file"
    elif case == "section not a mapping":
        cfg.write_text("optimize: 5\n")
        needle = "optimize: expected a mapping"
    elif case == "not a mapping":
        cfg.write_text("- 1\n- 2\n")
        needle = "mapping of sections"
    else:
        cfg.write_text("simulate: {seed: [\n")
        needle = "not valid YAML"
    out = tmp_path / "sim"
    cli_fails(["simulate", out, "--config", cfg], str(cfg), needle, outputs=[out])


@pytest.mark.parametrize("cmd", ["simulate", "optimize"])
def test_section_not_a_mapping_with_command_options(tmp_path, cli_fails, cmd):
    """`optimize: 5` in the file while the command also sets an option of that section (optimize --method)."""
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("optimize: 5\nsimulate: 3\n")
    args = ["simulate", tmp_path / "o", "--seed", "1"] if cmd == "simulate" else \
        ["optimize", tmp_path / "fbf", tmp_path / "o", "--method", "ol"]
    cli_fails([*args, "--config", cfg], "expected a mapping", outputs=[tmp_path / "o"])


@pytest.mark.parametrize("key, hint", [
    ("optimize.beta=2", "did you mean optimize.dp_concentration?"),
    ("optimize.dp_concentraton=2", "did you mean optimize.dp_concentration?"),
    ("optimise.tau=0.5", "did you mean optimize?"),
    ("optimize.noise.meas_sigmaa=0.1", "did you mean optimize.noise.meas_sigma?"),
    ("simulate.sead=3", "did you mean simulate.seed?"),
])
def test_unknown_key_hints(tmp_path, cli_fails, key, hint):
    """An unknown setting names the close match: by spelling, or the setting whose description names it."""
    out = tmp_path / "sim"
    cli_fails(["simulate", out, "--set", key], "unknown setting", hint, outputs=[out])


def test_nested_set_reaches_subsection(tmp_path):
    """--set optimize.noise.meas_sigma=... sets the nested noise section (and keeps the rest of it)."""
    from npslam_cli.cli import _config

    cfg = _config(None, ["optimize.noise.meas_sigma=0.2", "optimize.noise.prior_sigma=0.01"])
    assert cfg.optimize.noise.meas_sigma == 0.2 and cfg.optimize.noise.prior_sigma == 0.01


def test_output_under_a_file(tmp_path, cli_fails):
    """An output whose parent is a file: one line naming it, not FileExistsError."""
    (tmp_path / "afile").write_text("x")
    cli_fails(["simulate", tmp_path / "afile" / "sim", *SMALL], "is a file, not a folder",
              inputs=[tmp_path / "afile"])


def test_output_exists_checked_before_simulating(tmp_path, monkeypatch):
    """An existing output is refused before the simulation runs."""
    import npslam_cli.sources.simulate as sim

    out = tmp_path / "sim"
    out.mkdir()
    called = []
    monkeypatch.setattr(sim, "simulate", lambda cfg: called.append(cfg))
    r = runner.invoke(app, ["simulate", str(out)])
    assert r.exit_code == 1 and "already exists" in r.stderr and not called


def _bound(spec: dict) -> tuple[str, float] | None:
    if "exclusiveMinimum" in spec:
        return "gt", spec["exclusiveMinimum"]
    if "minimum" in spec:
        return "ge", spec["minimum"]
    return None


def _config_bound(model, name: str) -> tuple[str, float] | None:
    for m in model.model_fields[name].metadata:
        for kind in ("gt", "ge"):
            if getattr(m, kind, None) is not None:
                return kind, getattr(m, kind)
    return None


@pytest.mark.parametrize("model, field, path", [
    (SimulateConfig, "odom_sigma_xy", ("noise", "odom_sigma_xy")),
    (SimulateConfig, "odom_sigma_theta", ("noise", "odom_sigma_theta")),
    (SimulateConfig, "meas_sigma", ("noise", "meas_sigma")),
    (SimulateConfig, "max_range", ("sensor", "max_range")),
    (SimulateConfig, "fov_deg", ("sensor", "fov_deg")),
    (IngestConfig, "odom_sigma_xy", ("noise", "odom_sigma_xy")),
    (IngestConfig, "odom_sigma_theta", ("noise", "odom_sigma_theta")),
    (IngestConfig, "centroid_sigma", ("noise", "meas_sigma")),
])
def test_config_and_dataset_schema_agree(model, field, path):
    """Every setting written into dataset.json has the lower bound dataset.schema.json gives it: the
    config never accepts a value the writer then refuses."""
    spec = schema("dataset")["properties"][path[0]]["properties"][path[1]]
    assert _config_bound(model, field) == _bound(spec)


def test_preset_defaults_pass_the_config_bounds():
    """The presets' own defaults are valid settings."""
    for preset in SimulateConfig.PRESET_DEFAULTS:
        SimulateConfig.model_validate({"preset": preset, **SimulateConfig.PRESET_DEFAULTS[preset]})


def test_config_error_is_a_config_error():
    """load_config raises ConfigError (what the CLI turns into one line), not pydantic's."""
    from npslam_cli.config import load_config

    with pytest.raises(ConfigError, match="simulate.seed"):
        load_config(None, {"simulate": {"seed": -1}})
