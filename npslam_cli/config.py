"""One configuration model with a section per stage (`npslam_cli.settings`); YAML in, the resolved config
out: a file and `--set` overrides merged and checked with one-line errors (`load_config`), and the
resolved config written back, loadable with --config (`dump_config`)."""

from __future__ import annotations

import difflib
import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal, get_args

import yaml
from pydantic import BaseModel, ValidationError

from npslam_cli.errors import ConfigError
from npslam_cli.settings import (  # noqa: F401 (the sections' public path is npslam_cli.config)
    _NUMBERS,
    CLASS_MAPS,
    INTRINSICS_PRESETS,
    METHOD_NAMES,
    ODOMETRY_SOURCES,
    SIGMA_MAX,
    SIGMA_MIN,
    BearingConfig,
    ImportConfig,
    IngestConfig,
    Method,
    NoiseConfig,
    NpslamConfig,
    OptimizeConfig,
    ReportConfig,
    RunConfig,
    SimulateConfig,
    _Section,
)


def _merge(base: dict[str, Any], over: dict[str, Any], where: str) -> None:
    """Overrides into the loaded config, section by section (nested settings such as optimize.noise too)."""
    for key, value in over.items():
        if value is None:
            continue
        if isinstance(value, dict):
            sub = base.setdefault(key, {})
            if not isinstance(sub, dict):
                raise ConfigError(f"{where}: {key}: expected a mapping of settings, found {sub!r}")
            _merge(sub, value, f"{where}")
        else:
            base[key] = value


def _hint(loc: tuple[Any, ...]) -> str:
    """' (did you mean ...?)' for an unknown section or setting: a close spelling, or a setting whose
    description names it (optimize.beta -> optimize.dp_concentration)."""
    model: type[BaseModel] = NpslamConfig
    for part in loc[:-1]:
        field = model.model_fields.get(str(part))
        ann = field.annotation if field is not None else None
        if not (isinstance(ann, type) and issubclass(ann, BaseModel)):
            return ""
        model = ann
    key = str(loc[-1])
    names = list(model.model_fields)
    close = difflib.get_close_matches(key, names, n=3, cutoff=0.6)
    word = re.compile(rf"\b{re.escape(key)}\b", re.IGNORECASE)
    close += [n for n, f in model.model_fields.items() if f.description and word.search(f.description) and n not in close]
    if not close:
        return ""
    prefix = ".".join(str(p) for p in loc[:-1])
    return " (did you mean " + " or ".join(f"{prefix + '.' if prefix else ''}{c}" for c in close[:3]) + "?)"


def parse_sets(items: Iterable[str], into: dict[str, dict[str, Any]] | None = None) -> dict[str, dict[str, Any]]:
    """`--set section.key=value` items (each value read as YAML; `section.sub.key` reaches nested settings)
    as overrides for `load_config`, applied over `into` (the command's own options)."""
    merged = into if into is not None else {}
    for item in items:
        key, eq, value = item.partition("=")
        parts = [p.strip() for p in key.split(".")]
        if not eq or len(parts) < 2 or not all(parts):
            raise ConfigError(f"--set {item}: expected section.key=value (e.g. optimize.tau=0.6)")
        if not value.strip():
            raise ConfigError(f"--set {item}: no value after '=' (e.g. {key.strip()}=0.6)")
        try:
            parsed = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {item}: the value is not valid YAML ({' '.join(str(exc).split())})") from exc
        node: dict[str, Any] = merged.setdefault(parts[0], {})
        for part in parts[1:-1]:  # section.sub.key (e.g. optimize.noise.meas_sigma)
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item}: {part} is a setting, not a section")
        node[parts[-1]] = parsed
    return merged


def load_config(path: Path | None, overrides: dict[str, dict[str, Any]] | None = None) -> NpslamConfig:
    """Read a YAML config (or the defaults) and apply per-section overrides from the CLI."""
    data: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        if path.is_dir():
            raise ConfigError(f"{path}: a folder, not a config file (pass a config.yaml)")
        try:
            loaded = yaml.safe_load(path.read_bytes().decode("utf-8"))
        except FileNotFoundError as exc:
            raise ConfigError(f"{path}: config file not found") from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{path}: not a text file (a YAML config is UTF-8 text)") from exc
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read the config file ({exc.strerror})") from exc
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({' '.join(str(exc).split())})") from exc
        if loaded is not None and not isinstance(loaded, dict):
            raise ConfigError(f"{path}: the config must be a mapping of sections")
        data = loaded or {}
        for section, values in data.items():
            if values is not None and not isinstance(values, dict):
                raise ConfigError(f"{path}: {section}: expected a mapping of settings (e.g. {section}: {{key: value}}), "
                                  f"found {values!r}")
        data = {k: (v if v is not None else {}) for k, v in data.items()}
        _files_from(data, path.parent)
    _merge(data, overrides or {}, str(path or "config"))
    return validate_config(data, str(path or "config"))


def names_file(value: str, keywords: tuple[str, ...]) -> bool:
    """Whether a setting of IngestConfig.FILE_SETTINGS names a file (not one of its keywords, nor numbers)."""
    keyword = value.split(":", 1)[0] if value.split(":", 1)[-1].isdigit() else value  # drifted:SEED
    return keyword not in keywords and _NUMBERS.fullmatch(value) is None


def _files_from(data: dict[str, Any], folder: Path) -> None:
    """A config file's relative file settings (relative to its folder, as config.yaml writes them) as paths
    from the current folder."""
    section = data.get("ingest")
    if not isinstance(section, dict):
        return
    for key, keywords in IngestConfig.FILE_SETTINGS.items():
        value = section.get(key)
        if isinstance(value, str) and value and names_file(value, keywords) and not os.path.isabs(value):
            section[key] = os.path.normpath(folder / value)


def relative_to(path: str, folder: Path) -> str:
    """`path` as written into a config.yaml in `folder`: relative to it when the two share a folder other than
    the file system's root, else absolute."""
    p, f = os.path.abspath(path), os.path.abspath(folder)
    try:
        common = os.path.commonpath([p, f])
    except ValueError:  # another drive
        return p
    return p if os.path.dirname(common) == common else os.path.relpath(p, f)


def config_data(config: NpslamConfig, sections: Iterable[str] | None = None, folder: Path | None = None) -> dict[str, Any]:
    """The resolved config as plain data: only `sections` (default: every section), and with `folder` (where
    the config.yaml goes) its file settings relative to that folder, so `--config` finds them from anywhere."""
    data = config.model_dump(mode="json")
    if sections is not None:
        wanted = set(sections)
        unknown = wanted - set(data)
        if unknown:
            raise ValueError(f"not config sections: {', '.join(sorted(unknown))}")
        data = {k: v for k, v in data.items() if k in wanted}
    if folder is not None and "ingest" in data:
        for key, keywords in IngestConfig.FILE_SETTINGS.items():
            value = data["ingest"].get(key)
            if isinstance(value, str) and value and names_file(value, keywords):
                data["ingest"][key] = relative_to(value, folder)
    return data


def validate_config(data: dict[str, Any], source: str = "config") -> NpslamConfig:
    """The config from plain data (sections of settings); a ConfigError naming `source` and the first bad setting."""
    try:
        return NpslamConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"])
        if err["type"] == "extra_forbidden":
            raise ConfigError(f"{source}: {where}: unknown setting{_hint(tuple(err['loc']))}") from exc
        got = f" (got {err['input']!r})" if err["type"] == "literal_error" else ""
        msg = str(err["msg"]).removeprefix("Value error, ")
        raise ConfigError(f"{source}: {where}: {msg}{got}") from exc


def with_methods(cfg: NpslamConfig, methods: Any) -> NpslamConfig:
    """`cfg` with `run.methods` replaced (validated: names of `Method`, each once)."""
    return validate_config({**cfg.model_dump(mode="json"), "run": {"methods": methods}}, "methods")


def dump_config(config: NpslamConfig, sections: Iterable[str] | None = None, folder: Path | None = None) -> str:
    """The resolved config as YAML, loadable with --config (`sections`, `folder`: see `config_data`)."""
    return yaml.safe_dump(config_data(config, sections, folder), sort_keys=False)


# the simulate settings a preset gives its own default (SimulateConfig.PRESET_DEFAULTS): a dump leaves them unset
PRESET_FIELDS = frozenset(k for d in SimulateConfig.PRESET_DEFAULTS.values() for k in d)


def dump_config_commented(config: NpslamConfig | None = None) -> str:
    """Every setting (the defaults, or `config`'s values) as YAML, each section and key under its description
    as a comment: a starting config.yaml that --config loads back as the same config."""
    import textwrap
    from typing import get_origin

    def comment(text: str, indent: str) -> list[str]:
        return [f"{indent}# {line}" for line in textwrap.wrap(" ".join(text.split()), 110 - len(indent))]

    def section(model: BaseModel, indent: str) -> list[str]:
        lines: list[str] = []
        values = model.model_dump(mode="json")
        for name, field in type(model).model_fields.items():
            value = getattr(model, name)
            if isinstance(value, BaseModel):
                lines += comment(type(value).__doc__ or "", indent)
                lines += [f"{indent}{name}:", *section(value, indent + "  ")]
                continue
            text = field.description or ""
            choices = get_args(field.annotation) if get_origin(field.annotation) is Literal else ()
            if choices:
                text = f"{text} (one of: {' | '.join(map(str, choices))})" if text else f"one of: {' | '.join(map(str, choices))}"
            lines += comment(text, indent)
            flow = yaml.safe_dump(values[name], default_flow_style=True, width=10**6)
            line = f"{indent}{name}: {flow.removesuffix(chr(10) + '...' + chr(10)).strip()}"
            if isinstance(model, SimulateConfig) and name in PRESET_FIELDS and name not in model.model_fields_set:
                # commented out: a preset given later (--preset, --set) keeps its own value of it
                others = ", ".join(f"{p} {d[name]}" for p, d in SimulateConfig.PRESET_DEFAULTS.items() if name in d)
                line = f"{indent}# {line.strip()}  # the preset's own value unless set ({others}): uncomment to set it"
            lines.append(line)
        return lines

    cfg = config if config is not None else NpslamConfig()
    head = ["# npslam settings: one section per stage (pass with --config FILE; --set section.key=value overrides one)"]
    body: list[str] = []
    for name in type(cfg).model_fields:
        sub = getattr(cfg, name)
        body += ["", *comment(type(sub).__doc__ or "", ""), f"{name}:", *section(sub, "  ")]
    return "\n".join(head + body) + "\n"
