"""Shared machinery of the validated configuration: the strict section base class, the
one-sentence error message, TOML loading and ``--set section.key=value`` overrides.

Every config section subclasses :class:`Section`: unknown keys, wrong types (strict: a string is
never read as a number) and out-of-range values are rejected at load time, and the error names
the field.
"""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from ..errors import UserError


class ConfigError(UserError, ValueError):
    """A configuration problem, described in one sentence that names the field."""


class Section(BaseModel):
    """Base of every config section: strict types, no unknown keys, immutable."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, validate_default=True, allow_inf_nan=False)


#: the tags pydantic adds to the location of an error in a controller section (its kind)
CONTROLLER_TAGS = ("integrator", "eof", "rlmmse")


def _field_path(loc: tuple) -> str:
    parts = []
    for item in loc:
        if isinstance(item, int):
            parts.append(f"[{item}]")
        else:
            parts.append(("." if parts else "") + str(item))
    return "".join(parts)


def _lookup(data: Any, loc: tuple) -> Any:
    for item in loc:
        try:
            data = data[item]
        except (KeyError, IndexError, TypeError):
            return None
    return data


def format_validation_error(err: ValidationError, data: dict | None = None, source: str = "") -> str:
    """One sentence naming the first offending field, its value and what is allowed."""
    first = err.errors()[0]
    loc = tuple(x for x in first["loc"] if not (isinstance(x, str) and x.startswith("function-")))
    # pydantic adds the union member / tagged type to the location; keep only real keys
    clean = []
    for item in loc:
        if isinstance(item, str) and ("[" in item or item in ("float", "int", "str", "bool", "list")
                                      or item in CONTROLLER_TAGS):
            continue
        clean.append(item)
    path = _field_path(tuple(clean))
    where = f"{source}: " if source else ""
    if not path:
        msg = first["msg"].removeprefix("Value error, ")
        return f"{where}{msg}."
    kind = first["type"]
    if kind == "extra_forbidden":
        return f"{where}unknown key '{path}' (check the spelling; see configs/keck_pywfs.toml for every key)."
    if kind == "missing":
        return f"{where}missing required key '{path}'."
    value = _lookup(data, tuple(clean)) if data is not None else None
    if value is None:  # not in the file as written (set by another key, e.g. target.mag_h): pydantic's
        value = first.get("input")
    msg = first["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    return f"{where}{path} = {value!r} is invalid: {msg[0].lower() + msg[1:]}."


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``section.key=value``; the value is read as TOML (so 0.4 is a float, "x" or x a string,
    [1, 2] a list); anything TOML cannot read is taken as a bare string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r} is invalid: expected section.key=value.")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r} is invalid: expected section.key=value.")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.split("."), value


def apply_overrides(data: dict, overrides: list[str] | tuple[str, ...] = (), settings: dict | None = None) -> dict:
    """Return a copy of ``data`` with every ``section.key=value`` override (text, as ``--set``
    takes it) and every ``{"section.key": value}`` setting (Python values) applied."""
    import copy

    out = copy.deepcopy(data)
    changes = [(*parse_override(text), f"--set {text!r}") for text in overrides or ()]
    changes += [(key.split("."), value, f"setting {key!r}") for key, value in (settings or {}).items()]
    for path, value, label in changes:
        node = out
        for part in path[:-1]:
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                raise ConfigError(f"{label} is invalid: '{part}' is not a section.")
            node = child
        node[path[-1]] = value
    return out


def read_toml(path: str | Path) -> dict:
    """Read a TOML file, turning every failure into a one-line :class:`ConfigError`."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"config file '{path}' does not exist.")
    if path.is_dir():
        raise ConfigError(f"config path '{path}' is a directory, not a TOML file.")
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: broken TOML ({exc}).") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text TOML file.") from None
    except OSError as exc:
        raise ConfigError(f"config file '{path}' cannot be read ({exc.strerror}).") from None


def validate_model(model: type[BaseModel], data: dict, source: str = "") -> BaseModel:
    """Validate ``data`` against ``model``; a failure becomes a one-sentence :class:`ConfigError`."""
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, data, source)) from None
