"""The control core's configs (ObjectControlConfig, PlannerCosts) from a TOML or YAML file, through qgait.config.

A file holds one table per config, named by :data:`SECTIONS` (values in SI units: rad, m, s), e.g.::

    [object_control]
    tau_R = 0.1
    T_center = [0.0, 0.0, 0.1]

    [planner_costs]
    omega_z = 0.5

Unknown tables, keys or wrongly typed values are an InputError naming the file, table and key. ``overrides``
(e.g. a CLI's ``--set object_control.tau_R=0.08``) are applied on top of the file.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from control.core.object_control import ObjectControlConfig
from control.core.so3plan import PlannerCosts
from qgait.config import load_sections

SECTIONS: dict[str, type] = {
    "object_control": ObjectControlConfig,
    "planner_costs": PlannerCosts,
}


def load_configs(path: str | Path | None = None, overrides: Sequence[str] = ()) -> dict[str, Any]:
    """All configs of :data:`SECTIONS` from the file at ``path`` (defaults where absent) plus overrides."""
    return load_sections(path, SECTIONS, overrides)
