"""Dataloaders: the registry and the authors' simulated scene (mu2016-sim, needs ../shared/data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from npslam_cli.config import SimulateConfig
from npslam_cli.core.geometry import yaw_of
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import MeasurementLog
from npslam_cli.sources.datasets import _registry, load_dataset
from npslam_cli.sources.datasets.mu2016_sim import Mu2016Simulation, load_mu2016
from npslam_cli.sources.simulate import simulate


@pytest.fixture(scope="module")
def mu2016_dir(shared_data: Path) -> Path:
    folder = shared_data / "mu2016_simulation"
    if not (folder / "simulation.mat").is_file():
        pytest.skip("no mu2016_simulation/simulation.mat in ../shared/data")
    return folder


def _poses(df: pd.DataFrame) -> np.ndarray:
    return np.column_stack([df["x"], df["y"], yaw_of(df[["x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy())])


def _relative(p: np.ndarray) -> np.ndarray:
    d = np.diff(p[:, :2], axis=0)
    c, s = np.cos(p[:-1, 2]), np.sin(p[:-1, 2])
    dth = (np.diff(p[:, 2]) + np.pi) % (2 * np.pi) - np.pi
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], dth])


def _world(log: MeasurementLog, poses: np.ndarray) -> np.ndarray:
    m = log.measurements
    p = poses[m["frame"].to_numpy()]
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    return np.column_stack([p[:, 0] + c * m["x"] - s * m["y"], p[:, 1] + s * m["x"] + c * m["y"]])


def test_registry_names_and_unknown_format(tmp_path: Path):
    """Both loaders are registered; an unknown format or folder is an InputError."""
    assert set(_registry()) == {"mu2016-sim", "mu2016-stata"}
    with pytest.raises(InputError, match="unknown format"):
        load_dataset(tmp_path, fmt="nope")
    with pytest.raises(InputError, match="not a measurement log"):
        load_dataset(tmp_path, seed=3)
    assert not Mu2016Simulation().detect(tmp_path)


def test_mu2016_counts(mu2016_dir: Path):
    """767 poses (the start and 766 steps), 1098 detections, 15 objects of 5 classes x 3."""
    log = load_dataset(mu2016_dir, seed=0)
    assert len(log.odometry) == 767 and len(log.gt_poses) == 767
    assert len(log.measurements) == 1098
    assert len(log.gt_objects) == 15 and log.gt_objects["label"].value_counts().tolist() == [3] * 5
    assert (log.measurements["score"] == 1.0).all() and set(log.measurements["gt_object"]) == set(range(15))
    o = log.odometry
    assert abs(o["x"].iloc[0]) + abs(o["y"].iloc[0]) + abs(o["qz"].iloc[0]) == 0.0  # the origin, heading 0
    assert np.allclose(o["stamp"], o["frame"] * 0.1)
    truth = log.gt_objects.set_index("object")["label"]
    assert (log.measurements["label"].to_numpy() == truth.loc[log.measurements["gt_object"]].to_numpy()).all()


def test_mu2016_file_is_consistent_with_its_truth(mu2016_dir: Path):
    """Without added noise, the truth explains the file's steps and detections up to the one noise
    draw the file already holds (~0.01 m / 0.01 rad per step, ~0.1 m per detection axis, zero mean);
    attaching detections to frame id1 (the authors' indexing) instead of id1 + 1 fits clearly worse."""
    log = load_mu2016(mu2016_dir, noise=False)
    gt = _poses(log.gt_poses)
    step = _relative(_poses(log.odometry)) - _relative(gt)
    assert np.abs(step[0]).max() < 1e-9  # true frame 0 is derived from frame 1 and the first step
    rms = np.sqrt((step[1:] ** 2).mean(axis=0))
    assert np.all((rms > 0.007) & (rms < 0.013)), rms
    assert np.abs(step[1:].mean(axis=0)).max() < 0.002
    obj = log.gt_objects.set_index("object").loc[log.measurements["gt_object"], ["x", "y"]].to_numpy()
    err = _world(log, gt) - obj
    rms = np.sqrt((err**2).mean(axis=0))
    assert np.all((rms > 0.085) & (rms < 0.115)), rms
    assert np.abs(err.mean(axis=0)).max() < 0.015 and np.abs(err).max() < 0.5
    early = log.measurements.assign(frame=log.measurements["frame"] - 1)
    worse = _world(MeasurementLog(early, log.odometry, log.dataset), gt) - obj
    assert np.sqrt((worse**2).mean()) > 1.4 * np.sqrt((err**2).mean())
    assert log.dataset["noise"] == {"odom_sigma_xy": 0.01, "odom_sigma_theta": 0.01, "meas_sigma": 0.1}


def test_mu2016_noise_per_seed(mu2016_dir: Path):
    """The added noise is drawn from the seed; the simulate preset is this loader."""
    clean = load_mu2016(mu2016_dir, noise=False)
    a, b = load_dataset(mu2016_dir, seed=1), load_dataset(mu2016_dir / "simulation.mat", fmt="mu2016-sim", seed=1)
    pd.testing.assert_frame_equal(a.measurements, b.measurements)
    c = load_dataset(mu2016_dir, seed=2)
    assert not np.allclose(a.measurements["x"], c.measurements["x"])
    added = (a.measurements[["x", "y"]] - clean.measurements[["x", "y"]]).to_numpy()
    assert 0.09 < added.std() < 0.11
    pd.testing.assert_frame_equal(a.gt_poses, clean.gt_poses)
    assert a.dataset["noise"]["meas_sigma"] == pytest.approx(np.hypot(0.1, 0.1))
    sim = simulate(SimulateConfig(preset="mu2016", seed=1, source=str(mu2016_dir)))
    pd.testing.assert_frame_equal(sim.measurements, a.measurements)
    pd.testing.assert_frame_equal(sim.odometry, a.odometry)


def test_mu2016_missing_source(tmp_path: Path):
    """A source without simulation.mat is an InputError naming the file."""
    with pytest.raises(InputError, match="simulation.mat"):
        simulate(SimulateConfig(preset="mu2016", source=str(tmp_path)))


def test_mu2016_default_source_not_found(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """With no simulate.source and no ../shared/data beside the folder or the repo: an InputError naming the setting."""
    import npslam_cli.sources.simulate as sim_module

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sim_module, "__file__", str(tmp_path / "pkg" / "simulate.py"))
    with pytest.raises(InputError, match="simulate.source"):
        simulate(SimulateConfig(preset="mu2016"))


@pytest.mark.parametrize("content", [b"", b"not a MATLAB file at all"])
@pytest.mark.parametrize("fmt", ["mu2016-sim", "mu2016-stata", None])
def test_unreadable_mat_is_one_input_error(tmp_path: Path, content: bytes, fmt: str | None):
    """An empty or truncated .mat gives an InputError naming the file, from either loader or detection."""
    f = tmp_path / "simulation.mat"
    f.write_bytes(content)
    with pytest.raises(InputError, match="not a readable MATLAB file") as err:
        load_dataset(f, fmt)
    assert str(f) in str(err.value)
