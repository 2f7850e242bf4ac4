"""A sweep's SPEC.yaml as a model: the inputs (simulate presets with seeds, logs, recordings), the methods,
the grid of settings and the heatmap, checked on load with one-line errors (`load_spec`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from npslam_cli.config import METHOD_NAMES, Method
from npslam_cli.errors import ConfigError


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SimulateInput(BaseModel):
    """`simulate: {preset: paper, seeds: [0, 1], ...}`: one log per seed; other keys are simulate settings."""

    model_config = ConfigDict(extra="allow")
    preset: str = "paper"
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1)

    @field_validator("seeds", mode="before")
    @classmethod
    def _range(cls, value: Any) -> Any:
        if isinstance(value, int):
            return [value]
        if isinstance(value, str):
            from npslam_cli.reproduce import parse_seeds

            return parse_seeds(value, "seeds")
        return value

    def settings(self) -> dict[str, Any]:
        return {"preset": self.preset, **(self.model_extra or {})}


class IngestInput(BaseModel):
    """`ingest: {dataset: REC, intrinsics: tum-fr3, ...}`: detect-ingest of an RGB-D recording; the other keys
    are ingest settings (those naming files relative to the current folder)."""

    model_config = ConfigDict(extra="allow")
    dataset: Path

    def settings(self) -> dict[str, Any]:
        return dict(self.model_extra or {})


class InputSpec(_Strict):
    """One entry of `inputs`: exactly one of `simulate`, `ingest` or `log`."""

    simulate: SimulateInput | None = None
    ingest: IngestInput | None = None
    log: Path | None = Field(None, description="a measurement log folder or a dataset folder a dataloader reads")
    name: str | None = Field(None, description="the input's name in tables (default: preset-sSEED or the folder name)")


class HeatmapSpec(_Strict):
    x: str | None = None
    y: str | None = None


class SweepSpec(_Strict):
    inputs: list[InputSpec] = Field(min_length=1)
    methods: list[Method] = Field(default_factory=lambda: list(METHOD_NAMES), min_length=1)
    grid: dict[str, list[Any]] = Field(default_factory=dict, description="section.key: [values]; every combination")
    config: dict[str, Any] = Field(default_factory=dict, description="settings applied to every cell (sections)")
    heatmap: HeatmapSpec = Field(default_factory=HeatmapSpec, description="the two parameters of the heat maps")

    @field_validator("grid")
    @classmethod
    def _grid(cls, grid: dict[str, list[Any]]) -> dict[str, list[Any]]:
        for key, values in grid.items():
            if len(key.split(".")) < 2:
                raise ValueError(f"{key}: expected section.key (e.g. optimize.tau)")
            if not values:
                raise ValueError(f"{key}: give at least one value")
        return grid


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"])
    msg = str(err["msg"]).removeprefix("Value error, ")
    return f"{where}: {msg}" if where else msg


def load_spec(path: Path) -> SweepSpec:
    """The spec from a YAML file (a ConfigError naming the file and the first bad entry)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: sweep spec not found") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the sweep spec ({exc})") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({' '.join(str(exc).split())})") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a sweep spec is a mapping with inputs, methods and grid")
    try:
        spec = SweepSpec.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{path}: {_first_error(exc)}") from exc
    for n, inp in enumerate(spec.inputs):
        if sum(x is not None for x in (inp.simulate, inp.ingest, inp.log)) != 1:
            raise ConfigError(f"{path}: inputs.{n}: give exactly one of simulate, ingest or log")
    return spec


def check_heatmap(spec: SweepSpec, source: str) -> None:
    """The heat map axes must be grid keys, `input`, `seed` or `method`."""
    allowed = [*spec.grid, "input", "method", "seed"]
    for axis in ("x", "y"):
        value = getattr(spec.heatmap, axis)
        if value is not None and value not in allowed:
            raise ConfigError(f"{source}: heatmap.{axis}: {value!r} is not a grid key, input, seed or method "
                              f"(grid: {', '.join(spec.grid) or 'none'})")
