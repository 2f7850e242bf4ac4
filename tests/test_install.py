"""A regular (non-editable) install: the wheel carries the schemas, and its `npslam` runs outside the checkout."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "MANIFEST.in", "npslam_cli", "data_schemas", "examples")


def _run(args: list[str | Path], cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    r = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"{' '.join(map(str, args))}\n{r.stdout}\n{r.stderr}"
    return r


def _can_build_offline() -> bool:
    """setuptools builds a wheel without an isolated (downloaded) build environment when it has bdist_wheel:
    the `wheel` package (the dev extras) or setuptools >= 70.1."""
    if importlib.util.find_spec("wheel") is not None:
        return True
    import setuptools

    return tuple(int(p) for p in setuptools.__version__.split(".")[:2] if p.isdigit()) >= (70, 1)


def test_wheel_install_runs_outside_the_checkout(tmp_path):
    """pip wheel (a copy of the sources, so the checkout gets no build/) -> install --no-deps into a fresh venv that
    sees this venv's dependencies -> simulate and fbf-init from that venv, in a folder outside the checkout."""
    if not _can_build_offline():
        pytest.skip("no bdist_wheel without a downloaded build environment: install the dev extras (wheel)")
    src = tmp_path / "src"
    for name in SOURCES:
        if (REPO / name).is_dir():
            shutil.copytree(REPO / name, src / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            src.mkdir(exist_ok=True)
            shutil.copy2(REPO / name, src / name)
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", dist, src], tmp_path)
    (wheel,) = dist.glob("npslam-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for schema in sorted((REPO / "data_schemas").glob("*.schema.json")):
        assert f"npslam_cli/io/schemas/{schema.name}" in names, schema.name
    for spec in sorted((REPO / "examples").glob("*.yaml")):  # `npslam sweep --example NAME` reads them
        assert f"npslam_cli/examples/{spec.name}" in names, spec.name

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", venv], tmp_path)
    py = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", py, "install", "-q", "--no-deps", "--ignore-installed", wheel], tmp_path)
    # this venv's site-packages after the new venv's own (a plain path: its .pth files, the editable install's, are not read)
    purelib = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], tmp_path).stdout.strip())
    deps = dict.fromkeys([sysconfig.get_path("purelib"), sysconfig.get_path("platlib")])
    (purelib / "_npslam_test_deps.pth").write_text("".join(f"{d}\n" for d in deps))

    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    work = tmp_path / "work"
    work.mkdir()
    where = _run([py, "-c", "import npslam_cli.io.artifacts as a; print(a.__file__); print(a.SCHEMA_DIR)"], work, env).stdout.split()
    assert all(Path(p).is_relative_to(venv) for p in where), where
    npslam = venv / "bin" / "npslam"
    assert "npslam " in _run([npslam, "-V"], work, env).stdout
    _run([npslam, "simulate", "sim", "--set", "simulate.n_poses=60"], work, env)
    assert (work / "sim" / "measurements.parquet").is_file()
    _run([npslam, "fbf-init", "sim", "fbf"], work, env)
    assert (work / "fbf" / "objects.parquet").is_file()
    r = subprocess.run([npslam, "sweep", "--example", "nope"], cwd=work, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "sweep-grid" in r.stderr and "aliasing-drift" in r.stderr, r.stderr
