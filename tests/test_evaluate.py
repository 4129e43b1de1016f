"""The evaluator on a tiny synthetic BOP scene made here: perfect scores, known errors, bad inputs, plots."""

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from synth_data.bop import scene as bop
from synth_data.bop.scene import CameraInfo, GtInfo, GtPose, ModelInfo
from tracking import evaluate
from tracking.offline.poselog import (
    BopEstimate,
    PoseRecord,
    read_bop_results,
    read_pose_log,
    write_bop_results,
    write_pose_log,
)

REPO = Path(__file__).resolve().parents[1]
LMO = REPO.parent / "shared" / "bop_samples" / "lmo_000002"
K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
N = 6
OBJ = 5


def gt_pose(i: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [10.0 * i, 5.0 * i, -8.0 * i], degrees=True).as_matrix()
    T[:3, 3] = [0.01 * i, -0.005 * i, 0.5 + 0.01 * i]
    return T


def make_scene(d: Path, with_images: bool = False) -> Path:
    """A 6-frame scene of one 40 x 60 x 80 mm box (obj 5), frames 0..5 at 60 Hz."""
    box = trimesh.creation.box(extents=[40.0, 60.0, 80.0])  # mm, as BOP models are
    (d / "models").mkdir(parents=True)
    box.export(d / "models" / "obj_000005.ply", encoding="ascii")
    diam = float(np.linalg.norm([0.04, 0.06, 0.08]))
    bop.write_models_info(
        d / "models" / "models_info.json",
        {OBJ: ModelInfo(diam, np.array([-0.02, -0.03, -0.04]), np.array([0.04, 0.06, 0.08]))},
    )
    bop.write_scene_camera(d / "scene_camera.json", {i: CameraInfo(K, 1.0) for i in range(N)})
    bop.write_scene_gt(d / "scene_gt.json", {i: [GtPose(OBJ, gt_pose(i))] for i in range(N)})
    info = GtInfo((300, 220, 40, 40), (300, 220, 40, 40), 1600, 1600, 1600, 1.0)
    bop.write_scene_gt_info(d / "scene_gt_info.json", {i: [info] for i in range(N)})
    bop.write_camera_json(d / "camera.json", K, 640, 480)
    if with_images:
        for i in range(N):
            bop.write_rgb(d / "rgb" / bop.image_name(i), np.full((480, 640, 3), 100, np.uint8))
            bop.write_depth(d / "depth" / bop.image_name(i), np.full((480, 640), 0.5), 1.0)
    return d


def perturbed(i: int, dt=(0.005, 0.0, 0.0), rot_deg=0.0) -> np.ndarray:
    T = gt_pose(i).copy()
    T[:3, :3] = T[:3, :3] @ Rotation.from_euler("z", rot_deg, degrees=True).as_matrix()
    T[:3, 3] += dt
    return T


def run_main(args) -> int:
    return evaluate.main([str(a) for a in args])


def test_ground_truth_poses_score_perfectly(tmp_path, capsys):
    scene = make_scene(tmp_path / "scene")
    poses = tmp_path / "gt.csv"
    write_bop_results(poses, [BopEstimate(0, i, OBJ, 1.0, gt_pose(i), 0.01) for i in range(N)])
    out = tmp_path / "out"
    assert run_main(["--scene", scene, "--poses", poses, "--out", out]) == 0
    m = json.loads((out / "summary.json").read_text())["metrics"]
    assert m["n_frames"] == N and m["n_estimated"] == N and m["n_missing"] == 0
    assert m["add_max_mm"] == pytest.approx(0.0, abs=1e-6) and m["adds_max_mm"] == pytest.approx(0.0, abs=1e-6)
    assert m["rot_err_max_deg"] == pytest.approx(0.0, abs=1e-4)
    assert m["add_auc"] == pytest.approx(100.0) and m["adds_auc"] == pytest.approx(100.0)
    assert m["mssd_recall"] == 1.0 and m["mspd_recall"] == 1.0 and m["within_2deg_2mm"] == 1.0
    assert "add_auc" in capsys.readouterr().out


def test_perturbed_poses_give_the_expected_errors(tmp_path):
    scene = make_scene(tmp_path / "scene")
    # pose log: 5 mm along the camera's x on every frame, and 3 deg about the object's z
    recs = [PoseRecord(i, i / 60, "tracking", 0.9, perturbed(i, rot_deg=3.0)) for i in range(N)]
    write_pose_log(tmp_path / "p.csv", recs)
    assert run_main(["--scene", scene, "--poses", tmp_path / "p.csv", "--out", tmp_path / "o"]) == 0
    rows = (tmp_path / "o" / "per_frame.csv").read_text().splitlines()
    header = rows[0].split(",")
    table = np.array([[float(v) for v in r.split(",")[3:]] for r in rows[1:]])
    col = {name: table[:, header.index(name) - 3] for name in header[3:]}
    np.testing.assert_allclose(col["rot_err_deg"], 3.0, atol=1e-3)
    np.testing.assert_allclose(col["trans_err_mm"], 5.0, atol=1e-3)
    m = json.loads((tmp_path / "o" / "summary.json").read_text())["metrics"]
    assert m["within_2deg_2mm"] == 0.0


def test_pure_translation_gives_add_and_mssd_equal_to_the_shift(tmp_path):
    scene = make_scene(tmp_path / "scene")
    write_bop_results(tmp_path / "r.csv", [BopEstimate(0, i, OBJ, 1.0, perturbed(i), -1) for i in range(N)])
    assert run_main(["--scene", scene, "--poses", tmp_path / "r.csv", "--out", tmp_path / "o"]) == 0
    m = json.loads((tmp_path / "o" / "summary.json").read_text())["metrics"]
    assert m["add_mean_mm"] == pytest.approx(5.0, abs=1e-6) and m["add_max_mm"] == pytest.approx(5.0, abs=1e-6)
    assert m["mssd_max_mm"] == pytest.approx(5.0, abs=1e-6)
    assert m["adds_max_mm"] <= 5.0 + 1e-9
    # six equal errors of 5 mm: VOCap = (.005 * 1/6 + .095 * 1) / 0.1 * 100
    assert m["add_auc"] == pytest.approx((0.005 / 6 + 0.095) * 1000)
    # 5 mm of a 108 mm diameter is below every MSSD threshold (5.4 mm and up)
    assert m["mssd_recall"] == 1.0


def test_missing_and_lost_frames_count_as_failures(tmp_path):
    scene = make_scene(tmp_path / "scene")
    recs = [PoseRecord(i, i / 60, "tracking", 1.0, gt_pose(i)) for i in range(4)]
    recs[2] = PoseRecord(2, 2 / 60, "lost", 0.0, np.full((4, 4), np.nan))
    write_pose_log(tmp_path / "p.csv", recs)  # frames 4, 5 missing
    assert run_main(["--scene", scene, "--poses", tmp_path / "p.csv", "--out", tmp_path / "o"]) == 0
    m = json.loads((tmp_path / "o" / "summary.json").read_text())["metrics"]
    assert m["n_missing"] == 2 and m["n_lost"] == 1 and m["n_estimated"] == 3
    assert m["add_auc"] == pytest.approx(50.0)  # 3 of 6 frames perfect
    assert m["mssd_recall"] == pytest.approx(0.5)


def test_plots_exist_and_are_png(tmp_path):
    scene = make_scene(tmp_path / "scene")
    recs = [
        PoseRecord(i, i / 60, "lost" if i in (2, 3) else "tracking", 1.0, perturbed(i, rot_deg=3)) for i in range(N)
    ]
    write_pose_log(tmp_path / "p.csv", recs)
    assert run_main(["--scene", scene, "--poses", tmp_path / "p.csv", "--out", tmp_path / "o"]) == 0
    for name in ("errors_over_time", "accuracy_curves", "trajectory"):
        data = (tmp_path / "o" / "plots" / f"{name}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["config"]["obj_id"] == OBJ and summary["inputs"]["poses_format"] == "poselog"
    assert not list((tmp_path / "o").rglob(".*"))  # no temporary files


def _bad_cases(tmp_path: Path):
    scene = make_scene(tmp_path / "scene")
    good = tmp_path / "good.csv"
    write_pose_log(good, [PoseRecord(i, 0.0, "tracking", 1.0, gt_pose(i)) for i in range(N)])
    nan_log = tmp_path / "nan.csv"
    lines = good.read_text().splitlines()
    lines[3] = lines[3].replace("tracking,1.0,", "tracking,1.0,nan,", 1).rsplit(",", 1)[0]
    nan_log.write_text("\n".join(lines) + "\n")
    garbage = tmp_path / "garbage.txt"
    garbage.write_text("hello,world\n")
    broken_scene = make_scene(tmp_path / "broken")
    (broken_scene / "scene_gt.json").write_text('{"0": [')
    return [
        (["--scene", tmp_path / "nope", "--poses", good], "nope: scene folder not found"),
        (["--scene", broken_scene, "--poses", good], "scene_gt.json: malformed JSON"),
        (["--scene", scene, "--poses", tmp_path / "absent.csv"], "absent.csv: file not found"),
        (["--scene", scene, "--poses", nan_log], "nan.csv: line 4 (frame 2): pose has NaN"),
        (["--scene", scene, "--poses", garbage], "garbage.txt: line 1: neither a pose log"),
        (["--scene", scene, "--poses", good, "--obj-id", "3"], "obj_id 3 is not annotated"),
        (["--scene", scene, "--model", tmp_path / "no_model"], "no_model: model folder not found"),
    ]


def test_bad_inputs_exit_2_with_one_message_and_no_outputs(tmp_path, capsys):
    for args, message in _bad_cases(tmp_path):
        out = tmp_path / "out"
        assert run_main([*args, "--out", out]) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
        assert not out.exists(), args


def test_model_in_metres_is_rejected(tmp_path, capsys):
    scene = make_scene(tmp_path / "scene")
    trimesh.creation.box(extents=[0.04, 0.06, 0.08]).export(scene / "models" / "obj_000005.ply", encoding="ascii")
    write_pose_log(tmp_path / "p.csv", [PoseRecord(0, 0.0, "tracking", 1.0, gt_pose(0))])
    assert run_main(["--scene", scene, "--poses", tmp_path / "p.csv", "--out", tmp_path / "o"]) == 2
    assert "obj_000005.ply: model extent" in capsys.readouterr().err


def test_model_run_without_a_tracker_module_exits_2(tmp_path, capsys, monkeypatch):
    scene = make_scene(tmp_path / "scene", with_images=True)
    (tmp_path / "models" / "box").mkdir(parents=True)
    monkeypatch.setitem(sys.modules, "tracking.runtime.tracker", None)  # import fails as if it did not exist
    assert run_main(["--scene", scene, "--model", tmp_path / "models" / "box", "--out", tmp_path / "o"]) == 2
    assert "tracking.runtime.tracker.Tracker is not available" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.timeout(60)
def test_cli_runs_as_a_module_without_traceback(tmp_path):
    scene = make_scene(tmp_path / "scene")
    cmd = [
        sys.executable,
        "-m",
        "tracking.evaluate",
        "--scene",
        str(scene),
        "--poses",
        str(tmp_path / "x.csv"),
        "--out",
        str(tmp_path / "o"),
    ]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "Traceback" not in res.stderr and "x.csv: file not found" in res.stderr


@dataclass
class FakeEstimate:
    T_cam_obj: np.ndarray
    state: str


class FakeTracker:
    """Returns the ground truth shifted 1 mm along x, and says lost on frame 3."""

    def __init__(self, scene):
        self.scene, self.inited = scene, None

    def init(self, frame, T_cam_obj, source="ground_truth"):
        self.inited = (frame.index, T_cam_obj.copy(), frame.rgb.shape, frame.intrinsics.width)

    def update(self, frame):
        T = self.scene.gt[frame.index][0].T_cam_obj.copy()
        T[0, 3] += 0.001
        return FakeEstimate(T, "lost" if frame.index == 3 else "tracking")


def test_run_tracker_on_scene_logs_every_frame(tmp_path):
    scene = bop.read_scene(make_scene(tmp_path / "scene", with_images=True))
    tracker = FakeTracker(scene)
    recs = evaluate.run_tracker_on_scene(tracker, scene, OBJ, tmp_path / "log.csv", fps=60.0)
    assert tracker.inited[0] == 0 and tracker.inited[2] == (480, 640, 3) and tracker.inited[3] == 640
    np.testing.assert_allclose(tracker.inited[1], gt_pose(0), atol=1e-12)
    back = read_pose_log(tmp_path / "log.csv")
    assert [r.frame for r in back] == list(range(N)) == [r.frame for r in recs]
    assert [r.state for r in back] == ["tracking", "tracking", "tracking", "lost", "tracking", "tracking"]
    assert back[2].timestamp_s == pytest.approx(2 / 60)
    assert back[1].T_cam_obj[0, 3] - gt_pose(1)[0, 3] == pytest.approx(0.001)


def test_pose_log_and_bop_results_round_trip(tmp_path):
    T = perturbed(2, rot_deg=7)
    write_pose_log(tmp_path / "p.csv", [PoseRecord(7, 0.125, "recovered", 0.5, T)])
    (r,) = read_pose_log(tmp_path / "p.csv")
    assert (r.frame, r.timestamp_s, r.state, r.score) == (7, 0.125, "recovered", 0.5)
    np.testing.assert_allclose(r.T_cam_obj, T, atol=1e-12)
    write_bop_results(tmp_path / "r.csv", [BopEstimate(2, 7, 9, 0.5, T, 0.03)])
    line = (tmp_path / "r.csv").read_text().splitlines()[1].split(",")
    assert len(line) == 7 and len(line[4].split()) == 9
    assert float(line[5].split()[2]) == pytest.approx(T[2, 3] * 1000)  # mm in the file
    (e,) = read_bop_results(tmp_path / "r.csv")
    assert (e.scene_id, e.im_id, e.obj_id, e.time_s) == (2, 7, 9, 0.03)
    np.testing.assert_allclose(e.T_cam_obj, T, atol=1e-12)


@pytest.mark.skipif(not LMO.is_dir(), reason="shared/ LM-O sample not present")
def test_lmo_duck_ground_truth_scores_perfectly(tmp_path):
    scene = bop.read_scene(LMO)
    ests = [BopEstimate(2, i, 9, 1.0, g.T_cam_obj, -1) for i in scene.im_ids for g in scene.gt[i] if g.obj_id == 9]
    write_bop_results(tmp_path / "duck.csv", ests)
    assert run_main(["--scene", LMO, "--poses", tmp_path / "duck.csv", "--out", tmp_path / "o", "--obj-id", 9]) == 0
    m = json.loads((tmp_path / "o" / "summary.json").read_text())["metrics"]
    assert m["n_frames"] == 188 and m["adds_auc"] == pytest.approx(100.0) and m["mspd_recall"] == 1.0


def test_write_bop_results_refuses_two_run_times_for_one_image(tmp_path):
    T = gt_pose(1)
    same = [BopEstimate(2, 7, 9, 0.5, T, 0.03), BopEstimate(2, 7, 4, 0.4, T, 0.03), BopEstimate(2, 8, 9, 0.5, T, 0.1)]
    write_bop_results(tmp_path / "ok.csv", same)  # one time per image: fine
    assert len(read_bop_results(tmp_path / "ok.csv")) == 3
    with pytest.raises(ValueError, match="scene 2 image 7 has two run times"):
        write_bop_results(tmp_path / "bad.csv", [*same, BopEstimate(2, 7, 5, 0.3, T, 0.031)])
    assert not (tmp_path / "bad.csv").exists()


def summary_of(tmp_path: Path, scene: Path, estimates, *flags) -> dict:
    write_bop_results(tmp_path / "r.csv", estimates)
    out = tmp_path / "o"
    assert run_main(["--scene", scene, "--poses", tmp_path / "r.csv", "--out", out, *flags]) == 0
    return json.loads((out / "summary.json").read_text())


def test_add_runs_over_the_model_vertices_as_bop(tmp_path):
    # the box's 8 vertices are all sqrt(20^2 + 30^2) = 36.056 mm from its z axis: 7 deg about z moves each by
    # 2 r sin(3.5 deg) = 4.40227 mm, so ADD = 4.40227 mm exactly (2,000 surface samples would give less: many lie
    # nearer the axis); the box's faces are not split, so ADD-S finds every vertex's own moved copy
    scene = make_scene(tmp_path / "scene")
    s = summary_of(tmp_path, scene, [BopEstimate(0, i, OBJ, 1.0, perturbed(i, (0, 0, 0), 7.0), -1) for i in range(N)])
    m = s["metrics"]
    chord_mm = 2 * np.hypot(20.0, 30.0) * np.sin(np.radians(3.5))
    assert m["add_mean_mm"] == pytest.approx(chord_mm, abs=1e-9) and m["add_max_mm"] == pytest.approx(chord_mm)
    assert m["adds_mean_mm"] == pytest.approx(chord_mm, abs=1e-9)
    assert m["rot_err_max_deg"] == pytest.approx(7.0, abs=1e-9)
    assert s["inputs"]["add_points"].startswith("vertices of models/obj_000005.ply (8; BOP)")
    surface = summary_of(tmp_path / "s", scene, [BopEstimate(0, i, OBJ, 1.0, perturbed(i, (0, 0, 0), 7.0), -1)
                                                 for i in range(N)], "--points", "surface")
    assert surface["inputs"]["add_points"].startswith("2000 surface samples")
    assert surface["metrics"]["add_mean_mm"] < chord_mm - 0.3  # the named variant, visibly not BOP's number


def test_models_eval_is_preferred_and_a_points_file_is_the_ycbv_convention(tmp_path):
    # a dataset folder: DATASET/{models, models_eval, camera.json}, the scene at DATASET/test/000003
    root = tmp_path / "ds"
    scene = make_scene(root / "test" / "000003")
    (scene / "models").rename(root / "models")
    (scene / "camera.json").rename(root / "camera.json")
    (root / "models_eval").mkdir()
    fine = trimesh.creation.box(extents=[40.0, 60.0, 80.0]).subdivide()  # more vertices, same box (mm)
    fine.export(root / "models_eval" / "obj_000005.ply", encoding="ascii")
    ests = [BopEstimate(3, i, OBJ, 1.0, perturbed(i), -1) for i in range(N)]  # 5 mm shift: ADD 5 mm on any set
    s = summary_of(tmp_path, root, ests)
    assert s["inputs"]["add_points"].startswith(f"vertices of models_eval/obj_000005.ply ({len(fine.vertices)}; BOP)")
    assert s["inputs"]["scene"].endswith("test/000003") and s["metrics"]["add_mean_mm"] == pytest.approx(5.0)
    # YCB-Video: its points.xyz (x y z in metres per line); two points on the z axis do not move under a z turn
    (tmp_path / "points.xyz").write_text("0 0 0.01\n0 0 -0.02\n")
    rot = [BopEstimate(3, i, OBJ, 1.0, perturbed(i, (0, 0, 0), 30.0), -1) for i in range(N)]
    s = summary_of(tmp_path / "y", root, rot, "--points-file", tmp_path / "points.xyz")
    assert s["inputs"]["add_points"].startswith(f"points of {tmp_path / 'points.xyz'} (2, m; YCB-Video")
    assert s["metrics"]["add_max_mm"] == pytest.approx(0.0, abs=1e-9) and s["metrics"]["mssd_max_mm"] > 10


@pytest.mark.skipif(not LMO.is_dir(), reason="shared/ LM-O sample not present")
def test_lmo_errors_follow_bop_toolkit_on_the_stored_matrices(tmp_path):
    # Estimates: each stored duck rotation R_gt times Rz(2 deg), translation + (3, 0, 0) mm. re uses inv(R_gt):
    # R_est inv(R_gt) = R_gt Rz inv(R_gt) is similar to Rz, and a trace is similarity-invariant, so
    # trace = 1 + 2 cos 2 deg and re = 2 deg exactly on every annotation, although R_gt is not orthonormal
    # (singular values up to 1.0048). te = 3 mm.
    scene = bop.read_scene(LMO)
    Rz = Rotation.from_euler("z", 2.0, degrees=True).as_matrix()
    ests = []
    for i in scene.im_ids:
        for g in scene.gt[i]:
            if g.obj_id == 9:
                T = g.T_cam_obj.copy()
                T[:3, :3] = T[:3, :3] @ Rz
                T[0, 3] += 0.003
                ests.append(BopEstimate(2, i, 9, 1.0, T, -1))
    s = summary_of(tmp_path, LMO, ests, "--obj-id", "9")
    m = s["metrics"]
    assert m["n_frames"] == 188
    assert m["rot_err_max_deg"] == pytest.approx(2.0, abs=1e-6)
    assert m["rot_err_mean_deg"] == pytest.approx(2.0, abs=1e-6)
    assert m["trans_err_max_mm"] == pytest.approx(3.0, abs=1e-9)
    assert s["inputs"]["add_points"].startswith("vertices of models/obj_000009.ply (7912; BOP)")


def test_the_init_row_is_marked_and_left_out_of_the_scores(tmp_path):
    """A tracker run logs its first frame as the init pose (the ground truth handed back, not a measurement);
    scoring the log leaves that frame out instead of counting it as a perfect estimate."""
    scene = bop.read_scene(make_scene(tmp_path / "scene", with_images=True))
    evaluate.run_tracker_on_scene(FakeTracker(scene), scene, OBJ, tmp_path / "log.csv", fps=60.0)
    back = read_pose_log(tmp_path / "log.csv")
    assert back[0].init_source == "ground_truth" and back[0].is_init
    assert not any(r.is_init for r in back[1:]) and all(r.init_source == "" for r in back[1:])
    assert run_main(["--scene", scene.path, "--poses", tmp_path / "log.csv", "--out", tmp_path / "o"]) == 0
    rows = (tmp_path / "o" / "per_frame.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows] == list(range(1, N))  # frame 0 is not in the table
    m = json.loads((tmp_path / "o" / "summary.json").read_text())["metrics"]
    assert m["n_frames"] == N - 1 and m["n_missing"] == 0
    assert m["add_max_mm"] == pytest.approx(1.0, abs=1e-6)
    assert m["add_mean_mm"] == pytest.approx(1.0, abs=1e-6)  # every scored frame is the 1 mm shift


def test_a_pose_log_without_init_source_reads_with_every_row_a_measurement(tmp_path):
    from tracking.offline.poselog import POSE_LOG_HEADER, POSE_LOG_HEADER_V1

    T = perturbed(1)
    row = "3,0.05,tracking,0.9," + ",".join(repr(float(v)) for v in T[:3, :4].reshape(-1))
    (tmp_path / "old.csv").write_text(POSE_LOG_HEADER_V1 + "\n" + row + "\n")
    (r,) = read_pose_log(tmp_path / "old.csv")
    assert r.frame == 3 and not r.is_init
    np.testing.assert_allclose(r.T_cam_obj, T, atol=1e-12)
    later = row.replace("3,", "4,", 1)
    (tmp_path / "new.csv").write_text(POSE_LOG_HEADER + "\n" + row + ",pose_file\n" + later + ",\n")
    a, b = read_pose_log(tmp_path / "new.csv")
    assert (a.init_source, b.init_source) == ("pose_file", "")
    (tmp_path / "short.csv").write_text(POSE_LOG_HEADER + "\n" + row + "\n")  # a new header needs the column
    with pytest.raises(Exception, match="line 2: expected 17"):
        read_pose_log(tmp_path / "short.csv")
