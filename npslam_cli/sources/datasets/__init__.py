"""Dataloaders: an explicit registry, one module per format, each behind the same Protocol."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import MeasurementLog


class Dataloader(Protocol):
    name: str

    def detect(self, path: Path) -> bool:
        """True when `path` is in this loader's format."""
        ...

    def load(self, path: Path, seed: int = 0) -> MeasurementLog:
        """The recording as a measurement log (`seed`: the noise draw of a simulated dataset; recorded
        data ignore it)."""
        ...


def read_mat(f: Path) -> dict[str, Any]:
    """A MATLAB file's variables (structs as objects), or one InputError naming the file."""
    import scipy.io as sio

    try:
        return dict(sio.loadmat(f, squeeze_me=True, struct_as_record=False))
    except Exception as exc:  # scipy's reader fails on foreign bytes with any of MatReadError, IndexError, ...
        raise InputError(f, f"not a readable MATLAB file ({type(exc).__name__}: {exc})") from exc


def mat_variables(f: Path) -> set[str]:
    """The names of a MATLAB file's variables (empty when it is not a readable one)."""
    import scipy.io as sio

    try:
        return {v[0] for v in sio.whosmat(f)}
    except Exception:  # as read_mat: not a MATLAB file this reader understands
        return set()


def _registry() -> dict[str, Dataloader]:
    from npslam_cli.sources.datasets.mu2016_sim import Mu2016Simulation
    from npslam_cli.sources.datasets.stata import StataObjects

    return {"mu2016-sim": Mu2016Simulation(), "mu2016-stata": StataObjects()}


def load_dataset(path: Path, fmt: str | None = None, seed: int = 0) -> MeasurementLog:
    """Load a recording by its format name, or the first loader that recognises it (`seed`: see Dataloader.load)."""
    reg = _registry()
    if fmt is not None:
        if fmt not in reg:
            raise InputError(path, f"unknown format {fmt!r} (known: {', '.join(reg)})")
        return reg[fmt].load(Path(path), seed=seed)
    for loader in reg.values():
        if loader.detect(Path(path)):
            return loader.load(Path(path), seed=seed)
    raise InputError(path, "not a measurement log (no measurements.parquet) nor a known dataset format")
