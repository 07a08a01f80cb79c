"""The one typed configuration object, loaded from TOML (``configs/default.toml`` holds every key).

Each section is a frozen dataclass; each field is declared with :func:`param`, which records its unit,
meaning and allowed range. Loading checks unknown keys, types and ranges and names the offending key,
value and allowed range. The sections live in :mod:`.frontend` and :mod:`.backend`; :mod:`.declaration`
declares a field.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

from ..errors import ConfigError
from .backend import AssociationConfig, ControlConfig, GraphConfig
from .declaration import param
from .frontend import GroundConfig, IOConfig, ObservationConfig, SliceConfig, StemConfig

__all__ = [
    "AssociationConfig",
    "Config",
    "ControlConfig",
    "GraphConfig",
    "GroundConfig",
    "IOConfig",
    "ObservationConfig",
    "SliceConfig",
    "StemConfig",
    "config_from_dict",
    "config_to_dict",
    "config_to_toml",
    "load_config",
    "param",
]

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


@dataclass(frozen=True)
class Config:
    io: IOConfig = field(default_factory=IOConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)
    slices: SliceConfig = field(default_factory=SliceConfig)
    stems: StemConfig = field(default_factory=StemConfig)
    association: AssociationConfig = field(default_factory=AssociationConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    observations: ObservationConfig = field(default_factory=ObservationConfig)
    control: ControlConfig = field(default_factory=ControlConfig)


def _check_value(key: str, f: dataclasses.Field, value: Any) -> Any:
    meta = f.metadata
    expected: Any = type(f.default)
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if expected is tuple and isinstance(value, list):
        value = tuple(value)
    if isinstance(value, bool) != (expected is bool) or not isinstance(value, expected):
        raise ConfigError(f"{key} = {value!r} must be of type {expected.__name__} ({meta.get('help', '')})")
    if expected is float and not math.isfinite(value):
        raise ConfigError(
            f"{key} = {value} is not a finite number; give a number in {meta.get('unit', '')} ({meta.get('help', '')})"
        )
    lo, hi = meta.get("min"), meta.get("max")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        allowed = (
            f"{lo} to {hi}"
            if lo is not None and hi is not None
            else (f"at least {lo}" if lo is not None else f"at most {hi}")
        )
        raise ConfigError(f"{key} = {value} {meta.get('unit', '')} is out of range; allowed {allowed}")
    choices = meta.get("choices")
    if choices and value not in choices:
        raise ConfigError(f"{key} = {value!r} is not one of {', '.join(map(repr, choices))}")
    return value


def dataclass_from_dict(cls: type, data: Mapping[str, Any], where: str = "") -> Any:
    """Build a nested frozen dataclass from TOML-like dicts, validating every key on the way.

    Fields whose default is a dataclass are sections (tables); other fields are :func:`param` values.
    Missing keys take their defaults; unknown keys, wrong types and out-of-range values raise
    :class:`ConfigError` naming the dotted key.
    """
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        key = f"{where}.{unknown[0]}" if where else unknown[0]
        close = difflib.get_close_matches(unknown[0], list(known), n=1, cutoff=0.8)
        hint = f"did you mean {close[0]}? " if close else ""
        raise ConfigError(
            f"unknown key {key}; {hint}known keys{' of [' + where + ']' if where else ''}: {', '.join(known)}"
        )
    values = {}
    for name, value in data.items():
        f = known[name]
        key = f"{where}.{name}" if where else name
        if f.default_factory is not dataclasses.MISSING and dataclasses.is_dataclass(f.default_factory):
            if not isinstance(value, Mapping):
                raise ConfigError(f"[{key}] must be a table of keys, got {value!r}")
            values[name] = dataclass_from_dict(f.default_factory, value, key)
        else:
            values[name] = _check_value(key, f, value)
    return cls(**values)


def config_from_dict(data: Mapping[str, Any]) -> Config:
    """Build a validated :class:`Config` from nested dicts; missing keys take their defaults."""
    return dataclass_from_dict(Config, data)


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file, turning every failure into a :class:`ConfigError` naming the file."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {path} cannot be read: {exc}") from None


def load_config(path: str | Path | None = None) -> Config:
    """Load a TOML config; ``None`` gives the built-in defaults (identical to ``configs/default.toml``)."""
    if path is None:
        return Config()
    data = read_toml(path)
    try:
        return config_from_dict(data)
    except ConfigError as exc:  # name the file: the user may keep several
        raise ConfigError(f"config file {path}: {exc}") from None


def config_to_dict(config: Config) -> dict[str, dict[str, Any]]:
    """The effective configuration as plain dicts (written next to every output)."""
    return dataclasses.asdict(config)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def config_to_toml(config: Config) -> str:
    """The effective configuration as TOML text with each key's unit and meaning as a comment."""
    lines = ["# forestslam effective configuration"]
    for section in fields(config):
        lines.append(f"\n[{section.name}]")
        sec = getattr(config, section.name)
        for f in fields(sec):
            lines.append(
                f"{f.name} = {_toml_value(getattr(sec, f.name))}  # [{f.metadata['unit']}] {f.metadata['help']}"
            )
    return "\n".join(lines) + "\n"
