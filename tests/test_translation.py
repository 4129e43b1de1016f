"""Hand-worked tests of Algorithm 2 (greedy one-axis translation step)."""

import numpy as np
import pytest

from control.core.translation import translation_step, uncontrollable_offset, yz_translation_error


def test_largest_controllable_axis_capped_at_sigma():
    # error (x 10 mm, y 3 mm, z -1 mm): x is ignored, y is largest, step capped at 2 mm
    a = translation_step(np.zeros(3), np.array([0.010, 0.003, -0.001]), sigma_T=0.002, tau_T=0.001)
    assert (a.mode, a.step) == ("trans_y", pytest.approx(0.002))


def test_negative_z_and_no_overshoot():
    a = translation_step(np.array([0.0, 0.0, 0.05]), np.array([0.0, 0.0005, 0.0485]), sigma_T=0.004,
                         tau_T=0.001)
    assert (a.mode, a.step) == ("trans_z", pytest.approx(-0.0015))  # the whole 1.5 mm, below sigma_T


def test_within_tolerance_or_x_only_gives_none():
    assert translation_step(np.zeros(3), np.array([0.0, 0.0006, 0.0008]), 0.004, tau_T=0.001) is None  # 1 mm
    assert translation_step(np.zeros(3), np.array([0.05, 0.0, 0.0]), 0.004, tau_T=0.001) is None
    assert translation_step(np.zeros(3), np.array([0.0, 0.0006, 0.0009]), 0.004, tau_T=0.001) is not None


def test_error_measures():
    assert yz_translation_error(np.zeros(3), np.array([9.0, 0.003, 0.004])) == pytest.approx(0.005)
    assert uncontrollable_offset(np.array([0.001, 0, 0]), np.array([0.004, 1, 1])) == pytest.approx(0.003)


def test_never_trans_x_and_bad_sigma():
    rng = np.random.default_rng(0)
    for _ in range(200):
        a = translation_step(rng.normal(0, 0.01, 3), rng.normal(0, 0.01, 3), 0.003, 0.0005)
        assert a is None or a.mode in ("trans_y", "trans_z")
    with pytest.raises(ValueError, match="sigma_T"):
        translation_step(np.zeros(3), np.ones(3), 0.0, 0.001)
