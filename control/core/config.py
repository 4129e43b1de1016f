"""Load the control core's dataclass configs (ObjectControlConfig, PlannerCosts) from TOML.

A file holds one table per config, named by :data:`SECTIONS` (values in SI units: rad, m, s), e.g.::

    [object_control]
    tau_R = 0.1
    T_center = [0.0, 0.0, 0.1]

    [planner_costs]
    omega_z = 0.5

Unknown tables or keys are errors (a typo must not be silently ignored). ``overrides`` (e.g. from a CLI's
``--set object_control.tau_R=0.08``) are applied on top of the file.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from control.core.object_control import ObjectControlConfig
from control.core.so3plan import PlannerCosts

SECTIONS: dict[str, type] = {
    "object_control": ObjectControlConfig,
    "planner_costs": PlannerCosts,
}


class ConfigError(ValueError):
    """A config file or override is unreadable or names something that does not exist."""


def build(cls: type, values: dict[str, Any], where: str, base: Any = None):
    """Dataclass ``cls`` from ``values`` over ``base`` (or the defaults); lists become tuples; an unknown key
    or a bad value is a ConfigError naming ``where``."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown} for {cls.__name__}; known: {sorted(names)}")
    clean = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    try:
        return dataclasses.replace(base, **clean) if base is not None else cls(**clean)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from None


def parse_override(text: str) -> tuple[str, str, Any]:
    """Parse ``section.key=value`` (value in TOML syntax, bare words taken as strings)."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"override {text!r} must look like section.key=value")
    lhs, rhs = text.split("=", 1)
    section, key = lhs.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {rhs.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = rhs.strip()
    return section, key, value


def load_configs(path: str | Path | None = None, overrides: list[str] | None = None) -> dict[str, Any]:
    """All configs of :data:`SECTIONS` from the TOML file at ``path`` (defaults where absent) plus overrides."""
    raw: dict[str, dict[str, Any]] = {}
    where = "defaults"
    if path is not None:
        where = str(path)
        try:
            with open(path, "rb") as f:
                raw = tomllib.load(f)
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: not valid TOML ({e})") from None
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{where}: unknown table(s) {unknown}; known: {sorted(SECTIONS)}")
    for text in overrides or []:
        section, key, value = parse_override(text)
        if section not in SECTIONS:
            raise ConfigError(f"override {text!r}: unknown section {section!r}; known: {sorted(SECTIONS)}")
        raw.setdefault(section, {})[key] = value
    return {name: build(cls, raw.get(name, {}), where) for name, cls in SECTIONS.items()}


def config_dict(cfg: Any) -> dict[str, Any]:
    """A dataclass config as a plain dict (for writing next to a run's outputs)."""
    return dataclasses.asdict(cfg)
