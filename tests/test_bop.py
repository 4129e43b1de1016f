"""BOP format: round trips, every bad input, and the real LM-O sample."""

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from synth_data.bop import scene as bop
from synth_data.bop.scene import BopFormatError, CameraInfo, GtInfo, GtPose, ModelInfo

LMO = Path(__file__).resolve().parents[1].parent / "shared" / "bop_samples" / "lmo_000002"
K = np.array([[600.0, 0.0, 319.5], [0.0, 601.0, 239.5], [0.0, 0.0, 1.0]])


def pose(rotvec, t_m) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t_m
    return T


def write_small_scene(d: Path) -> dict:
    ids = [2, 10]  # "2" must come before "10" in the files
    cams = {2: CameraInfo(K, 0.1), 10: CameraInfo(K, 0.1, T_cam_world=pose([0.1, 0.2, 0.3], [0.01, 0.02, 0.5]))}
    gt = {
        i: [GtPose(3, pose([0.3, -0.2, 0.1 * i], [0.01, -0.02, 0.45])), GtPose(7, pose([0, 0, 0.5], [0, 0, 0.6]))]
        for i in ids
    }
    info = {i: [GtInfo((10, 20, 30, 40), (12, 22, 20, 30), 1000, 990, 600, 0.6)] * 2 for i in ids}
    models = {
        3: ModelInfo(0.1, np.array([-0.04, -0.03, -0.02]), np.array([0.08, 0.06, 0.04])),
        7: ModelInfo(
            0.05,
            np.array([-0.01, -0.01, -0.02]),
            np.array([0.02, 0.02, 0.04]),
            symmetries_discrete=[pose([0, 0, np.pi], [0.001, 0, 0])],
            symmetries_continuous=[(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.002]))],
        ),
    }
    bop.write_scene_camera(d / "scene_camera.json", cams)
    bop.write_scene_gt(d / "scene_gt.json", gt)
    bop.write_scene_gt_info(d / "scene_gt_info.json", info)
    bop.write_models_info(d / "models" / "models_info.json", models)
    return {"cams": cams, "gt": gt, "info": info, "models": models}


def test_round_trip_write_read(tmp_path):
    ref = write_small_scene(tmp_path)
    scene = bop.read_scene(tmp_path)
    assert scene.im_ids == [2, 10]
    assert scene.obj_ids == [3, 7]
    np.testing.assert_allclose(scene.cameras[10].K, K)
    assert scene.cameras[2].depth_scale == 0.1
    assert scene.cameras[2].T_cam_world is None
    np.testing.assert_allclose(scene.cameras[10].T_cam_world, ref["cams"][10].T_cam_world, atol=1e-12)
    for i in (2, 10):
        for got, want in zip(scene.gt[i], ref["gt"][i], strict=True):
            assert got.obj_id == want.obj_id
            np.testing.assert_allclose(got.T_cam_obj, want.T_cam_obj, atol=1e-12)
        assert scene.gt_info[i] == ref["info"][i]
    m7 = scene.models_info[7]
    assert m7.diameter == pytest.approx(0.05)
    np.testing.assert_allclose(m7.size_xyz, [0.02, 0.02, 0.04])
    np.testing.assert_allclose(m7.symmetries_discrete[0], ref["models"][7].symmetries_discrete[0], atol=1e-12)
    np.testing.assert_allclose(m7.symmetries_continuous[0][1], [0, 0, 0.002])
    assert m7.is_symmetric and not scene.models_info[3].is_symmetric


def test_files_are_in_mm_and_laid_out_as_bop_toolkit(tmp_path):
    write_small_scene(tmp_path)
    text = (tmp_path / "scene_gt.json").read_text()
    lines = text.split("\n")
    assert lines[0] == "{" and lines[-1] == "}"
    assert lines[1].startswith('  "2": [{"cam_R_m2c": ') and lines[2].startswith('  "10": ')
    gt = json.loads(text)
    assert gt["2"][0]["cam_t_m2c"] == pytest.approx([10.0, -20.0, 450.0])  # 0.45 m -> 450 mm
    cam = json.loads((tmp_path / "scene_camera.json").read_text())
    assert sorted(cam["10"]) == ["cam_K", "cam_R_w2c", "cam_t_w2c", "depth_scale"]
    assert cam["10"]["cam_t_w2c"] == pytest.approx([10.0, 20.0, 500.0])
    info = json.loads((tmp_path / "models" / "models_info.json").read_text())
    assert info["3"]["diameter"] == pytest.approx(100.0)
    assert info["7"]["symmetries_discrete"][0][3] == pytest.approx(1.0)  # 1 mm
    assert info["7"]["symmetries_continuous"][0]["offset"] == pytest.approx([0.0, 0.0, 2.0])
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary files left behind


def test_depth_png_round_trip(tmp_path):
    depth = np.array([[0.5123, 0.0], [np.nan, 1.2]], dtype=np.float32)
    p = bop.write_depth(tmp_path / "depth" / "000000.png", depth, depth_scale=0.1)
    import cv2

    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[0, 0] == 5123 and raw[1, 1] == 12000 and raw[1, 0] == 0
    back = bop.read_depth(p, 0.1)
    assert back.dtype == np.float32
    np.testing.assert_allclose(back, [[0.5123, 0.0], [0.0, 1.2]], atol=1e-6)
    with pytest.raises(ValueError, match="does not fit"):
        bop.write_depth(tmp_path / "far.png", np.full((2, 2), 70.0), depth_scale=1.0)


def test_rgb_round_trip_keeps_channel_order(tmp_path):
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 200  # red
    p = bop.write_rgb(tmp_path / "rgb" / bop.image_name(7), rgb)
    assert p.name == "000007.png"
    np.testing.assert_array_equal(bop.read_rgb(p), rgb)


def _break(d: Path, name: str, edit) -> None:
    p = d / name
    data = json.loads(p.read_text())
    edit(data)
    p.write_text(json.dumps(data))


@pytest.mark.parametrize(
    "name, edit, match",
    [
        (
            "scene_gt.json",
            lambda g: g["10"][0].__setitem__("cam_R_m2c", [float("nan")] + [0.0] * 8),
            r"scene_gt\.json: image 10 annotation 0.*NaN",
        ),
        (
            "scene_gt.json",
            lambda g: g["2"][1].__setitem__("cam_R_m2c", [1.1, 0, 0, 0, 1, 0, 0, 0, 1]),
            r"scene_gt\.json: image 2 annotation 1 \(obj_id 7\).*not orthonormal",
        ),
        (
            "scene_gt.json",
            lambda g: g["2"][1].__setitem__("cam_R_m2c", [-1.0, 0, 0, 0, 1, 0, 0, 0, 1]),
            r"scene_gt\.json: image 2.*reflection",
        ),
        (
            "scene_gt.json",
            lambda g: g["2"][0].__setitem__("cam_t_m2c", [1.0, 2.0]),
            r"scene_gt\.json: image 2 annotation 0.*translation: expected 3",
        ),
        ("scene_gt.json", lambda g: g["2"][0].pop("obj_id"), r"scene_gt\.json: image 2 annotation 0: missing 'obj_id'"),
        ("scene_gt.json", lambda g: g.__setitem__("11", g["10"]), r"scene_gt\.json: image ids disagree.*11"),
        ("scene_camera.json", lambda c: c.pop("10"), r"scene_gt\.json: image ids disagree.*10 have poses"),
        ("scene_camera.json", lambda c: c["2"].__setitem__("cam_K", [1, 2, 3]), r"scene_camera\.json: image 2 cam_K"),
        ("scene_gt_info.json", lambda c: c["2"].pop(), r"scene_gt_info\.json: image 2 has 1 entries"),
        ("models/models_info.json", lambda m: m["3"].pop("diameter"), r"models_info\.json: obj_id 3: missing"),
    ],
)
def test_bad_input_names_file_and_entry(tmp_path, name, edit, match):
    write_small_scene(tmp_path)
    _break(tmp_path, name, edit)
    with pytest.raises(BopFormatError, match=match):
        bop.read_scene(tmp_path)


def test_malformed_json_and_missing_files(tmp_path):
    write_small_scene(tmp_path)
    p = tmp_path / "scene_gt.json"
    p.write_text(p.read_text()[:-20])
    with pytest.raises(BopFormatError, match=r"scene_gt\.json: malformed JSON at line"):
        bop.read_scene(tmp_path)
    p.unlink()
    with pytest.raises(BopFormatError, match=r"scene_gt\.json: file not found"):
        bop.read_scene(tmp_path)
    with pytest.raises(BopFormatError, match="scene folder not found"):
        bop.read_scene(tmp_path / "nope")
    assert issubclass(BopFormatError, ValueError)


def test_model_units_check(tmp_path):
    info = ModelInfo(0.1, np.full(3, -0.05), np.full(3, 0.1))
    verts_mm_ok = np.array([[-50.0, -50, -50], [50, 50, 50]]) * bop.MM
    bop.check_model_units("m.ply", verts_mm_ok, info)
    verts_in_metres = verts_mm_ok * bop.MM  # a model stored in metres read as mm
    with pytest.raises(BopFormatError, match=r"m\.ply: model extent .* disagrees"):
        bop.check_model_units("m.ply", verts_in_metres, info)
    with pytest.raises(BopFormatError, match=r"m\.ply: .*metres or another unit"):
        bop.check_model_units("m.ply", verts_in_metres, None)


needs_lmo = pytest.mark.skipif(not LMO.is_dir(), reason=f"{LMO} not present (shared/ beside the clone)")


@needs_lmo
def test_lmo_sample_loads():
    scene = bop.read_scene(LMO)
    assert len(scene.im_ids) == 200
    assert scene.obj_ids == [1, 5, 6, 8, 9, 10, 11, 12]
    assert (scene.width, scene.height) == (640, 480)
    assert scene.cameras[3].K[0, 0] == pytest.approx(572.4114)
    assert scene.models_info[9].diameter == pytest.approx(0.108999)
    assert len(scene.models_info[10].symmetries_discrete) == 1
    with_images = [i for i in scene.im_ids if scene.rgb_path(i) is not None]
    assert with_images == [3, 8, 17, 27, 36, 38, 39, 41]
    assert bop.read_rgb(scene.rgb_path(3)).shape == (480, 640, 3)
    # metres inside: the ape of image 3 is 1.11 m away (1112.8 mm in the file)
    assert scene.gt[3][0].T_cam_obj[2, 3] == pytest.approx(1.11283112737)


@needs_lmo
def test_lmo_duck_projected_at_gt_matches_bbox_obj():
    scene = bop.read_scene(LMO)
    verts, _ = bop.load_model_vertices(scene.model_path(9))
    bop.check_model_units(scene.model_path(9), verts, scene.models_info[9])
    checked, checked_with_image = 0, 0
    for im_id in scene.im_ids:
        for g, info in zip(scene.gt[im_id], scene.gt_info[im_id], strict=True):
            if g.obj_id != 9:
                continue
            p = verts @ g.T_cam_obj[:3, :3].T + g.T_cam_obj[:3, 3]
            uv = p @ scene.cameras[im_id].K.T
            uv = uv[:, :2] / uv[:, 2:]
            x0, y0 = np.maximum(uv.min(axis=0), 0)
            x1, y1 = np.minimum(uv.max(axis=0), [639, 479])
            # bop_toolkit's calc_2d_bbox: (x_min, y_min, x_max - x_min, y_max - y_min) of the silhouette
            assert np.abs(np.array([x0, y0, x1 - x0, y1 - y0]) - info.bbox_obj).max() < 3.0, im_id
            checked += 1
            checked_with_image += scene.rgb_path(im_id) is not None
    assert checked == 188 and checked_with_image == 8
