"""Every artifact's round trip, schema validation, and the bad inputs that must stop a stage."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pandas as pd
import pytest

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.optimize import prepare, run_ol
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import (
    SCHEMA_DIR,
    read_log,
    read_map,
    read_tum,
    write_log,
    write_map,
    write_tum,
)


@pytest.mark.parametrize("path", sorted(SCHEMA_DIR.glob("*.schema.json")), ids=lambda p: p.name)
def test_schemas_are_valid_json_schema(path):
    """Each file in data_schemas/ is a valid JSON Schema."""
    jsonschema.Draft202012Validator.check_schema(json.loads(path.read_text()))


def test_log_round_trip(small_log, tmp_path):
    """A measurement log written and read back is the same."""
    write_log(small_log, tmp_path)
    back = read_log(tmp_path)
    pd.testing.assert_frame_equal(back.measurements, small_log.measurements)
    pd.testing.assert_frame_equal(back.odometry, small_log.odometry)
    pd.testing.assert_frame_equal(back.gt_objects, small_log.gt_objects)
    pd.testing.assert_frame_equal(back.gt_poses, small_log.gt_poses)
    assert back.dataset == small_log.dataset


def test_map_round_trip(small_log, tmp_path):
    """An fbf/optimize result written and read back is the same; the TUM file reads back too."""
    p = prepare(small_log, OptimizeConfig())
    res = run_ol(p, p.odometry, OptimizeConfig())
    write_map(res, tmp_path)
    back = read_map(tmp_path)
    pd.testing.assert_frame_equal(back.objects, res.objects)
    pd.testing.assert_frame_equal(back.associations, res.associations)
    tum = read_tum(tmp_path / "trajectory.tum")
    np.testing.assert_allclose(tum[["x", "y", "qz", "qw"]].to_numpy(), res.poses[["x", "y", "qz", "qw"]].to_numpy(), atol=1e-8)


def test_tum_readable_by_evo(small_log, tmp_path):
    """trajectory.tum is what evo's own reader expects."""
    from evo.tools.file_interface import read_tum_trajectory_file

    write_tum(small_log.odometry, tmp_path / "t.tum")
    traj = read_tum_trajectory_file(str(tmp_path / "t.tum"))
    assert traj.num_poses == len(small_log.odometry)


def _write(small_log, tmp_path, **changes):
    write_log(small_log, tmp_path)
    for name, df in changes.items():
        df.to_parquet(tmp_path / name, index=False)
    return tmp_path


def test_missing_column(small_log, tmp_path):
    """A table without a required column names the file and the column."""
    m = small_log.measurements.drop(columns=["score"])
    folder = _write(small_log, tmp_path, **{"measurements.parquet": m})
    with pytest.raises(InputError, match=r"measurements.parquet: missing column\(s\) score"):
        read_log(folder)


def test_nan_value(small_log, tmp_path):
    """A NaN names the row and the column."""
    m = small_log.measurements.copy()
    m.loc[3, "x"] = np.nan
    folder = _write(small_log, tmp_path, **{"measurements.parquet": m})
    with pytest.raises(InputError, match="row 3, column x: not a finite number"):
        read_log(folder)


def test_unknown_frame(small_log, tmp_path):
    """A measurement of a frame the odometry lacks is refused."""
    m = small_log.measurements.copy()
    m.loc[0, "frame"] = 99999
    folder = _write(small_log, tmp_path, **{"measurements.parquet": m})
    with pytest.raises(InputError, match="frame 99999 is not in odometry.parquet"):
        read_log(folder)


def test_truncated_parquet(small_log, tmp_path):
    """A truncated Parquet file is reported as unreadable."""
    write_log(small_log, tmp_path)
    f = tmp_path / "odometry.parquet"
    f.write_bytes(f.read_bytes()[: 100])
    with pytest.raises(InputError, match="odometry.parquet: not a readable Parquet file"):
        read_log(tmp_path)


def test_wrong_type_and_range(small_log, tmp_path):
    """Strings where numbers belong and scores above 1 are refused."""
    m = small_log.measurements.copy()
    m["score"] = m["score"] + 1.0
    with pytest.raises(InputError, match="column score: .* is above 1"):
        read_log(_write(small_log, tmp_path, **{"measurements.parquet": m}))
    o = small_log.odometry.copy()
    o["x"] = "a"
    with pytest.raises(InputError, match="column x: expected numbers"):
        read_log(_write(small_log, tmp_path, **{"odometry.parquet": o}))


def test_missing_file_and_bad_dataset(small_log, tmp_path):
    """A missing file or a dataset.json against its schema is refused."""
    write_log(small_log, tmp_path)
    (tmp_path / "dataset.json").write_text(json.dumps({"planar": "yes", "classes": ["a"]}))
    with pytest.raises(InputError, match="dataset.json: planar"):
        read_log(tmp_path)
    (tmp_path / "odometry.parquet").unlink()
    with pytest.raises(InputError, match="odometry.parquet: file not found"):
        read_log(tmp_path)
