"""Shared fixtures: simulated logs (deterministic) and the real data folder."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from helpers import SHARED_DATA, copy_folders
from hypothesis import settings

from npslam_cli.config import SimulateConfig
from npslam_cli.io.artifacts import MeasurementLog
from npslam_cli.sources.simulate import simulate

# property tests draw the same examples on every run (a CI run must not fail on a draw no one can repeat);
# HYPOTHESIS_PROFILE=explore draws new ones, to look for counterexamples
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))


@pytest.fixture(scope="session")
def paper_log() -> MeasurementLog:
    """The paper preset, seed 0."""
    return simulate(SimulateConfig(seed=0))


@pytest.fixture(scope="session")
def small_log() -> MeasurementLog:
    """A short simulated log for fast I/O tests."""
    return simulate(SimulateConfig(seed=1, n_poses=120))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data beside the checkout (CI lays it there too)."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not beside the checkout")
    return SHARED_DATA


# --- reliability tests: small stage outputs on disk, a synthetic RGB-D recording, a CLI failure check ------


@pytest.fixture(scope="session")
def stage_dirs(tmp_path_factory) -> Path:
    """`sim` (a 120-pose simulated log) and `fbf` (its fbf-init) side by side, made once; copy before changing."""
    from npslam_cli import pipeline
    from npslam_cli.config import NpslamConfig

    root = tmp_path_factory.mktemp("stages")
    cfg = NpslamConfig.model_validate({"simulate": {"seed": 1, "n_poses": 120}})
    pipeline.simulate(cfg, root / "sim")
    pipeline.fbf_init(cfg, root / "sim", root / "fbf")
    return root


@pytest.fixture
def stages(stage_dirs, tmp_path) -> Path:
    """A private copy of `stage_dirs` (sim, fbf) in tmp_path, free to edit."""
    return copy_folders(stage_dirs, tmp_path, "sim", "fbf")


@pytest.fixture
def tiny_tum(tmp_path) -> Path:
    """A TUM-style RGB-D folder of 3 synthetic frames (a 1.5 m box in front of a 3 m wall), CubeSLAM boxes
    (`detections_yolov2/NNNN_*.txt`, `x y w h score`) and a ground truth `gt.txt` with one row per frame."""
    import cv2
    import numpy as np

    folder = tmp_path / "rec"
    for sub in ("rgb", "depth", "detections_yolov2"):
        (folder / sub).mkdir(parents=True)
    rng = np.random.default_rng(0)
    rows = []
    for k in range(3):
        depth = np.full((480, 640), 3 * 5000, dtype=np.uint16)
        depth[190:290, 270:370] = int(1.5 * 5000)
        cv2.imwrite(str(folder / "rgb" / f"{k:04d}_rgb_raw.jpg"), rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))
        cv2.imwrite(str(folder / "depth" / f"{k:04d}_depth_raw.png"), depth)
        (folder / "detections_yolov2" / f"{k:04d}_yolo2_0.15.txt").write_text("271 191 100 100 0.9\n")
        rows.append(f"{100.0 + k:.6f} {0.01 * k:.4f} 0 0 0 0 0 1")
    (folder / "gt.txt").write_text("\n".join(rows) + "\n")
    return folder


@pytest.fixture
def cli_fails():
    """fails(args, *needles, outputs=(), inputs=()): the CLI exits 1 with one stderr line that starts
    `npslam: error:` and holds every needle; no output folder (nor a `.NAME.*` leftover beside it); every
    input byte-identical. Returns the line."""
    import hashlib

    from typer.testing import CliRunner

    from npslam_cli.cli import app

    def _tree_digest(paths) -> dict[str, str]:
        out = {}
        for p in map(Path, paths):
            files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p] if p.exists() else []
            for f in files:
                out[str(f)] = hashlib.sha256(f.read_bytes()).hexdigest()
        return out

    def fails(args, *needles, outputs=(), inputs=()):
        before = _tree_digest(inputs)
        r = CliRunner().invoke(app, [str(a) for a in args])
        assert r.exit_code == 1, (r.exit_code, r.output, r.exception)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("npslam: error: "), r.stderr
        for n in needles:
            assert n in lines[0], (n, lines[0])
        for out in map(Path, outputs):
            assert not out.exists(), out
            if out.parent.is_dir():
                left = [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
                assert not left, left
        assert _tree_digest(inputs) == before, "an input changed"
        return lines[0]

    return fails
