"""Property-based tests (hypothesis): the readers either give valid data or raise the project's own error,
never anything else; the association is a partition, and permuting the measurements of a well-separated
scene does not change its clusters."""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from npslam_cli.config import load_config
from npslam_cli.core.class_model import dirichlet_prior, label_evidence
from npslam_cli.core.optimize.associate import AssociationInput, associate, compact, same_partition
from npslam_cli.core.optimize.problem import base_log_density
from npslam_cli.errors import ConfigError, InputError
from npslam_cli.io.artifacts import MeasurementLog, read_tum, validate_table
from npslam_cli.sources.ingest import Frame, constant, parse_intrinsics
from npslam_cli.sources.ingest.detections import read_detections

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6).map(float),
                    st.sampled_from([0.0, 1.0, -1.0, 1e300, -1e300, 0.5]))
tokens = st.one_of(numbers.map(repr), st.sampled_from(["nan", "inf", "-inf", "x", "1,2", "#", "", "1e999"]))
text_lines = st.lists(st.lists(tokens, min_size=0, max_size=9).map(" ".join), max_size=6).map("\n".join)
# rows of exactly n numbers (what the readers parse), mixed with free-form lines
def number_rows(n: int) -> st.SearchStrategy[str]:
    row = st.lists(numbers, min_size=n, max_size=n).map(lambda v: " ".join(map(repr, v)))
    return st.lists(st.one_of(row, row, tokens), min_size=1, max_size=6).map("\n".join)


# --- readers ------------------------------------------------------------------------------------------------


@FAST
@given(text=st.one_of(text_lines, number_rows(8)))
@example("0 0 0 0 0 0 0 3\n")
@example("0 1e300 0 0 0 0 0 1\n")
@example("0 0 0 0 1e300 0 0 1\n")
def test_read_tum_gives_rotations_or_input_error(tmp_path_factory, text):
    """Any text as a TUM trajectory: finite poses with unit quaternions, or InputError."""
    f = tmp_path_factory.mktemp("tum") / "t.txt"
    f.write_text(text)
    try:
        df = read_tum(f)
    except InputError:
        return
    arr = df[["stamp", "x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy()
    assert np.isfinite(arr).all()
    assert np.allclose(np.linalg.norm(arr[:, 4:], axis=1), 1.0)


@FAST
@given(data=st.one_of(text_lines.map(str.encode), number_rows(5).map(str.encode), number_rows(6).map(str.encode),
                      st.binary(max_size=200)), cols=st.sampled_from([5, 6]))
@example(b"nan 1 2 3 0.5\n", 5)
@example(b"\xff\xfe\x00", 6)
def test_detection_files_give_finite_boxes_or_input_error(tmp_path_factory, data, cols):
    """Any bytes as a per-frame detection file: a table of finite boxes and scores in [0, 1], or InputError."""
    d = tmp_path_factory.mktemp("det")
    (d / "0000_yolo.txt").write_bytes(data)
    frames = [Frame(k, 100.0 + k, constant(None), constant(None)) for k in range(3)]
    fmt = "yolo-txt" if cols == 6 else "cubeslam-txt"
    try:
        df, _, _, _ = read_detections(d, frames, fmt, "coco80", "obj", 0.02, 640, 480)
    except InputError:
        return
    vals = df[["score", "x1", "y1", "x2", "y2"]].to_numpy(dtype=float)
    assert np.isfinite(vals).all() and ((vals[:, 0] >= 0) & (vals[:, 0] <= 1)).all()
    assert df["frame"].between(0, 2).all()


@FAST
@given(text=st.one_of(st.lists(numbers.map(repr), min_size=1, max_size=5).map(",".join),
                      st.sampled_from(["tum-fr1", "tum-fr9", "", ",", "1,2,3,4,5"])))
@example("nan,500,320,240")
@example("500,inf,320,240")
def test_intrinsics_text_gives_usable_camera_or_input_error(text):
    """Any `--intrinsics` text: finite positive fx, fy, cx, cy, or InputError."""
    try:
        intr = parse_intrinsics(text)
    except InputError:
        return
    assert intr is not None
    assert all(math.isfinite(v) and v > 0 for v in (intr.fx, intr.fy, intr.cx, intr.cy))


@st.composite
def logs(draw):
    n = draw(st.integers(0, 6))
    stamps = draw(st.lists(numbers, min_size=n, max_size=n))
    quats = draw(st.lists(st.tuples(numbers, numbers, numbers, numbers), min_size=n, max_size=n))
    odom = pd.DataFrame({"frame": np.arange(n, dtype=np.int64), "stamp": stamps, "x": 0.0, "y": 0.0, "z": 0.0,
                         "qx": [q[0] for q in quats], "qy": [q[1] for q in quats], "qz": [q[2] for q in quats],
                         "qw": [q[3] for q in quats]}).astype({"stamp": float, "qx": float, "qy": float, "qz": float,
                                                              "qw": float, "x": float, "y": float, "z": float})
    k = draw(st.integers(0, 4))
    xs = draw(st.lists(numbers, min_size=k, max_size=k))
    cov = draw(st.lists(st.lists(numbers, min_size=9, max_size=9), min_size=k, max_size=k))
    meas = pd.DataFrame({"det": np.arange(k, dtype=np.int64), "frame": np.zeros(k, dtype=np.int64),
                         "stamp": np.zeros(k), "label": ["a"] * k, "score": np.full(k, 0.5), "x": xs,
                         "y": np.full(k, 1.0), "z": np.zeros(k), "cov": cov}).astype({"x": float})
    return MeasurementLog(meas, odom, {"planar": draw(st.booleans()), "classes": ["a"]})


@FAST
@given(log=logs())
def test_log_checks_give_a_usable_log_or_input_error(tmp_path_factory, log):
    """Any odometry and measurement values through the schema and the log checks: a log with strictly
    increasing stamps, unit quaternions, bounded finite values and positive definite covariances, or
    InputError."""
    from npslam_cli.io.checks import check_log

    where = tmp_path_factory.mktemp("log")
    try:
        validate_table(log.odometry, "odometry", where / "odometry.parquet")
        validate_table(log.measurements, "measurements", where / "measurements.parquet")
        out = check_log(log, where)
    except InputError:
        return
    o = out.odometry
    assert len(o) and (np.diff(o["stamp"].to_numpy()) > 0).all()
    assert np.allclose(np.linalg.norm(o[["qx", "qy", "qz", "qw"]].to_numpy(), axis=1), 1.0)
    m = out.measurements
    assert len(m) and (m[["x", "y", "z"]].abs().to_numpy() <= 1e6).all()
    d = 2 if out.planar else 3
    for c in m["cov"]:
        C = np.asarray(c, dtype=float).reshape(3, 3)[:d, :d]
        assert np.linalg.eigvalsh(C).min() > 0


keys = st.sampled_from(["simulate", "optimize", "report", "ingest", "fbf", "optimise", "seed", "tau", "beta",
                        "noise", "meas_sigma", "n_poses", "method"])
values = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True),
                                st.text(max_size=5)), lambda inner: st.dictionaries(keys, inner, max_size=3), max_leaves=8)


@FAST
@given(data=st.dictionaries(keys, values, max_size=3))
@example({"optimize": 5})
@example({"optimize": {"beta": 2}})
@example({"simulate": {"seed": -1}})
def test_any_config_loads_or_config_error(tmp_path_factory, data):
    """Any YAML mapping as --config: a config, or ConfigError (never a pydantic or Python traceback)."""
    import yaml

    f = Path(tmp_path_factory.mktemp("cfg")) / "c.yaml"
    f.write_text(yaml.safe_dump(data))
    with contextlib.suppress(ConfigError):
        load_config(f, {"optimize": {"method": None}})


# --- association ---------------------------------------------------------------------------------------------


def _input(world: np.ndarray, labels: np.ndarray, frames: np.ndarray, sigma: float = 0.1) -> AssociationInput:
    n, d = world.shape
    cov = np.tile(np.eye(d) * sigma**2, (n, 1, 1))
    scores = np.full(n, 0.9)
    alpha = dirichlet_prior(3, 0.5, 0.1)
    return AssociationInput(world, cov, labels, scores, label_evidence(labels, scores, 3, True), alpha, 1.0,
                            base_log_density(world, 1.0) if n else 0.0, 0.999, True, frames)


@st.composite
def separated_scenes(draw):
    """Objects 10+ m apart, each seen 1-6 times within 5 cm, in distinct frames, and a permutation."""
    k = draw(st.integers(1, 6))
    sizes = draw(st.lists(st.integers(1, 6), min_size=k, max_size=k))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    centres = np.array([[12.0 * i, 7.0 * (i % 2)] for i in range(k)])
    truth = np.repeat(np.arange(k), sizes)
    world = centres[truth] + rng.uniform(-0.05, 0.05, (len(truth), 2))
    labels = (truth % 3) + 1
    perm = np.array(draw(st.permutations(list(range(len(truth))))))
    return world, truth, labels, perm


@settings(max_examples=80, deadline=None)
@given(scene=separated_scenes())
def test_association_permutation_invariant_on_separated_scenes(scene):
    """Permuting the measurements of a well-separated scene gives the same clusters (the true objects)."""
    world, truth, labels, perm = scene
    frames = np.arange(len(world))
    a = associate(_input(world, labels, frames), np.arange(len(world)), 20).assignment
    b = associate(_input(world[perm], labels[perm], frames[perm]), np.arange(len(world)), 20).assignment
    back = np.empty_like(b)
    back[perm] = b
    assert same_partition(a, back)
    assert same_partition(a, truth)


@st.composite
def any_scenes(draw):
    n = draw(st.integers(1, 25))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    spread = draw(st.sampled_from([0.2, 1.0, 5.0]))
    world = rng.normal(0.0, spread, (n, 2))
    labels = rng.integers(1, 4, n)
    frames = rng.integers(0, max(1, n // 2), n)
    init = rng.integers(0, n, n)
    return world, labels, frames, init


@settings(max_examples=80, deadline=None)
@given(scene=any_scenes())
def test_association_is_a_partition(scene):
    """On any scene and from any start: every measurement in exactly one object, ids 0..K-1 in order of
    first measurement, and no object with two detections of one frame (when the start had none)."""
    world, labels, frames, init = scene
    init = compact(np.where(pd.Series(list(zip(init, frames, strict=True))).duplicated().to_numpy(),
                            np.arange(len(init)) + len(init), init))
    res = associate(_input(world, labels, frames), init, 20)
    a = res.assignment
    assert a.shape == (len(world),) and a.dtype.kind == "i"
    k = a.max() + 1
    assert set(a.tolist()) == set(range(k))
    assert np.array_equal(compact(a), a)
    pairs = set()
    for obj, f in zip(a.tolist(), frames.tolist(), strict=True):
        assert (obj, f) not in pairs
        pairs.add((obj, f))


# --- export and sweep never write over (or into) what a run was made from -----------------------------------


@pytest.fixture(scope="module")
def export_runs(stage_dirs, tmp_path_factory) -> Path:
    """sim, fbf and np (an nn optimize of fbf) side by side, made once for the export properties."""
    import shutil

    from npslam_cli import pipeline
    from npslam_cli.config import NpslamConfig

    root = tmp_path_factory.mktemp("export-props")
    for name in ("sim", "fbf"):
        shutil.copytree(stage_dirs / name, root / name)
    pipeline.optimize_run(NpslamConfig.model_validate({"optimize": {"method": "nn"}}), root / "fbf", root / "np")
    return root


def _tree(root: Path, *names: str) -> dict[str, bytes]:
    return {str(p): p.read_bytes() for n in names for p in sorted((root / n).rglob("*")) if p.is_file()}


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data(), fmt=st.sampled_from(["csv", "json", "ply", "mcap", None]), force=st.booleans(),
       run=st.sampled_from(["np", "fbf"]))
def test_export_never_writes_over_or_into_an_input(export_runs, data, fmt, force, run):
    """`npslam export RUN --out T [--force]`, T any file of the log, the fbf-init or the run, or a new file inside
    or outside them: the log and fbf-init (and the run's own artifacts) stay byte-identical; T inside them is an
    OutputError (or the format's ConfigError); elsewhere the export is written (or refused as existing without force)."""
    from npslam_cli.errors import NpslamError, OutputError
    from npslam_cli.export import export
    from npslam_cli.stage import EXPORTED

    root = export_runs
    files = sorted(p for n in ("sim", "fbf", "np") for p in (root / n).rglob("*") if p.is_file()
                   and not EXPORTED.fullmatch(p.name))
    new_name = data.draw(st.sampled_from(["x.csv", "objects.json", "m.ply", "o.mcap", "deep/er/x.csv"]))
    target = data.draw(st.one_of(st.sampled_from(files), st.sampled_from(["sim", "fbf", "sim/ground_truth"]).map(
        lambda d: root / d / new_name), st.just(root / "outside" / new_name)))
    protected = ("sim", "fbf") if run == "np" else ("sim",)
    inside = any(Path(target).is_relative_to(root / n) for n in protected) or target in files and target.parent == root / run
    before = _tree(root, "sim", "fbf", "np")
    try:
        path, _ = export(root / run, fmt, target, force)
    except NpslamError as exc:  # inside an input: OutputError, unless the format was refused first
        assert not inside or isinstance(exc, OutputError | ConfigError), exc
        written = None
    else:
        assert not inside, f"exported over the input {target}"
        written = path
    if written is not None and str(written) not in before:  # a new export (outside, or beside the run's files)
        Path(written).unlink()
    assert _tree(root, "sim", "fbf", "np") == before


@FAST
@given(parts=st.lists(st.sampled_from(["a", "b", "..", ".", "sweep", "cells"]), max_size=4),
       via_link=st.booleans())
def test_sweep_refuses_a_folder_inside_a_log_input_before_writing(tmp_path_factory, parts, via_link):
    """`npslam sweep` with `--out` any path around its `log:` input (through a symlink too): inside the log (or the
    log itself) is an OutputError before anything is written; outside it, no refusal of this kind."""
    import os

    import yaml

    from npslam_cli.errors import OutputError
    from npslam_cli.sweep import check_out_of_inputs, load_spec, run_sweep

    root = tmp_path_factory.mktemp("sweep-out")
    log = root / "logs" / "sim"
    log.mkdir(parents=True)
    (log / "measurements.parquet").write_bytes(b"not read")
    spec_path = root / "spec.yaml"
    spec_path.write_text(yaml.safe_dump({"inputs": [{"log": str(log)}], "methods": ["ol"]}))
    spec = load_spec(spec_path)
    base = log
    if via_link:
        (root / "link").symlink_to(log, target_is_directory=True)
        base = root / "link"
    out = base.joinpath(*parts) if parts else base
    inside = Path(os.path.realpath(out)).is_relative_to(log)
    before = sorted(p.name for p in root.rglob("*"))
    if inside:
        with pytest.raises(OutputError, match="lies inside the input"):
            run_sweep(spec, out)
        assert sorted(p.name for p in root.rglob("*")) == before
    else:
        check_out_of_inputs(out, spec)
