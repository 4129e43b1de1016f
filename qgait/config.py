"""Configuration files: TOML or YAML tables of dataclass values, checked against the fields they set."""

from __future__ import annotations

import sys
from pathlib import Path

from qgait.errors import InputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def read_config_file(path: str | Path) -> dict:
    """The whole configuration file (.toml, .yaml or .yml) as a dict; InputError names what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: configuration file not found")
    text = path.read_text()
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text) or {}
        else:
            data = tomllib.loads(text)
    except Exception as exc:
        raise InputError(f"{path}: cannot parse configuration ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: the configuration must be a table of sections")
    return data


def load_overrides(path: str | Path, section: str, allowed: set[str]) -> dict:
    """The values of one section of a configuration file, lists turned into tuples, nested tables
    ``sensor`` and ``intrinsics`` turned into their dataclasses; unknown keys are an InputError."""
    table = read_config_file(path).get(section, {})
    unknown = set(table) - allowed
    if unknown:
        raise InputError(f"{path}: [{section}] has unknown keys {sorted(unknown)}; known: {sorted(allowed)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}
    if isinstance(values.get("sensor"), dict):
        from synth_data.sensor.d415 import D415Model

        values["sensor"] = _nested(path, f"{section}.sensor", D415Model, values["sensor"])
    if isinstance(values.get("intrinsics"), dict):
        from synth_data.sensor.intrinsics import Intrinsics

        values["intrinsics"] = _nested(path, f"{section}.intrinsics", Intrinsics, values["intrinsics"])
    return values


def _nested(path: Path, where: str, cls: type, table: dict) -> object:
    """A dataclass from a nested table of a configuration file; unknown or missing keys are an InputError."""
    from dataclasses import fields

    known = {f.name for f in fields(cls)}
    unknown = set(table) - known
    if unknown:
        raise InputError(f"{path}: [{where}] has unknown keys {sorted(unknown)}; known: {sorted(known)}")
    try:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in table.items()})
    except TypeError as exc:  # a required field left out
        raise InputError(f"{path}: [{where}]: {exc}") from None


def check_types(path: str | Path, section: str, values: dict, defaults: object) -> None:
    """InputError unless each value has the type of the matching field of ``defaults`` (a dataclass
    instance): integers for ints, numbers for floats, tuples of numbers of the same length for tuples."""
    for name, value in values.items():
        default = getattr(defaults, name)
        where = f"{path}: [{section}] {name} = {value!r}"
        if isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(default, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        elif isinstance(default, tuple):
            ok = (isinstance(value, tuple) and len(value) == len(default)
                  and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value))
        else:
            ok = isinstance(value, type(default))
        if not ok:
            raise InputError(f"{where}: expected a value like {default!r}")
