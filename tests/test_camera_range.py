"""Pairs over the range of real cameras: the parameter file's ranges are respected, the options round-trip through
the metadata, and a configuration without them reads as the earlier data sets' and models' did."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from qgait.config import read_toml
from qgait.errors import InputError
from synth_data.objects.mesh import load_model
from synth_data.sensor.profiles import RANGE_FILE, load_camera_range
from synth_data.training.pairs import PairConfig, PairMaker, pair_config_from_dict

MODELS = Path(__file__).resolve().parents[1] / "models"


@pytest.fixture(scope="module")
def camera_range():
    return load_camera_range()


def test_sampled_cameras_lie_in_the_file_s_range(camera_range):
    table = read_toml(RANGE_FILE)["intrinsics"]
    lo, hi = table["fx_px"]
    sizes = {tuple(r) for r in table["resolutions"]}
    rng = np.random.default_rng(0)
    cams = [camera_range.sample_intrinsics(rng) for _ in range(400)]
    at_640 = np.array([c.fx * 640 / c.width for c in cams])
    assert at_640.min() >= lo and at_640.max() <= hi
    assert at_640.min() < lo * 1.2 and at_640.max() > hi / 1.2  # the range is covered, not a corner of it
    assert {(c.width, c.height) for c in cams} == sizes
    assert all(abs(c.fy / c.fx - 1) <= table["aspect_jitter"] + 1e-12 for c in cams)


def test_profiles_read_from_the_file_and_chosen_within_their_range(camera_range):
    tables = read_toml(RANGE_FILE)["profiles"]
    assert [p[0] for p in camera_range.profiles] == list(tables)
    for name, _, model in camera_range.profiles:
        for key, value in tables[name].items():
            if key != "weight":
                assert getattr(model, key) == (tuple(value) if isinstance(value, list) else value), (name, key)
    rng = np.random.default_rng(1)
    near = 0.3
    chosen = {camera_range.sample_profile(rng, near)[0] for _ in range(300)}
    allowed = {n for n, _, m in camera_range.profiles if m.min_depth_m < near}
    assert chosen == allowed and len(allowed) < len(camera_range.profiles)  # a Kinect sees nothing at 0.3 m


def test_pairs_draw_cameras_and_distances_from_the_range(camera_range):
    cfg = PairConfig(crop_px=32, crop_scheme="area", camera_range=camera_range)
    cube = load_model("cube")
    maker = PairMaker(cube, cfg, seed=0)
    rng = np.random.default_rng(2)
    pairs = [maker.make(rng) for _ in range(12)]
    for p in pairs:
        assert p["obs_rgb"].shape == (32, 32, 3) and p["obs_depth"].shape == (32, 32)
        fx, fy, cx, cy, w, h = p["camera"]
        assert camera_range.fx_px[0] <= fx * 640 / w <= camera_range.fx_px[1]
        z = (p["T_B"][:3, :3] @ cube.bounding_sphere[0] + p["T_B"][:3, 3])[2]
        assert camera_range.distance_m[0] <= z <= camera_range.distance_m[1]
        assert p["window"][2] == pytest.approx(cfg.crop_margin * cube.diameter * 0.5 * (fx + fy)
                                               / (p["T_A"][:3, :3] @ cube.bounding_sphere[0] + p["T_A"][:3, 3])[2],
                                               rel=1e-4)
    assert len({round(float(p["camera"][0])) for p in pairs}) == len(pairs)


def test_options_round_trip_and_a_plain_config_reads_as_before(camera_range):
    new = PairConfig(crop_px=64, crop_scheme="area", camera_range=camera_range)
    assert pair_config_from_dict(json.loads(json.dumps(new.to_dict()))) == new
    # the shipped cube model's card was written before the options existed (and before distractor_pool): the same
    # flags give its record, with nothing of the new options in it
    card = json.loads((MODELS / "cube" / "card.json").read_text())
    old = PairConfig(crop_px=64, max_translation_m=0.02, max_rotation_deg=float(np.degrees(np.radians(15.0))))
    record = json.loads(json.dumps(old.to_dict()))
    assert {k: record[k] for k in card["pairs"]} == card["pairs"] and set(record) - set(card["pairs"]) == {
        "distractor_pool"}
    assert pair_config_from_dict(record) == old
    assert "camera_range" not in old.to_dict() and "crop_scheme" not in old.to_dict()
    assert replace(old, crop_scheme="area").to_dict()["crop_scheme"] == "area"


def test_bad_range_file_is_refused_with_its_name(tmp_path):
    text = RANGE_FILE.read_text().replace("fx_px = [380.0, 1400.0]", "fx_px = [1400.0, 380.0]")
    bad = tmp_path / "range.toml"
    bad.write_text(text)
    with pytest.raises(InputError, match="fx_px"):
        load_camera_range(bad)
    bad.write_text(RANGE_FILE.read_text().replace("subpixel_rms = 0.08", "subpixel_rmss = 0.08"))
    with pytest.raises(InputError, match="subpixel_rmss"):
        load_camera_range(bad)
