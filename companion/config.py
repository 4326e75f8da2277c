"""YAML configuration loading with schema validation and errors that name file, key and range.

Every config file of the project (vehicle, gains, scenarios, links, companion) is read
through :func:`load_yaml` and checked against a :class:`Schema`. Errors are
:class:`ConfigError`; the CLIs turn them into one line on stderr and exit code 2, before
anything runs.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import yaml

EXIT_CONFIG_ERROR = 2


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""

    def __init__(self, source: str | Path | None, key: str | None, message: str):
        self.source = str(source) if source is not None else "<config>"
        self.key = key
        self.message = message
        where = self.source + (f": {key}" if key else "")
        super().__init__(f"{where}: {message}")


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping; missing files and YAML syntax errors become ConfigError."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(path, None, "file not found") from None
    except OSError as exc:
        raise ConfigError(path, None, f"cannot read: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        raise ConfigError(path, None, f"not valid YAML{where}: {getattr(exc, 'problem', exc)}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(path, None, f"top level must be a mapping, got {type(data).__name__}")
    return data


@dataclass(frozen=True)
class Field:
    """One key of a schema.

    kind: "float", "int", "bool", "str", "vec" (list of floats, ``length`` long),
    "list" (list of anything), or a nested :class:`Schema`.
    """

    kind: Any
    default: Any = None
    required: bool = False
    min: float | None = None
    max: float | None = None
    min_exclusive: bool = False
    choices: Sequence[Any] | None = None
    length: int | None = None
    doc: str = ""

    def range_text(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        lo = "-inf" if self.min is None else repr(self.min)
        hi = "inf" if self.max is None else repr(self.max)
        left = "(" if (self.min_exclusive or self.min is None) else "["
        return f"{left}{lo}, {hi}]"


def _check_number(value: Any, fld: Field, src: Any, key: str, integer: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        kind = "an integer" if integer else "a number"
        raise ConfigError(src, key, f"must be {kind}, got {value!r} ({type(value).__name__})")
    if integer and not float(value).is_integer():
        raise ConfigError(src, key, f"must be an integer, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(src, key, f"must be finite, got {value!r}; allowed range {fld.range_text()}")
    if fld.min is not None and (value < fld.min or (fld.min_exclusive and value == fld.min)):
        raise ConfigError(src, key, f"{value!r} is out of range; allowed {fld.range_text()}")
    if fld.max is not None and value > fld.max:
        raise ConfigError(src, key, f"{value!r} is out of range; allowed {fld.range_text()}")
    return int(value) if integer else float(value)


@dataclass
class Schema:
    """A mapping schema: known keys, their kinds and ranges; unknown keys are errors."""

    fields: Mapping[str, Field]
    check: Callable[[dict[str, Any], Any, str], None] | None = field(default=None)

    def validate(self, data: Any, source: Any = None, prefix: str = "") -> dict[str, Any]:
        """Return a new dict with defaults filled in and values converted; raise ConfigError."""
        if not isinstance(data, Mapping):
            raise ConfigError(source, prefix or None, f"must be a mapping, got {type(data).__name__}")
        unknown = [k for k in data if k not in self.fields]
        if unknown:
            k = unknown[0]
            known = ", ".join(sorted(self.fields))
            raise ConfigError(source, f"{prefix}{k}", f"unknown key; known keys here: {known}")
        out: dict[str, Any] = {}
        for name, fld in self.fields.items():
            key = f"{prefix}{name}"
            if name not in data or data[name] is None:
                if fld.required:
                    raise ConfigError(source, key, "is required" + (f" ({fld.doc})" if fld.doc else ""))
                default = fld.default
                if isinstance(fld.kind, Schema):
                    default = fld.kind.validate(default or {}, source, key + ".")
                out[name] = default
                continue
            out[name] = self._value(data[name], fld, source, key)
        if self.check is not None:
            self.check(out, source, prefix)
        return out

    def _value(self, value: Any, fld: Field, src: Any, key: str) -> Any:
        kind = fld.kind
        if isinstance(kind, Schema):
            return kind.validate(value, src, key + ".")
        if kind == "float":
            return _check_number(value, fld, src, key, integer=False)
        if kind == "int":
            return _check_number(value, fld, src, key, integer=True)
        if kind == "bool":
            if not isinstance(value, bool):
                raise ConfigError(src, key, f"must be true or false, got {value!r}")
            return value
        if kind == "str":
            if not isinstance(value, str):
                raise ConfigError(src, key, f"must be a string, got {value!r}")
            if fld.choices is not None and value not in fld.choices:
                raise ConfigError(src, key, f"{value!r} is not allowed; {fld.range_text()}")
            return value
        if kind == "vec":
            if not isinstance(value, (list, tuple)):
                raise ConfigError(src, key, f"must be a list of {fld.length or ''} numbers, got {value!r}")
            if fld.length is not None and len(value) != fld.length:
                raise ConfigError(src, key, f"must have {fld.length} elements, got {len(value)}")
            return tuple(_check_number(v, fld, src, f"{key}[{i}]", integer=False) for i, v in enumerate(value))
        if kind == "list":
            if not isinstance(value, list):
                raise ConfigError(src, key, f"must be a list, got {value!r}")
            return list(value)
        raise TypeError(f"schema kind {kind!r} unknown")


def load_config(path: str | Path, schema: Schema) -> dict[str, Any]:
    """Load a YAML file and validate it against ``schema``."""
    return schema.validate(load_yaml(path), source=path)


def repo_root() -> Path:
    """Where configs/ and models/ live: $COMPANION_ROOT if set; else the checkout this
    package runs from (an editable install, or running from the source tree); else the
    current directory (a plain `pip install .` puts the package in site-packages, without
    configs/: run from the checkout, as the systemd unit's WorkingDirectory does)."""
    env = os.environ.get("COMPANION_ROOT")
    if env:
        return Path(env)
    here = Path(__file__).resolve().parent.parent
    if (here / "configs").is_dir():
        return here
    return Path.cwd()


def resolve_config_path(path: str | Path, folder: str, suffix: str = ".yaml") -> Path:
    """Accept a path, or a bare name looked up in configs/<folder>/ (``nominal`` → configs/scenarios/nominal.yaml)."""
    p = Path(path)
    if p.exists():
        return p
    shelf = repo_root() / "configs" / folder
    candidate = shelf / (p.name if p.suffix else p.name + suffix)
    if candidate.exists():
        return candidate
    if p.parent == Path(".") and not p.suffix:
        known = ", ".join(sorted(q.stem for q in shelf.glob("*" + suffix))) or "none"
        raise ConfigError(p, None, f"no such file, and no {folder} of that name in {shelf} (known: {known})")
    return p
