"""synth_data.bench: the one-process cost per pair adds up and the benchmark's flags are checked."""

from __future__ import annotations

import pytest

from qgait.errors import InputError
from synth_data import bench
from synth_data.objects.mesh import load_model


def test_pair_cost_parts_add_up():
    cost = bench.pair_cost(load_model("cube"), bench.BenchConfig(crop_px=32, repeats=1), n_pairs=4)
    parts = cost["make_ms"] + cost["stack_ms"] + cost["write_ms"]
    assert cost["pairs"] == 4 and min(cost["make_ms"], cost["stack_ms"], cost["write_ms"]) > 0
    assert cost["total_ms"] == pytest.approx(parts, rel=1e-6)


def test_bad_flags_are_refused():
    with pytest.raises(InputError, match="shards-per-worker"):
        bench.main(["--shards-per-worker", "1", "--skip-bunny"])
