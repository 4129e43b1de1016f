"""Where the project's shared parameter files lie, by path: a package reads another's numbers as data.

The hand's numbers live once, in hand/modelq_params.toml; hand.modelq.description loads them into the hand's
description, and synth_data draws the hand's fingers and palm from the same file without importing any
code of the hand package (the layering of DESIGN.md). The path is relative to the folder that holds the
project's packages, so it holds in a checkout and after ``pip install`` alike (the file is package data).
"""

from __future__ import annotations

from pathlib import Path

PACKAGES_ROOT = Path(__file__).resolve().parents[1]
"""The folder holding qgait, synth_data, tracking, control and hand (the checkout, or site-packages)."""

HAND_PARAMS_FILE = PACKAGES_ROOT / "hand" / "modelq_params.toml"
"""The Yale OpenHand Model Q's parameter file: every number of the hand."""
