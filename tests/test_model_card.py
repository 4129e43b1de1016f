"""tracking.runtime.model_card: whether a card's network learnt rotation, judged against predicting none."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tracking.runtime.model_card import ROTATION_GAIN_LEARNT, rotation_learnt, uncorrected_rotation_deg

MODELS = Path(__file__).resolve().parents[1] / "models"


def test_uncorrected_rotation_is_the_mean_of_the_truncated_half_normal():
    """The closed form against 2 million draws of |N(0, 15 deg)| kept below 15 deg, as training pairs draw."""
    x = np.abs(np.random.default_rng(0).normal(0.0, 15.0, 2_000_000))
    assert uncorrected_rotation_deg(15.0) == pytest.approx(float(x[x <= 15.0].mean()), rel=2e-3)
    assert uncorrected_rotation_deg(30.0) == pytest.approx(2 * uncorrected_rotation_deg(15.0))


def card(val_rot_deg: float | None, max_deg: float | None = 15.0) -> dict:
    training = {} if val_rot_deg is None else {"val_rot_deg": val_rot_deg}
    pairs = {} if max_deg is None else {"max_rotation_deg": max_deg}
    return {"training": training, "pairs": pairs}


def test_rotation_learnt_needs_a_clear_gain_over_predicting_none():
    none = uncorrected_rotation_deg(15.0)
    assert rotation_learnt(card(0.5 * none))
    assert not rotation_learnt(card(0.97 * none))
    assert not rotation_learnt(card((1 - ROTATION_GAIN_LEARNT) * none + 1e-6))
    assert rotation_learnt(card(None)) and rotation_learnt(card(1.0, None))  # a card that does not say


@pytest.mark.parametrize("name, learnt", [("cube", True), ("sphere", False)])
def test_shipped_cards(name, learnt):
    """The shipped cube network learnt rotation (3.4 deg against 6.9); the sphere's did not (6.7)."""
    assert rotation_learnt(json.loads((MODELS / name / "card.json").read_text())) is learnt
