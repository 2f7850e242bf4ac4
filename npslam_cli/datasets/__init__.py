"""Dataloaders: an explicit registry, one module per format, each behind the same Protocol."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

from npslam_cli.artifacts import MeasurementLog
from npslam_cli.errors import InputError


class Dataloader(Protocol):
    name: str

    def detect(self, path: Path) -> bool:
        """True when `path` is in this loader's format."""
        ...

    def load(self, path: Path) -> MeasurementLog:
        """The recording as a measurement log."""
        ...


def _registry() -> dict[str, Dataloader]:
    from npslam_cli.datasets.stata import StataObjects

    return {"mu2016-stata": StataObjects()}


def load_dataset(path: Path, fmt: str | None = None) -> MeasurementLog:
    """Load a recording by its format name, or the first loader that recognises it."""
    reg = _registry()
    if fmt is not None:
        if fmt not in reg:
            raise InputError(path, f"unknown format {fmt!r} (known: {', '.join(reg)})")
        return reg[fmt].load(Path(path))
    for loader in reg.values():
        if loader.detect(Path(path)):
            return loader.load(Path(path))
    raise InputError(path, "not a measurement log (no measurements.parquet) nor a known dataset format")
