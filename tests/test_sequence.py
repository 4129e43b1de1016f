"""BOP datasets of tracking sequences: motion, the dataset's layout and files, ground truth against the pixels,
visibility by BOP's rule, resume, the benchmark."""

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from qgait.errors import InputError
from synth_data.bop import scene as bop
from synth_data.bop import sequence
from synth_data.bop.visibility import distance_image
from synth_data.objects.mesh import load_model
from synth_data.renderer.raycast import Light
from synth_data.scene import motion
from synth_data.scene.hand_scene import bbox_xywh, make_setup, render_object_alone
from synth_data.scene.motion import SequenceConfig

SHORT = SequenceConfig(n_frames=30, start_pause_s=0.0, perturbations_per_s=2.0, first_perturbation_s=0.1)
"""30 frames (0.5 s): a stroke from the first frame and one perturbation between 0.1 s and 0.2 s."""
SEED = 5


@pytest.fixture(scope="module")
def cube():
    return load_model("cube")


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory, cube):
    out = tmp_path_factory.mktemp("seq") / "cube"
    sequence.generate_sequence(cube, out, SHORT, seed=SEED, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def scene_dir(dataset_dir):
    return dataset_dir / "test" / "000001"


def angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(R).magnitude()))


# ------------------------------------------------------------------------------------------ motion (fast)


def long_track(seed: int = 0) -> motion.Track:
    return motion.gait_track(SequenceConfig(), np.random.default_rng(seed), radius_m=0.04)


def test_strokes_rotate_about_hand_x_and_z():
    tr = long_track()
    strokes = [e for e in tr.events if e["kind"] == "stroke" and e["frames"][1] - e["frames"][0] >= 10]
    assert {e["axis"] for e in strokes} == {"x", "z"}
    for e in strokes:
        a, b = e["frames"]
        if any(p == "perturbation" for p in tr.phase[a:b + 1]):
            continue
        rotvec = Rotation.from_matrix(tr.R_hand_obj[b] @ tr.R_hand_obj[a - 1].T).as_rotvec()
        axis = motion.AXES[e["axis"]]
        assert abs(rotvec @ axis) > 0.95 * np.linalg.norm(rotvec), e  # drift about y is small beside it
        assert np.degrees(abs(rotvec @ axis)) == pytest.approx(abs(e["angle_deg"]), abs=1.0)
        speed = abs(e["angle_deg"]) / ((b - a + 1) / 60.0)
        assert 12.0 < speed < 50.0  # gaiting speeds: 15-45 deg/s mean, rounding of the stroke length


def test_perturbation_frames_show_the_jump():
    tr = long_track()
    perts = [e for e in tr.events if e["kind"] == "perturbation"]
    assert len(perts) == round(0.3 * 10)  # 0.3 per second over 10 s
    assert {e["type"] for e in perts} == {"push", "twist"}  # they alternate
    T = tr.T_hand_obj
    for e in perts:
        a, b = e["frames"]
        assert b - a + 1 <= 2  # within a frame or two
        if e["type"] == "push":
            moved = np.linalg.norm(tr.centre_hand[b] - tr.centre_hand[a - 1])
            assert 0.009 < moved < 0.022, e
        else:
            turned = angle_deg(T[b, :3, :3] @ T[a - 1, :3, :3].T)
            assert 9.0 < turned < 21.0, e
    # strokes and pauses move little per frame: the peak of a sin^2 stroke profile is 2 x 45 deg/s / 60 Hz
    steps = [angle_deg(T[k, :3, :3] @ T[k - 1, :3, :3].T) for k in range(1, len(T))
             if tr.phase[k] in ("stroke_x", "stroke_z", "pause")]
    assert max(steps) < 2.0


def test_drift_is_slow_and_regrasps_jump_a_few_degrees():
    tr = long_track(3)
    R = tr.R_hand_obj
    pauses = [k for k in range(1, len(R)) if tr.phase[k] == tr.phase[k - 1] == "pause"]
    assert len(pauses) > 60
    # drift only: two sines of 3 deg amplitude with periods >= 6 s -> <= 2 * 3 * 2pi / 6 deg/s = 0.105 deg/frame
    assert max(angle_deg(R[k] @ R[k - 1].T) for k in pauses) < 0.11
    for e in tr.events:
        if e["kind"] == "regrasp" and e["frames"][1] - e["frames"][0] == 2:
            a, b = e["frames"]
            if "perturbation" not in tr.phase[a:b + 1]:
                assert angle_deg(R[b] @ R[a - 1].T) == pytest.approx(e["jump_deg"], abs=0.3)
                assert 1.7 < e["jump_deg"] < 5.0


def test_track_is_seeded():
    a, b, c = long_track(1), long_track(1), long_track(2)
    assert np.array_equal(a.T_hand_obj, b.T_hand_obj) and a.events == b.events
    assert not np.allclose(a.T_hand_obj, c.T_hand_obj)


def test_fingers_follow_the_gait():
    cfg = SequenceConfig()
    tr = long_track()
    rest = motion.rest_contacts(cfg, np.random.default_rng(0), tr)
    dirs, reach = motion.finger_contacts(tr, rest, cfg.release_factor)
    k = next(i for i in range(len(tr.phase)) if tr.phase[i] == "stroke_z" and abs(tr.gait_angle_rad[i]) > 0.1)
    Rz = Rotation.from_rotvec([0, 0, tr.gait_angle_rad[k]]).as_matrix()
    assert np.allclose(dirs[k, :2], rest[k, :2] @ Rz.T)  # the coupled pair turns with the palm rotary
    assert np.allclose(reach[k], [1, 1, cfg.release_factor, cfg.release_factor])  # the other pair lets go
    k = next(i for i in range(len(tr.phase)) if tr.phase[i] == "stroke_x" and abs(tr.gait_angle_rad[i]) > 0.1)
    Rx = Rotation.from_rotvec([tr.gait_angle_rad[k], 0, 0]).as_matrix()
    assert np.allclose(dirs[k, 2:], rest[k, 2:] @ Rx.T) and np.allclose(dirs[k, :2], rest[k, :2])
    pause = tr.phase.index("pause", 40)
    assert np.allclose(dirs[pause], rest[pause]) and np.all(reach[pause] == 1)
    # a regrasp takes new contacts: the elevations change over its frames and nowhere else
    elevation = np.degrees(np.arcsin(rest[:, :, 2]))
    changed = {k for k in range(1, len(elevation)) if not np.allclose(elevation[k], elevation[k - 1])}
    assert changed and changed <= set(tr.event_frames("regrasp"))
    assert elevation.min() >= -10.0 and elevation.max() <= 40.0 and elevation.max() > 25.0


# ------------------------------------------------------------------------------------------ the scene files


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_bop_dataset_layout_and_poses_read_back(dataset_dir, scene_dir, cube):
    for name in ("camera.json", "models/obj_000001.ply", "models/models_info.json", "models_eval/obj_000001.ply",
                 "models_eval/models_info.json", "test_targets_bop19.json"):
        assert (dataset_dir / name).is_file(), name
    for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json", "scene_gt_coco.json",
                 "sequence_meta.json"):
        assert (scene_dir / name).is_file(), name
    assert sorted(p.name for p in dataset_dir.iterdir()) == ["camera.json", "models", "models_eval", "test",
                                                             "test_targets_bop19.json"]
    assert sorted(p.name for p in (dataset_dir / "test").iterdir()) == ["000001"]
    for folder, names in (("rgb", [f"{k:06d}.png" for k in range(30)]), ("depth", [f"{k:06d}.png" for k in range(30)]),
                          ("mask", [f"{k:06d}_000000.png" for k in range(30)]),
                          ("mask_visib", [f"{k:06d}_000000.png" for k in range(30)])):
        assert sorted(p.name for p in (scene_dir / folder).iterdir()) == names, folder
    assert not (scene_dir / ".progress").exists()
    assert not list(dataset_dir.rglob(".*"))  # no temporaries
    scene = bop.read_scene(dataset_dir)  # the dataset folder names its one scene
    assert scene.path == scene_dir and scene.scene_id == 1
    assert scene.im_ids == list(range(30)) and scene.obj_ids == [1] and (scene.width, scene.height) == (640, 480)
    setup = make_setup(cube, SHORT, SEED)
    for k in range(30):
        T = setup.T_cam_hand @ setup.T_hand_obj[k]
        assert np.allclose(scene.gt[k][0].T_cam_obj, T, atol=1e-7)
        assert scene.cameras[k].depth_scale == 1.0 and np.allclose(scene.cameras[k].K, SHORT.intrinsics.K)
    z = [scene.gt[k][0].T_cam_obj[2, 3] for k in range(30)]
    assert min(z) > 0.35 and max(z) < 0.5  # the palm 0.45 m away, the object above it, toward the camera
    info = scene.models_info[1]
    assert info.diameter == pytest.approx(0.05 * np.sqrt(3))  # the 5 cm cube's space diagonal
    assert np.allclose(info.size_xyz, 0.05) and not info.is_symmetric
    verts, _ = bop.load_model_vertices(scene.model_path(1))
    assert np.allclose(verts.max(axis=0) - verts.min(axis=0), 0.05, atol=1e-6)
    header = scene.model_path(1).read_bytes().split(b"end_header")[0].decode()
    assert all(f"property float {n}" in header for n in ("nx", "ny", "nz"))  # bop_toolkit's Phong renderer
    ev, _ = bop.load_model_vertices(scene.eval_model_path(1))
    assert scene.eval_model_path(1).parent.name == "models_eval" and len(ev) > 10 * len(verts)
    meta = json.loads((scene_dir / "sequence_meta.json").read_text())
    assert meta["seed"] == SEED and meta["object"]["sha256"] == cube.sha256
    assert meta["timestamps_s"][:3] == [0.0, 1 / 60, 2 / 60]
    assert [e["kind"] for e in meta["events"]].count("perturbation") == 1
    depth = bop.read_depth(scene.depth_path(3), 1.0)
    assert depth.dtype == np.float32 and 0.3 < np.median(depth[depth > 0]) < 1.5
    cam = json.loads((dataset_dir / "camera.json").read_text())
    assert (cam["width"], cam["height"], cam["fx"]) == (640, 480, 615.0)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_targets_and_coco_json(dataset_dir, scene_dir):
    scene = bop.read_scene(scene_dir)
    targets = json.loads((dataset_dir / "test_targets_bop19.json").read_text())
    visible = [k for k in range(30) if scene.gt_info[k][0].visib_fract >= 0.1]
    assert targets == [{"im_id": k, "inst_count": 1, "obj_id": 1, "scene_id": 1} for k in visible]
    c = json.loads((scene_dir / "scene_gt_coco.json").read_text())
    assert set(c) == {"info", "licenses", "categories", "images", "annotations"}
    assert c["categories"] == [{"id": 1, "name": "1", "supercategory": "cube"}]
    assert [im["id"] for im in c["images"]] == visible
    assert all((scene_dir / im["file_name"]).is_file() and (im["width"], im["height"]) == (640, 480)
               for im in c["images"])
    for ann in c["annotations"]:
        k = ann["image_id"]
        visib = bop.read_mask(scene.mask_path(k, 0, visible=True))
        counts = ann["segmentation"]["counts"]
        assert ann["segmentation"]["size"] == [480, 640] and sum(counts) == 480 * 640
        assert sum(counts[1::2]) == ann["area"] == int(visib.sum()) == scene.gt_info[k][0].px_count_visib
        assert ann["category_id"] == 1 and ann["iscrowd"] == 0 and ann["ignore"] is False


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_depth_matches_the_object_at_its_gt_pose(scene_dir, cube):
    scene = bop.read_scene(scene_dir)
    for k in (0, 9, 18, 29):
        T = scene.gt[k][0].T_cam_obj
        clean = render_object_alone(cube, T, SHORT.intrinsics, Light())[0].depth
        measured = bop.read_depth(scene.depth_path(k), scene.cameras[k].depth_scale)
        both = (clean > 0) & (measured > 0)
        visible = both & (measured > clean - 0.01)  # not behind a finger
        diff = np.abs(measured[visible] - clean[visible])
        assert visible.sum() > 0.5 * (clean > 0).sum()
        assert np.median(diff) < 0.003, k
        assert np.mean(diff < 0.005) > 0.9


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_gt_info_and_masks_follow_bop_s_depth_rule(scene_dir, cube):
    scene = bop.read_scene(scene_dir)
    K = SHORT.intrinsics.K
    occlusion = []
    for k in range(30):
        gi = scene.gt_info[k][0]
        alone, full, pad = render_object_alone(cube, scene.gt[k][0].T_cam_obj, SHORT.intrinsics, Light())
        mask, visib = (bop.read_mask(scene.mask_path(k, 0, visible=v)) for v in (False, True))
        # the rule, recomputed from the files: distances, 15 mm, missing depth visible
        stored = bop.read_depth(scene.depth_path(k), 1.0).astype(np.float64)
        d_test, d_model = distance_image(stored, K), distance_image(alone.depth, K)
        rule = (d_model > 0) & ((d_model.astype(np.float32) - d_test.astype(np.float32) <= np.float32(0.015))
                                | (d_test == 0))
        assert np.array_equal(visib, rule) and np.array_equal(mask, alone.depth > 0), k
        assert gi.px_count_all == int(full.sum()) and gi.px_count_visib == int(visib.sum())
        assert gi.px_count_valid == int(np.count_nonzero(mask & (stored > 0)))
        assert list(gi.bbox_obj) == bbox_xywh(full, pad)
        assert gi.visib_fract == pytest.approx(gi.px_count_visib / gi.px_count_all)
        assert gi.px_count_valid <= gi.px_count_all and gi.px_count_visib <= gi.px_count_all
        x, y, w, h = gi.bbox_visib
        bx, by, bw, bh = gi.bbox_obj
        assert bx <= x and by <= y and x + w <= bx + bw and y + h <= by + bh
        occlusion.append(1 - gi.visib_fract)
    # the rule sees through fingers that touch the surface and through depth holes, so it hides less than the
    # renderer's instance mask (at most 40 % hidden, SequenceConfig.max_occlusion)
    assert max(occlusion) <= SHORT.max_occlusion + 1e-9
    assert max(occlusion) > 0.02  # but the fingers do hide some of it


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_resume_keeps_frames_and_remakes_the_same_bytes(dataset_dir, cube, tmp_path):
    copy = tmp_path / dataset_dir.name  # the dataset's name (its folder's) is in scene_gt_coco.json
    shutil.copytree(dataset_dir, copy)
    s = "test/000001/"
    kept = (copy / s / "rgb" / "000001.png").stat().st_mtime_ns
    names = [s + p for p in ("rgb/000004.png", "depth/000004.png", "rgb/000017.png", "depth/000017.png",
                             "mask_visib/000017_000000.png", "scene_gt_info.json", "scene_gt_coco.json")]
    names += ["test_targets_bop19.json", "models/obj_000001.ply", "models_eval/obj_000001.ply"]
    originals = {p: (copy / p).read_bytes() for p in names}
    for p in (s + "rgb/000004.png", s + "depth/000017.png", s + "mask_visib/000017_000000.png"):
        (copy / p).unlink()
    sequence.generate_sequence(cube, copy, SHORT, seed=SEED, workers=1, progress=False)
    assert (copy / s / "rgb" / "000001.png").stat().st_mtime_ns == kept  # untouched
    for p, data in originals.items():
        assert (copy / p).read_bytes() == data, p  # same seed, same bytes
    assert sequence.is_complete(copy)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_other_settings_are_refused(dataset_dir, scene_dir, cube, tmp_path):
    before = (scene_dir / "sequence_meta.json").read_bytes()
    with pytest.raises(InputError, match="other settings"):
        sequence.generate_sequence(cube, dataset_dir, SHORT, seed=SEED + 1, progress=False)
    with pytest.raises(InputError, match="other settings"):
        sequence.generate_sequence(cube, dataset_dir, replace(SHORT, n_frames=31), seed=SEED, progress=False)
    assert (scene_dir / "sequence_meta.json").read_bytes() == before
    old = tmp_path / "flat"  # a sequence of format 1: scene files beside camera.json
    old.mkdir()
    (old / "sequence_meta.json").write_text("{}")
    with pytest.raises(InputError, match="old flat layout"):
        sequence.generate_sequence(cube, old, SHORT, seed=SEED, progress=False)


def test_cli_bad_input_exit_2(tmp_path, capsys):
    from qgait.errors import run_cli
    from synth_data import render

    code = run_cli(render.main, ["--mesh", "cube", "--sequence", "--frames", "0", "--out", str(tmp_path / "s")])
    assert code == 2 and "at least 1 frame" in capsys.readouterr().err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("not a sequence")
    code = run_cli(render.main, ["--mesh", "cube", "--sequence", "--frames", "2", "--out", str(tmp_path / "full")])
    assert code == 2 and "not empty" in capsys.readouterr().err
    (tmp_path / "bad.toml").write_text("[sequence]\nmax_occlusion = 1.5\n")
    code = run_cli(render.main, ["--mesh", "cube", "--sequence", "--out", str(tmp_path / "b"),
                                 "--config", str(tmp_path / "bad.toml")])
    assert code == 2 and "max_occlusion = 1.5" in capsys.readouterr().err and not (tmp_path / "b").exists()


# ------------------------------------------------------------------------------------------ the benchmark


def test_benchmark_objects_table():
    from tracking import benchmark

    assert list(benchmark.BENCHMARK_OBJECTS) == ["cube", "sphere", "bunny", "duck", "truck"]
    for spec in benchmark.BENCHMARK_OBJECTS.values():
        assert spec["mesh"] in ("cube", "sphere") or Path(spec["mesh"]).is_file()
    assert [n for n, s in benchmark.BENCHMARK_OBJECTS.items() if s["symmetric"]] == ["sphere"]
    assert benchmark.frames_lost_after(np.arange(10), np.arange(10) % 2 == 0, [2, 5], 4) == [2, 2]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_benchmark_scores_a_perfect_tracker(dataset_dir, tmp_path):
    from tracking import benchmark

    scene = bop.read_scene(dataset_dir)

    class Replay:
        def init(self, frame, T, source="ground_truth"):
            assert frame.intrinsics.fx == 615.0 and frame.depth.shape == (480, 640)  # a tracking.runtime.frame.Frame

        def update(self, frame):
            return type("E", (), {"T_cam_obj": scene.gt[frame.index][0].T_cam_obj, "state": "tracking"})()

    row = benchmark.score_scene(dataset_dir, Replay(), tmp_path / "bench")
    # the init frame (the first, at the ground truth) is not scored
    assert row["frames"] == 29 and row["add_auc"] > 99.9 and row["within_2deg_2mm_pct"] == 100.0
    assert row["perturbations"] == 1 and row["lost_after_perturbation_frames"] == [0]
    assert row["rate_hz"] > 0 and (tmp_path / "bench" / "per_frame.csv").is_file()
