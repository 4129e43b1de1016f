"""Training pairs: labels, perturbation sizes, crop windows, depth storage, and data sets on disk."""

import hashlib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from qgait.errors import InputError
from synth_data.objects.mesh import load_model
from synth_data.renderer.raycast import render
from synth_data.training.dataset import DatasetSpec, generate, iter_pairs
from synth_data.training.pairs import (
    PairConfig,
    PairMaker,
    perturb_pose,
    relative_labels,
    sample_object_pose,
    sample_perturbation,
    stack_pairs,
    unstack_depth,
)

CFG = PairConfig()


@pytest.fixture(scope="module")
def cube():
    return load_model("cube")


@pytest.fixture(scope="module")
def cube_pairs(cube):
    maker = PairMaker(cube, CFG, seed=3)
    rng = np.random.default_rng(11)
    return [maker.make(rng) for _ in range(12)]


def test_perturb_pose_by_hand():
    T = np.eye(4)
    T[:3, 3] = (0.0, 0.0, 0.5)
    out = perturb_pose(T, np.array([0.01, 0.0, 0.0]), np.array([0.0, 0.0, np.pi / 2]))
    assert np.allclose(out[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]])  # 90 degrees about the camera z
    assert np.allclose(out[:3, 3], (0.01, 0.0, 0.5))
    d_t, d_rot = relative_labels(T, out)
    assert np.allclose(d_t, (0.01, 0, 0)) and np.allclose(d_rot, (0, 0, np.pi / 2))


def test_relative_labels_invert_perturb_pose_for_any_pose():
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        T[:3, 3] = rng.uniform(-0.2, 0.8, 3)
        d_t, d_rot = sample_perturbation(rng, 0.02, np.radians(15))
        d_t2, d_rot2 = relative_labels(T, perturb_pose(T, d_t, d_rot))
        assert np.allclose(d_t2, d_t) and np.allclose(d_rot2, d_rot)


def test_perturbations_never_exceed_the_maximum_and_are_not_all_tiny():
    rng = np.random.default_rng(1)
    t_max, r_max = 0.02, np.radians(15)
    draws = [sample_perturbation(rng, t_max, r_max) for _ in range(4000)]
    t = np.linalg.norm([d[0] for d in draws], axis=1)
    r = np.linalg.norm([d[1] for d in draws], axis=1)
    assert t.max() <= t_max and r.max() <= r_max
    # |N(0, s)| truncated at s has CDF (2 Phi(x/s) - 1) / (2 Phi(1) - 1): the median m solves
    # 2 Phi(m) - 1 = 0.6827 / 2, Phi(m) = 0.6707, m = 0.4418 s (8.8 mm and 6.6 degrees)
    assert np.median(t) == pytest.approx(0.4418 * t_max, rel=0.05)
    assert np.median(r) == pytest.approx(0.4418 * r_max, rel=0.05)
    assert t.max() > 0.98 * t_max  # the tail is reached
    dirs = np.array([d[0] for d in draws]) / t[:, None]
    assert np.linalg.norm(dirs.mean(axis=0)) < 0.05  # directions uniform on the sphere: mean ~ 0
    assert np.abs(dirs).mean(axis=0) == pytest.approx([0.5] * 3, abs=0.03)  # E|x| = 1/2 on the unit sphere


def test_pair_labels_are_consistent_with_the_two_poses(cube_pairs):
    for p in cube_pairs:
        T_A, T_B = p["T_A"].astype(float), p["T_B"].astype(float)
        assert np.abs(perturb_pose(T_A, p["d_t"], p["d_rot"]) - T_B).max() < 1e-5
        assert np.linalg.norm(p["d_t"]) <= CFG.max_translation_m + 1e-6
        assert np.linalg.norm(p["d_rot"]) <= np.radians(CFG.max_rotation_deg) + 1e-6
    mags = np.linalg.norm([p["d_t"] for p in cube_pairs], axis=1)
    assert mags.max() > 0.005  # not all tiny


def test_pair_arrays_have_the_crop_shape_and_types(cube_pairs):
    p = cube_pairs[0]
    assert p["obs_rgb"].shape == (128, 128, 3) and p["obs_rgb"].dtype == np.uint8
    assert p["ren_rgb"].shape == (128, 128, 3) and p["ren_rgb"].dtype == np.uint8
    assert p["obs_depth"].shape == (128, 128) and p["obs_depth"].dtype == np.float32
    assert p["window"].shape == (3,)
    # the observed depth is the sensor's (1 mm steps), the rendering is clean
    obs = p["obs_depth"][p["obs_depth"] > 0] * 1000
    assert np.abs(obs - np.round(obs)).max() < 1e-2
    ren = p["ren_depth"][p["ren_depth"] > 0] * 1000
    assert np.abs(ren - np.round(ren)).max() > 0.1


def test_object_distance_and_visibility(cube_pairs):
    for p in cube_pairs:
        assert 0.3 - 0.03 <= p["T_B"][2, 3] <= 0.8 + 0.03  # centre at 0.3-0.8 m (cube centre = origin)
    assert sum(int(p["obs_object_px"]) > 200 for p in cube_pairs) >= 8  # usually well visible


def test_crop_window_from_pose_A_contains_the_object_rendered_at_A(cube, cube_pairs):
    for p in cube_pairs:
        full = render(cube, p["T_A"].astype(float), CFG.intrinsics)
        rows, cols = np.nonzero(full.mask)
        x0, y0, side = (float(v) for v in p["window"])
        # the window spans pixel centres x0 .. x0 + side - 1 (its edge is half a pixel out)
        assert cols.min() >= x0 - 0.5 and cols.max() <= x0 + side - 0.5
        assert rows.min() >= y0 - 0.5 and rows.max() <= y0 + side - 0.5
        # and in the crop the rendering at A does not touch the border
        ren = p["ren_depth"] > 0
        assert ren.sum() > 500
        assert not (ren[0].any() or ren[-1].any() or ren[:, 0].any() or ren[:, -1].any())


def test_sampled_poses_keep_the_bounding_sphere_centre_in_range():
    sphere = load_model("sphere")
    rng = np.random.default_rng(5)
    zs = [sample_object_pose(sphere, CFG, rng)[2, 3] for _ in range(200)]
    assert min(zs) >= 0.3 and max(zs) <= 0.8 and max(zs) - min(zs) > 0.4


def test_depth_storage_round_trips_within_five_hundredths_of_a_millimetre():
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.16, 3.0, (2, 32, 32)).astype(np.float32)
    depth[:, :4] = 0.0
    pairs = [{"obs_depth": d, "ren_depth": d, "d_t": np.zeros(3, np.float32)} for d in depth]
    stacked = stack_pairs(pairs)
    assert stacked["obs_depth"].dtype == np.uint16 and stacked["obs_depth"].shape == (2, 32, 32)
    back = unstack_depth(stacked["obs_depth"])
    assert np.abs(back - depth).max() <= 0.05e-3 + 1e-7
    assert np.all(back[:, :4] == 0)
    assert unstack_depth(np.array([5000], np.uint16))[0] == pytest.approx(0.5)  # tenths of a millimetre


def sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def folder_digest(folder) -> dict[str, str]:
    return {p.name: sha(p) for p in sorted(folder.iterdir())}


SMALL = PairConfig(crop_px=48)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_same_seed_same_bytes_whatever_the_workers_and_resume_recreates_a_shard(cube, tmp_path):
    spec = DatasetSpec(n_pairs=12, seed=7, shard_size=6, cfg=SMALL)
    a, b = tmp_path / "a", tmp_path / "b"
    meta = generate(cube, a, spec, workers=1, progress=False)
    generate(cube, b, spec, workers=2, progress=False)
    assert meta["shards"] == ["shard_00000.npz", "shard_00001.npz"]
    assert sorted(p.name for p in a.iterdir()) == ["metadata.json", "shard_00000.npz", "shard_00001.npz"]
    assert folder_digest(a) == folder_digest(b)
    shards = list(iter_pairs(a))
    assert [len(s["d_t"]) for s in shards] == [6, 6] and shards[0]["obs_depth"].dtype == np.float32
    assert not np.array_equal(shards[0]["obs_rgb"], shards[1]["obs_rgb"])  # shards draw different pairs

    c = tmp_path / "c"
    generate(cube, c, DatasetSpec(n_pairs=12, seed=8, shard_size=6, cfg=SMALL), workers=1, progress=False)
    assert sha(c / "shard_00000.npz") != sha(a / "shard_00000.npz")

    before = folder_digest(a)
    (a / "shard_00001.npz").unlink()
    kept = (a / "shard_00000.npz").stat().st_mtime_ns
    generate(cube, a, spec, workers=1, progress=False)
    assert folder_digest(a) == before
    assert (a / "shard_00000.npz").stat().st_mtime_ns == kept  # the finished shard was not redone


@pytest.mark.timeout(60)
def test_a_folder_made_with_another_seed_is_refused(cube, tmp_path):
    spec = DatasetSpec(n_pairs=2, seed=1, shard_size=2, cfg=SMALL)
    generate(cube, tmp_path, spec, workers=1, progress=False)
    before = folder_digest(tmp_path)
    with pytest.raises(InputError, match="other settings"):
        generate(cube, tmp_path, DatasetSpec(n_pairs=2, seed=2, shard_size=2, cfg=SMALL), workers=1, progress=False)
    assert folder_digest(tmp_path) == before
    (tmp_path / "metadata.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        generate(cube, tmp_path, spec, workers=1, progress=False)


def test_distractors_come_from_a_seeded_pool_built_once(cube):
    a, b = PairMaker(cube, CFG, seed=3), PairMaker(cube, CFG, seed=3)
    assert len(a.distractors) == CFG.distractor_pool
    assert [m.uid for m in a.distractors] == [m.uid for m in b.distractors]  # the pool depends on the seed only
    assert len({m.uid for m in a.distractors}) == CFG.distractor_pool  # all different
    other = PairMaker(cube, CFG, seed=4)
    assert [m.uid for m in other.distractors] != [m.uid for m in a.distractors]


def test_pair_shards_read_back_as_written_and_repeat_byte_for_byte(tmp_path):
    from synth_data.training.dataset import PAIR_SHARD_LEVEL, PAIR_SHARD_STORED
    from synth_data.training.shards import read_npz, write_npz

    def write_pair_shard(path, arrays):
        write_npz(path, arrays, level=PAIR_SHARD_LEVEL, stored=PAIR_SHARD_STORED)

    rng = np.random.default_rng(0)
    arrays = {"obs_rgb": rng.integers(0, 256, (2, 8, 8, 3), dtype=np.uint8),
              "obs_depth": rng.integers(0, 9000, (2, 8, 8), dtype=np.uint16), "d_t": rng.random((2, 3), np.float32)}
    write_pair_shard(tmp_path / "a.npz", arrays)
    write_pair_shard(tmp_path / "b.npz", arrays)
    back = read_npz(tmp_path / "a.npz")
    assert sorted(back) == sorted(arrays)
    assert all(np.array_equal(back[k], v) and back[k].dtype == v.dtype for k, v in arrays.items())
    assert sha(tmp_path / "a.npz") == sha(tmp_path / "b.npz")
    assert not list(tmp_path.glob("*.partial"))
