"""Training sized by time: epochs planned from the measured step rate, a stop on time with the best epoch's
weights, the card's record of planned against ran, and a resume that counts the time already spent (fake clock)."""

import json

import numpy as np
import pytest

from synth_data.objects.mesh import load_model
from synth_data.training.pairs import PairConfig
from tracking.runtime.network import NetConfig
from tracking.train import MEASURE_STEPS, TrainConfig, load_checkpoint, plan_epochs, train

FLAGS = {"units_flag": None, "scale_flag": None, "size_flag": None}


class FakeClock:
    """Seconds that advance ``dt`` at every reading; ``dt`` may be changed after ``slow_after`` readings."""

    def __init__(self, dt: float, slow_after: int | None = None, slow_dt: float | None = None):
        self.t, self.dt, self.calls, self.slow_after, self.slow_dt = 0.0, dt, 0, slow_after, slow_dt

    def __call__(self) -> float:
        self.calls += 1
        if self.slow_after is not None and self.calls > self.slow_after:
            self.dt = self.slow_dt
        self.t += self.dt
        return self.t


def test_plan_epochs_fits_the_budget():
    assert plan_epochs(600.0, 0.0, 0, 100.0, 50) == 6
    assert plan_epochs(600.0, 250.0, 2, 100.0, 50) == 5  # 350 s left: 3 more
    assert plan_epochs(600.0, 0.0, 0, 100.0, 4) == 4  # at most --epochs
    assert plan_epochs(60.0, 0.0, 0, 100.0, 50) == 1  # a model is always made
    assert plan_epochs(float("inf"), 0.0, 0, 100.0, 14) == 14


def run(tmp_path, name, clock, budget_min, epochs=50, steps=10, resume=False):
    cfg = TrainConfig(epochs=epochs, steps_per_epoch=steps, batch=4, chunk_pairs=4, buffer_chunks=4, val_pairs=4,
                      workers=1, budget_min=budget_min)
    net_cfg = NetConfig(crop_px=32)
    pair_cfg = PairConfig(crop_px=32, max_translation_m=net_cfg.max_translation_m,
                          max_rotation_deg=float(np.degrees(net_cfg.max_rotation_rad)))
    out = tmp_path / name
    card = train(load_model("cube"), out, cfg, net_cfg, pair_cfg, FLAGS, progress=False, clock=clock, resume=resume)
    return out, card


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_epochs_planned_from_the_measured_rate_and_stopped_on_time(tmp_path):
    # 1 s a clock reading: an epoch of 10 steps reads the clock about 14 times, so 2 minutes hold about 8 epochs
    out, card = run(tmp_path, "steady", FakeClock(1.0), budget_min=2.0)
    b = card["training"]["budget"]
    assert b["budget_min"] == 2.0 and b["most_epochs"] == 50
    assert 5 <= b["planned_epochs"] <= 10 and b["epochs_ran"] <= b["planned_epochs"]
    assert b["minutes"] <= 2.0 and b["steps_ran"] == 10 * b["epochs_ran"] or b["stopped"] == "budget"
    assert b["epoch_s"] == pytest.approx(b["plans"][-1]["epoch_s"], abs=1e-3)
    rows = (out / "train_log.csv").read_text().splitlines()
    assert len(rows) - 1 == b["epochs_ran"]
    # the weights are the best epoch's: its validation loss is the lowest of the log
    losses = [float(r.split(",")[list(rows[0].split(",")).index("val_loss")]) for r in rows[1:]]
    assert card["training"]["weights_epoch"] == 1 + int(np.argmin(losses))
    assert card["training"]["val_loss"] == pytest.approx(min(losses))


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_run_slower_than_planned_stops_mid_epoch_and_resumes_with_a_larger_budget(tmp_path):
    # the rate is measured over MEASURE_STEPS steps at 1 s, then every reading takes 20 s: the plan cannot hold
    clock = FakeClock(1.0, slow_after=MEASURE_STEPS + 10, slow_dt=20.0)
    out, card = run(tmp_path, "slow", clock, budget_min=3.0, steps=40)
    b = card["training"]["budget"]
    # stopped at the first step past the budget less the reserve; validation then reads the clock twice (40 s)
    assert b["stopped"] == "budget" and b["minutes"] <= 3.0 + 40 / 60 + 1e-9
    assert b["step_s"] == pytest.approx(1.0) and b["plans"][0]["epochs"] > b["epochs_ran"]
    assert b["steps_ran"] < 40 * b["epochs_ran"]  # the last epoch was cut short
    ckpt = load_checkpoint(out)
    assert ckpt["epoch"] == b["epochs_ran"] and ckpt["plan"]["stopped"] == "budget"
    # resumed with two more minutes: the time spent counts, training goes on from the checkpoint
    (out / "card.json").unlink()
    out, card2 = run(tmp_path, "slow", FakeClock(1.0), budget_min=5.0, steps=40, resume=True)
    b2 = card2["training"]["budget"]
    assert b2["epochs_ran"] > b["epochs_ran"] and b2["minutes"] <= 5.0 + 1e-9 and b2["minutes"] > b["minutes"]
    assert b2["steps_ran"] > b["steps_ran"]
    assert json.loads((out / "card.json").read_text())["training"]["budget"] == b2
