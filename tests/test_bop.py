"""BOP format: round trips, every bad input, the dataset layouts readers accept, the masks, visibility by BOP's
rule, COCO annotations and test targets on hand-worked cases, and the real LM-O sample."""

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from synth_data.bop import coco, dataset, visibility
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


@needs_lmo
def test_lmo_rotations_are_kept_as_stored():
    # bop_toolkit scores the matrices as stored; the reader must not project them onto SO(3)
    raw = json.loads((LMO / "scene_gt.json").read_text())
    scene = bop.read_scene(LMO)
    worst = 0.0
    for im_id in scene.im_ids:
        for g, r in zip(scene.gt[im_id], raw[str(im_id)], strict=True):
            assert np.array_equal(g.T_cam_obj[:3, :3], np.reshape(r["cam_R_m2c"], (3, 3)))
            assert np.array_equal(g.T_cam_obj[:3, 3], np.asarray(r["cam_t_m2c"]) * bop.MM)
            worst = max(worst, float(np.abs(np.linalg.svd(g.T_cam_obj[:3, :3])[1] - 1).max()))
    assert 0.004 < worst < 0.01  # real annotations: singular values up to 1.0048


@needs_lmo
def test_downloaded_dataset_layouts_read_the_same(tmp_path):
    # the LM-O sample laid out as the downloads are (files linked, not copied): LM / LM-O / YCB-V / HOPE keep
    # DATASET/{camera.json, models/, test/NNNNNN/}; T-LESS has models_cad/, models_eval/, camera_primesense.json
    # and test_primesense/NNNNNN/
    def scene_files(dst: Path) -> None:
        dst.mkdir(parents=True)
        for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json", "rgb"):
            (dst / name).symlink_to(LMO / name)

    lmo = tmp_path / "lmo"
    scene_files(lmo / "test" / "000002")
    (lmo / "models").symlink_to(LMO / "models")
    (lmo / "camera.json").symlink_to(LMO / "camera.json")
    tless = tmp_path / "tless"
    scene_files(tless / "test_primesense" / "000002")
    for name in ("models_cad", "models_eval"):
        (tless / name).symlink_to(LMO / "models")
    (tless / "camera_primesense.json").symlink_to(LMO / "camera.json")
    (tless / "camera_kinect.json").symlink_to(LMO / "camera.json")
    ref = bop.read_scene(LMO)
    for path in (lmo, lmo / "test", lmo / "test" / "000002", tless, tless / "test_primesense" / "000002"):
        scene = bop.read_scene(path)
        assert scene.path.name == "000002" and scene.scene_id == 2, path
        assert scene.im_ids == ref.im_ids and scene.obj_ids == ref.obj_ids
        assert (scene.width, scene.height) == (640, 480)
        assert scene.models_info[9].diameter == ref.models_info[9].diameter
        assert scene.model_path(9).is_file() and scene.rgb_path(3) is not None
    assert bop.read_scene(tless).eval_model_path(9).parent.name == "models_eval"
    assert bop.read_scene(lmo).eval_model_path(9).parent.name == "models"
    assert ref.scene_id is None  # the sample's folder is named lmo_000002, not a bare scene id
    scene_files(lmo / "train_pbr" / "000000")
    with pytest.raises(BopFormatError, match=r"holds 2 scenes \(test/000002, train_pbr/000000\)"):
        bop.read_scene(lmo)
    (tmp_path / "empty").mkdir()
    with pytest.raises(BopFormatError, match="no BOP scene here"):
        bop.read_scene(tmp_path / "empty")


def test_masks_are_8_bit_255_and_named_by_image_and_annotation(tmp_path):
    assert bop.mask_name(7, 2) == "000007_000002.png"
    m = np.zeros((4, 5), bool)
    m[1:3, 2:4] = True
    path = bop.write_mask(tmp_path / "mask" / bop.mask_name(7, 2), m)
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint8 and raw.ndim == 2 and set(np.unique(raw)) == {0, 255}
    assert np.array_equal(bop.read_mask(path), m)


def test_visibility_by_the_depth_rule_worked_by_hand():
    # A 1 x 4 image, fx = fy = 100, cx = 0, cy = 0: pixel x has distance = z sqrt(1 + (x / 100)^2); the object
    # alone is at z = 0.500 m on all four pixels. The scene's depth:
    #   x = 0: 0.500 (the object itself)                          -> visible
    #   x = 1: 0.490, a finger 10 mm in front (< 15 mm: 0.500 * 1.00005 - 0.490 * 1.00005 = 0.0100 <= 0.015)
    #                                                             -> visible by BOP's rule
    #   x = 2: 0.480, 20 mm in front (0.0200 * sqrt(1.0004) = 0.02000 > 0.015)  -> hidden
    #   x = 3: 0     no measurement                               -> visible ("bop19": missing depth counts)
    # px_count_all 4 (the silhouette), valid 3 (x = 0, 1, 2 have depth), visib 3 -> visib_fract 0.75
    K = np.array([[100.0, 0, 0], [0, 100.0, 0], [0, 0, 1]])
    model = np.full((1, 4), 0.5)
    test = np.array([[0.5, 0.49, 0.48, 0.0]])
    v = visibility.gt_visibility(test, model, K)
    assert v.mask_visib.tolist() == [[True, True, False, True]] and v.mask.all()
    assert (v.info.px_count_all, v.info.px_count_valid, v.info.px_count_visib) == (4, 3, 3)
    assert v.info.visib_fract == 0.75
    assert v.info.bbox_obj == (0, 0, 3, 0) and v.info.bbox_visib == (0, 0, 3, 0)  # w = x_max - x_min
    # distance, not z: at x = 300 px the ray is sqrt(1 + 9) = 3.162 times longer than z
    assert visibility.distance_image(np.array([[0.0, 0.0, 0.0, 1.0]]), np.array(
        [[100.0, 0, -297], [0, 100, 0], [0, 0, 1]]))[0, 3] == pytest.approx(np.sqrt(10.0))
    # a truncated object: its whole silhouette, on a canvas padded by 2 px, has 6 pixels, 2 of them outside
    full = np.zeros((5, 8), bool)
    full[2, 2:6] = True
    full[2, 0:2] = True
    v = visibility.gt_visibility(test, model, K, full, pad=2)
    assert v.info.px_count_all == 6 and v.info.visib_fract == 0.5
    assert v.info.bbox_obj == (-2, 0, 5, 0)  # x from -2 (outside the image) to 3
    # nothing visible: both boxes -1
    v = visibility.gt_visibility(np.full((1, 4), 0.3), model, K)
    assert v.info.px_count_visib == 0 and v.info.bbox_obj == (-1, -1, -1, -1) == v.info.bbox_visib


def test_coco_rle_bbox_and_annotations_by_hand():
    # 3 x 2 mask, column-major pixels: column 0 = (0, 1, 1), column 1 = (1, 0, 0) -> 0 1 1 1 0 0
    # runs: zeros 1, ones 3, zeros 2 -> counts [1, 3, 2]
    m = np.array([[False, True], [True, False], [True, False]])
    assert coco.mask_rle(m) == {"counts": [1, 3, 2], "size": [3, 2]}
    # starting with a set pixel: a zero-length run of zeros first
    assert coco.mask_rle(~m)["counts"] == [0, 1, 3, 2]
    assert coco.mask_bbox(m) == [0, 0, 2, 3]  # w = x_max - x_min + 1 (pycoco_utils)
    visib = np.zeros((3, 2), bool)
    content = coco.scene_gt_coco("seq", "test", [1, 4], [
        {"im_id": 5, "file_name": "rgb/000005.png", "width": 2, "height": 3,
         "instances": [{"obj_id": 4, "visib_fract": 0.05, "mask": m, "mask_visib": m},
                       {"obj_id": 1, "visib_fract": 0.0, "mask": m, "mask_visib": visib}]},  # not visible: left out
        {"im_id": 9, "file_name": "rgb/000009.png", "width": 2, "height": 3,
         "instances": [{"obj_id": 1, "visib_fract": 0.5, "mask": m, "mask_visib": m}]}])
    assert set(content) == {"info", "licenses", "categories", "images", "annotations"}
    assert content["categories"] == [{"id": 1, "name": "1", "supercategory": "seq"},
                                     {"id": 4, "name": "4", "supercategory": "seq"}]
    assert [im["id"] for im in content["images"]] == [5, 9]
    assert [(a["id"], a["image_id"], a["category_id"], a["area"], a["ignore"]) for a in content["annotations"]] == [
        (1, 5, 4, 3, True), (2, 9, 1, 3, False)]  # 5 % visible -> ignore; ids count the written annotations


def test_targets_count_instances_at_least_10_percent_visible(tmp_path):
    # image 0: obj 1 at 50 % and at 10 % (counts: 10 % is not below 0.1), obj 2 at 9 % (left out);
    # image 1: only obj 2 at 9 % -> the image has no target
    info = lambda f: GtInfo((0, 0, 1, 1), (0, 0, 1, 1), 100, 100, int(100 * f), f)  # noqa: E731
    gt = {0: [GtPose(1, np.eye(4)), GtPose(2, np.eye(4)), GtPose(1, np.eye(4))], 1: [GtPose(2, np.eye(4))]}
    gt_info = {0: [info(0.5), info(0.09), info(0.1)], 1: [info(0.09)]}
    targets = dataset.image_targets(3, gt, gt_info)
    assert targets == [{"im_id": 0, "inst_count": 2, "obj_id": 1, "scene_id": 3}]
    path = dataset.write_targets(tmp_path / "test_targets_bop19.json", targets)
    assert path.read_text() == '[\n  {"im_id": 0, "inst_count": 2, "obj_id": 1, "scene_id": 3}\n]'


def test_models_carry_normals_and_models_eval_is_finer(tmp_path):
    import trimesh

    box = trimesh.creation.box(extents=[0.04, 0.06, 0.08])
    lay = dataset.DatasetLayout(tmp_path / "ds")
    info = ModelInfo(float(np.linalg.norm([0.04, 0.06, 0.08])), np.array([-0.02, -0.03, -0.04]),
                     np.array([0.04, 0.06, 0.08]))
    dataset.write_models(lay, {1: (box.vertices, box.faces, None)}, {1: info})
    header = (lay.models_dir / "obj_000001.ply").read_bytes().split(b"end_header")[0].decode()
    assert all(f"property float {n}" in header for n in ("nx", "ny", "nz"))
    verts, _ = bop.load_model_vertices(lay.models_dir / "obj_000001.ply")
    assert np.allclose(verts.max(axis=0) - verts.min(axis=0), [0.04, 0.06, 0.08])  # mm in the file, m read
    ev, ef = bop.load_model_vertices(lay.models_eval_dir / "obj_000001.ply")
    assert len(ev) > 100 * len(verts) / 8 and np.allclose(ev.max(axis=0) - ev.min(axis=0), [0.04, 0.06, 0.08])
    edges = np.linalg.norm(ev[ef[:, [1, 2, 0]]] - ev[ef], axis=2)
    assert edges.max() <= dataset.EVAL_EDGE_FRACTION * info.diameter + 1e-9
    for folder in (lay.models_dir, lay.models_eval_dir):
        assert bop.read_models_info(folder / "models_info.json")[1].diameter == pytest.approx(info.diameter)
