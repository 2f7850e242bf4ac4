"""stage.py: the temporary output folder and its cleanup, manifests, recorded paths and the provenance checks."""

from __future__ import annotations

import os
import shutil

import pytest

from npslam_cli.config import NpslamConfig
from npslam_cli.errors import InputError, OutputError, OutputExistsError, StaleInputError, StaleInputWarning
from npslam_cli.stage import (
    changed_inputs,
    check_provenance,
    check_same_log,
    output_folder,
    read_manifest,
    recorded_path,
    resolve_recorded,
    write_manifest,
)


def _leftovers(out) -> list[str]:
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}."))


def test_success_renames_the_temporary_folder(tmp_path):
    """The block writes into a hidden temporary folder beside the output; at the end it is the output, and no
    lock or temporary is left."""
    out = tmp_path / "out"
    with output_folder(out) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".out.partial-") and not out.exists()
        (tmp / "a.txt").write_text("a")
    assert (out / "a.txt").read_text() == "a" and _leftovers(out) == []


@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_cleanup_on_an_exception(tmp_path, exc):
    """Any exception in the block (a bug, Ctrl-C) removes the temporary folder and the lock; the exception
    goes on; an existing output is kept as it was, even with force."""
    out = tmp_path / "out"
    with pytest.raises(type(exc)), output_folder(out) as tmp:
        (tmp / "half.txt").write_text("x")
        raise exc
    assert not out.exists() and _leftovers(out) == []
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(type(exc)), output_folder(out, force=True):
        raise exc
    assert (out / "old.txt").read_text() == "old" and _leftovers(out) == []


def test_existing_output_needs_force(tmp_path):
    """An existing output is refused before the block runs; with force it is replaced."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")
    ran = []
    with pytest.raises(OutputExistsError, match="use --force"), output_folder(out):
        ran.append(1)
    assert not ran
    with output_folder(out, force=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["new.txt"] and _leftovers(out) == []


@pytest.mark.parametrize("where, needle", [("same", "is also an input"), ("inside", "lies inside the input"),
                                           ("around", "contains the input")])
def test_output_never_touches_an_input(tmp_path, where, needle):
    """The output may not be, sit inside or contain an input, even with force."""
    inp = tmp_path / "log"
    inp.mkdir()
    out = {"same": inp, "inside": inp / "sub", "around": tmp_path}[where]
    with pytest.raises(OutputError, match=needle), output_folder(out, force=True, inputs=[inp]):
        pass


def test_recorded_paths_round_trip(tmp_path):
    """A path beside the folder is recorded relative to it (so a moved tree stays true), one elsewhere absolute;
    resolve_recorded gives both back."""
    folder = tmp_path / "runs" / "np"
    beside = tmp_path / "runs" / "sim" / "measurements.parquet"
    elsewhere = tmp_path / "data" / "log"
    assert recorded_path(beside, folder) == os.path.join("..", "sim", "measurements.parquet")
    assert recorded_path(elsewhere, folder) == str(elsewhere)
    for p in (beside, elsewhere):
        assert resolve_recorded(recorded_path(p, folder), folder) == p


def _stage(tmp_path):
    log = tmp_path / "log"
    log.mkdir()
    (log / "measurements.parquet").write_bytes(b"m")
    (log / "odometry.parquet").write_bytes(b"o")
    out = tmp_path / "fbf"
    out.mkdir()
    write_manifest(out, "fbf-init", [log], NpslamConfig(), log=log)
    return log, out


def test_manifest_records_inputs_and_config(tmp_path):
    """manifest.json: stage, every input file's sha256 (by recorded path), the config and the log; config.yaml
    beside it."""
    log, out = _stage(tmp_path)
    meta = read_manifest(out)
    assert meta is not None and meta["stage"] == "fbf-init" and meta["log"] == os.path.join("..", "log")
    assert sorted(meta["inputs"]) == [os.path.join("..", "log", f) for f in ("measurements.parquet", "odometry.parquet")]
    assert meta["config"] == NpslamConfig().model_dump(mode="json") and (out / "config.yaml").is_file()
    assert read_manifest(tmp_path) is None


def test_changed_input_is_stale(tmp_path):
    """An input changed after the stage: StaleInputError naming it; with allow_stale a warning instead; a
    removed input counts as a change."""
    log, out = _stage(tmp_path)
    check_provenance(out)
    (log / "measurements.parquet").write_bytes(b"changed")
    assert changed_inputs(out) == [log / "measurements.parquet"]
    with pytest.raises(StaleInputError, match="measurements.parquet changed since fbf-init"):
        check_provenance(out)
    with pytest.warns(StaleInputWarning, match="--allow-stale"):
        check_provenance(out, allow_stale=True)
    (log / "odometry.parquet").unlink()
    assert log / "odometry.parquet" in changed_inputs(out)


def test_same_log_by_content(tmp_path):
    """check_same_log: the recorded log and a byte-identical copy pass; a log with other bytes is refused."""
    log, out = _stage(tmp_path)
    check_same_log(log, out)
    copy = tmp_path / "copy"
    shutil.copytree(log, copy)
    check_same_log(copy, out)
    (copy / "odometry.parquet").write_bytes(b"other")
    with pytest.raises(InputError, match="not the measurement log"):
        check_same_log(copy, out)
