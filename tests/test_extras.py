"""The base install without open3d (the rgbd extra): every stage but detect-ingest runs, and detect-ingest says in
one line which extra it needs. open3d is blocked in a child interpreter the way Python blocks an import
(`sys.modules['open3d'] = None`)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BLOCK = "import sys; sys.modules['open3d'] = None; from npslam_cli.cli import app; sys.argv[0] = 'npslam'; app()"


def _npslam(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", BLOCK, *args], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_stages_run_without_open3d_and_detect_ingest_names_the_extra(tmp_path, tiny_tum):
    """simulate -> fbf-init -> optimize -> report -> export (ply, ellipsoids) without open3d; detect-ingest: exit 1,
    one line naming npslam[rgbd], nothing written."""
    for args in (["simulate", "sim", "--set", "simulate.n_poses=80"], ["fbf-init", "sim", "fbf"],
                 ["optimize", "fbf", "np"], ["report", "np", "--out", "rep"], ["export", "np", "-f", "ply"],
                 ["export", "np", "-f", "ellipsoids"]):
        r = _npslam(args, tmp_path)
        assert r.returncode == 0, (args, r.stderr)
    assert (tmp_path / "np" / "objects.ellipsoids.ply").is_file() and (tmp_path / "rep" / "report.html").is_file()
    r = _npslam(["detect-ingest", str(tiny_tum), "ingested", "--intrinsics", "tum-fr3", "--label", "cup"], tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(lines) == 1, r.stderr
    assert lines[0].startswith("npslam: error: detect-ingest") and "pip install 'npslam[rgbd]'" in lines[0], lines[0]
    assert not (tmp_path / "ingested").exists()
