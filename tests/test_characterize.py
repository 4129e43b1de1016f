"""The safe-modes characterization on the physics twin: one trial per axis and direction, its files and numbers."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

pytest.importorskip("mujoco")

from hand.worlds.characterize import AXES, DIRECTIONS, main, perturbations  # noqa: E402


def test_perturbations_are_stratified_over_the_range():
    p = perturbations(4, 0.5, np.random.default_rng(0))
    # one draw in each quarter of [-0.5, 0.5]: [-0.5, -0.25), [-0.25, 0), [0, 0.25), [0.25, 0.5)
    assert [int(np.floor((v + 0.5) / 0.25)) for v in p] == [0, 1, 2, 3]


def test_the_characterization_writes_every_trial_and_the_implied_rho(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--trials", "1", "--seed", "1"]) == 0
    rows = list(csv.DictReader((tmp_path / "trials.csv").read_text().splitlines()))
    assert len(rows) == len(AXES) * len(DIRECTIONS)
    assert {(r["direction"], r["axis"]) for r in rows} == {(d, a) for d in DIRECTIONS for a in AXES}
    summary = json.loads((tmp_path / "summary.json").read_text())
    ok = [r for r in rows if r["success"] == "True"]
    assert summary["successes"] == len(ok)
    if ok:
        assert summary["implied_rho_rad"] == pytest.approx(max(float(r["reconf_norm_rad"]) for r in ok), rel=1e-5)
    assert json.loads((tmp_path / "config.json").read_text())["trials"] == 1
    assert (tmp_path / "reconfiguration.png").stat().st_size > 0
    assert "regrasps held" in capsys.readouterr().out


def test_a_bad_trial_count_is_one_clear_error(tmp_path, capsys):
    from qgait.errors import run_cli

    assert run_cli(main, ["--out", str(tmp_path), "--trials", "0"]) == 2
    assert "--trials" in capsys.readouterr().err
