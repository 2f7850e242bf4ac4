"""`npslam config --dump`: every setting as commented YAML that --config loads back as the same config."""

from __future__ import annotations

import yaml
from typer.testing import CliRunner

from npslam_cli import __version__
from npslam_cli.cli import app
from npslam_cli.config import PRESET_FIELDS, NpslamConfig, load_config

runner = CliRunner()


def test_dump_loads_back_as_the_defaults(tmp_path):
    """The dump is valid YAML holding every setting; --config reads it back as the defaults, and dumps it the same."""
    r = runner.invoke(app, ["config", "--dump"])
    assert r.exit_code == 0, r.output
    path = tmp_path / "config.yaml"
    path.write_text(r.stdout)
    # every setting, but those a simulate preset gives its own value: commented out, so a --preset keeps its own
    expected = NpslamConfig().model_dump(mode="json")
    expected["simulate"] = {k: v for k, v in expected["simulate"].items() if k not in PRESET_FIELDS}
    assert yaml.safe_load(r.stdout) == expected
    assert all(f"  # {k}: " in r.stdout for k in PRESET_FIELDS)
    assert load_config(path) == NpslamConfig()
    again = runner.invoke(app, ["config", "--dump", "--config", str(path)])
    assert again.exit_code == 0, again.output
    assert again.stdout == r.stdout


def test_dump_comments_each_setting():
    """Each key with a description has it as the comment above; choices of a Literal setting are named."""
    out = runner.invoke(app, ["config", "--dump"]).stdout
    lines = out.splitlines()
    i = lines.index("  dp_concentration: 1.0")
    assert lines[i - 1] == "  # beta, the DP/CRP concentration"
    assert "# one of: ol | r-slam | nn | mu2016 | np-graph | oracle" in out
    assert "  noise:" in lines and "    prior_sigma: 0.001" in lines


def test_dump_applies_sets():
    """--set values appear in the dump; without --dump the command says what to pass."""
    r = runner.invoke(app, ["config", "--dump", "--set", "optimize.tau=0.6"])
    assert r.exit_code == 0 and "  tau: 0.6" in r.stdout.splitlines()
    bare = runner.invoke(app, ["config"])
    assert bare.exit_code == 1 and bare.stderr.strip().startswith("npslam: error: ") and "--dump" in bare.stderr


def test_short_version_flag():
    """-V is --version."""
    r = runner.invoke(app, ["-V"])
    assert r.exit_code == 0 and __version__ in r.stdout
