"""config.py: --set parsing, YAML files, the method names, and what the config refuses (one ConfigError each)."""

from __future__ import annotations

from pathlib import Path

import pytest

from npslam_cli.config import METHOD_NAMES, NpslamConfig, dump_config, load_config, parse_sets, with_methods
from npslam_cli.errors import ConfigError


@pytest.mark.parametrize("item, needle", [
    ("optimize.tau", "expected section.key=value"),
    ("tau=0.6", "expected section.key=value"),
    ("optimize.=0.6", "expected section.key=value"),
    ("optimize.tau=[1", "not valid YAML"),
])
def test_set_errors(item, needle):
    """A --set without a section, a key or a value, or with a value that is not YAML."""
    with pytest.raises(ConfigError, match=needle) as err:
        parse_sets([item])
    assert item in str(err.value)


def test_set_values_are_yaml_and_reach_nested_settings():
    """Values are YAML (numbers, booleans, lists); section.sub.key reaches optimize.noise; later --set win
    over the command's own options; a setting cannot be used as a section."""
    over = parse_sets(["optimize.tau=0.6", "optimize.soft_counts=false", "optimize.noise.meas_sigma=0.2",
                       "run.methods=[ol, nn]", "simulate.seed=4"], {"simulate": {"seed": 1}})
    cfg = load_config(None, over)
    assert cfg.optimize.tau == 0.6 and cfg.optimize.soft_counts is False and cfg.optimize.noise.meas_sigma == 0.2
    assert cfg.run.methods == ("ol", "nn") and cfg.simulate.seed == 4
    with pytest.raises(ConfigError, match="tau is a setting, not a section"):
        parse_sets(["optimize.tau=0.6", "optimize.tau.x=1"])


@pytest.mark.parametrize("text, needle", [
    ("optimize: {tau: [", "not valid YAML"),
    ("- 1\n- 2\n", "must be a mapping of sections"),
    ("optimize: 3\n", "optimize: expected a mapping of settings"),
    ("optimize: {beta: 2}\n", "optimize.beta: unknown setting (did you mean optimize.dp_concentration?)"),
    ("optimize: {tau: 2}\n", "optimize.tau: Input should be less than 1"),
    ("optimize: {method: np_graph}\n", "optimize.method: Input should be 'ol'"),
])
def test_bad_yaml_files(tmp_path, text, needle):
    """A config file that is not YAML, not a mapping of sections, or has a wrong or unknown setting: one
    ConfigError naming the file and the setting."""
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(f)
    assert needle in str(err.value) and str(f) in str(err.value)


def test_missing_binary_and_folder_configs(tmp_path):
    """A missing file, a binary file and a folder are ConfigErrors too."""
    (tmp_path / "b.yaml").write_bytes(b"\xff\xfe\x00")
    for path, needle in ((tmp_path / "nope.yaml", "not found"), (tmp_path / "b.yaml", "not a text file"),
                         (tmp_path, "a folder")):
        with pytest.raises(ConfigError, match=needle):
            load_config(path)


def test_resolved_config_round_trip(tmp_path):
    """dump_config writes what load_config reads back to the same config (nested sections and tuples too)."""
    cfg = load_config(None, parse_sets(["optimize.noise.meas_sigma=0.2", "run.methods=ol,np-graph", "simulate.preset=hard"]))
    f = tmp_path / "config.yaml"
    f.write_text(dump_config(cfg))
    assert load_config(f) == cfg


@pytest.mark.parametrize("key", ["fbf.odometry_source", "optimize.base_measure"])
def test_removed_settings_are_unknown(key):
    """Settings nothing read are gone: asking for them is an unknown setting."""
    with pytest.raises(ConfigError, match="unknown setting"):
        load_config(None, parse_sets([f"{key}=log"]))


def test_method_names_once():
    """One list of names: optimize.method, run.methods and the solver registry agree, and run.methods is
    checked (known names, each once, at least one; a comma-separated string is a list)."""
    from npslam_cli.cli import METHODS_HELP
    from npslam_cli.core.optimize import METHODS

    assert tuple(METHODS) == METHOD_NAMES == NpslamConfig().run.methods
    assert " | ".join(METHOD_NAMES) == METHODS_HELP
    assert with_methods(NpslamConfig(), "ol, np-graph").run.methods == ("ol", "np-graph")
    for bad, needle in (("ol,foo", "(got 'foo')"), ("ol,ol", "each method once"), ("", "at least 1 item")):
        with pytest.raises(ConfigError, match=needle.replace("(", r"\(").replace(")", r"\)")):
            with_methods(NpslamConfig(), bad)


def test_file_settings_are_relative_to_the_config_file(tmp_path, monkeypatch):
    """In a config file, ingest settings that name files are relative to the file's folder (keywords and numbers
    stay as they are); the command's own options and --set stay relative to the current folder."""
    (tmp_path / "a" / "b").mkdir(parents=True)
    f = tmp_path / "a" / "b" / "c.yaml"
    f.write_text("ingest: {groundtruth: ../gt.txt, groundtruth_objects: /abs/o.csv, detections: boxes, "
                 "intrinsics: '535.4, 539.2, 320.1, 247.6', odometry: rgbd, classes: names.txt}\n")
    monkeypatch.chdir(tmp_path)
    ing = load_config(Path("a/b/c.yaml")).ingest
    assert (ing.groundtruth, ing.groundtruth_objects, ing.detections, ing.classes) == \
        ("a/gt.txt", "/abs/o.csv", "a/b/boxes", "a/b/names.txt")
    assert ing.intrinsics == "535.4, 539.2, 320.1, 247.6" and ing.odometry == "rgbd"
    f.write_text("ingest: {intrinsics: tum-fr3, odometry: traj.tum, classes: coco91}\n")
    ing = load_config(f, parse_sets(["ingest.detections=d.csv"], {"ingest": {"groundtruth": "gt.txt"}})).ingest
    assert (ing.intrinsics, ing.odometry, ing.classes) == ("tum-fr3", str(tmp_path / "a" / "b" / "traj.tum"), "coco91")
    assert (ing.detections, ing.groundtruth) == ("d.csv", "gt.txt")


def test_config_data_sections_and_paths(tmp_path):
    """config_data keeps the sections asked for, in the model's order, and writes file settings relative to the
    config's folder where the two share a folder below the root (absolute otherwise); read back from that
    folder they name the same files."""
    from npslam_cli.config import config_data, relative_to

    cfg = load_config(None, parse_sets([f"ingest.groundtruth={tmp_path / 'data' / 'gt.txt'}", "ingest.odometry=rgbd",
                                        "optimize.tau=0.6"]))
    out = tmp_path / "runs" / "log"
    data = config_data(cfg, ["ingest", "optimize"], out)
    assert list(data) == ["optimize", "ingest"] and data["optimize"]["tau"] == 0.6
    assert data["ingest"]["groundtruth"] == "../../data/gt.txt" and data["ingest"]["odometry"] == "rgbd"
    assert config_data(cfg) == cfg.model_dump(mode="json")
    out.mkdir(parents=True)
    (out / "config.yaml").write_text(dump_config(cfg, ["ingest"], out))
    assert Path(load_config(out / "config.yaml").ingest.groundtruth) == tmp_path / "data" / "gt.txt"
    assert relative_to("/proc/x", tmp_path) == "/proc/x"  # only the root in common: absolute
    with pytest.raises(ValueError, match="not config sections: fbf"):
        config_data(cfg, ["fbf"])


def test_keywords_match_the_readers():
    """The keywords config.py keeps out of path handling are ones the ingest readers take."""
    from npslam_cli.config import CLASS_MAPS, INTRINSICS_PRESETS
    from npslam_cli.sources.ingest import TUM_INTRINSICS, parse_intrinsics
    from npslam_cli.sources.ingest.detections import class_names

    assert set(INTRINSICS_PRESETS) == set(TUM_INTRINSICS)
    assert all(parse_intrinsics(p) is not None for p in INTRINSICS_PRESETS)
    assert all(len(class_names(c, "yolo-txt")) == 80 for c in CLASS_MAPS)
