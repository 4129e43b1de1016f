"""tracking.benchmark: stage times collected from the estimates, the bare network timing, the stage table."""

from __future__ import annotations

import numpy as np

from tracking import benchmark


class _Stub:
    """A tracker whose estimates report fixed stage times."""

    def __init__(self):
        self.calls = 0

    def init(self, frame, T, source="ground_truth"):
        pass

    def update(self, frame):
        self.calls += 1
        return type("E", (), {"T_cam_obj": np.eye(4), "state": "tracking",
                              "timings": {"network": 0.002 * self.calls, "icp": 0.001}})()


def test_timed_tracker_collects_the_stage_times():
    timed = benchmark.TimedTracker(_Stub())
    frame = type("F", (), {"rgb": np.zeros((4, 4, 3), np.uint8), "depth_m": np.zeros((4, 4), np.float32),
                           "index": 0, "timestamp_s": 0.0, "K": np.diag([600.0, 600.0, 1.0])})()
    for _ in range(3):
        timed.update(frame)
    assert timed.stages["network"] == [0.002, 0.004, 0.006] and timed.stages["icp"] == [0.001] * 3
    assert len(timed.update_s) == 3 and all(t >= 0 for t in timed.update_s)


def test_network_inference_timing(model_dir):
    out = benchmark.network_inference_ms(model_dir, repeats=20)
    assert 0 < out["median"] <= out["p99"] and out["threads"] == 1 and out["repeats"] == 20


def test_stage_table_names_every_stage_and_object():
    rows = {"cube": {"stage_ms_mean": {"network": 2.0, "icp": 3.0, "total": 6.0}, "median_latency_ms": 5.5,
                     "network_inference_ms": {"median": 1.3, "p99": 1.6}},
            "sphere": {"stage_ms_mean": {"network": 2.1, "photometric": 4.0}, "median_latency_ms": 9.0}}
    text = benchmark.stage_table(rows)
    assert "photometric" in text.splitlines()[0] and "total" not in text.splitlines()[0]
    assert "cube: 3.00  2.00  -  | 5.5  | 1.30 / 1.60" in text
    assert "sphere: -  2.10  4.00  | 9.0" in text


def test_ablation_reuses_the_shipped_score_only_for_the_same_stages():
    """The sphere's shipped tracker leaves the network out (its card), so its full-network row is run anew
    and its no-network row is the shipped one; the cube's shipped tracker is the full-network row."""
    from pathlib import Path

    models = Path(__file__).resolve().parents[1] / "models"
    sphere = benchmark.evaluate.make_tracker(models / "sphere")
    cube = benchmark.evaluate.make_tracker(models / "cube")
    full, no_net = "network+ICP+photometric+Kalman", "ICP+photometric+Kalman, network on drops"
    assert benchmark.same_stages(benchmark.make_variant(models / "sphere", no_net), sphere)
    assert not benchmark.same_stages(benchmark.make_variant(models / "sphere", full), sphere)
    assert benchmark.same_stages(benchmark.make_variant(models / "cube", full), cube)
    assert not benchmark.same_stages(benchmark.make_variant(models / "cube", "network+ICP"), cube)
