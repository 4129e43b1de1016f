"""Cameras without a camera: a BOP scene as a camera, and Frames through pyrealsense2's software_device into
a real librealsense recording (.db3) and back through PlaybackCamera."""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

import numpy as np
import pytest

from qgait.errors import run_cli
from synth_data.bop import scene as bop
from synth_data.sensor.intrinsics import Intrinsics
from tracking.cameras.base import CameraError, FrameSource, FrameStats
from tracking.cameras.realsense import PlaybackCamera, RealSenseCamera, check_stream_modes, select_device, stream_modes
from tracking.cameras.scene import SceneCamera
from tracking.recording import depth_to_z16, main, record_frames
from tracking.runtime.frame import Frame

rs = pytest.importorskip("pyrealsense2")

W, H = 32, 24
K = np.array([[40.0, 0.0, 15.5], [0.0, 41.0, 11.25], [0.0, 0.0, 1.0]])


def _images(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """n (rgb uint8, depth uint16 in 0.1 mm) pairs; a block of missing depth in each."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        z = rng.integers(3000, 20000, (H, W), dtype=np.uint16)
        z[2:6, 3:9] = 0
        out.append((rgb, z))
    return out


def _write_scene(root: Path, images: list[tuple[np.ndarray, np.ndarray]], depth_scale: float = 0.1,
                 ids: list[int] | None = None) -> Path:
    """A BOP scene folder: rgb/ and depth/ PNGs and scene_camera.json (depth_scale mm per unit)."""
    import cv2

    ids = ids if ids is not None else list(range(len(images)))
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    for im_id, (rgb, z) in zip(ids, images, strict=True):
        cv2.imwrite(str(root / "rgb" / f"{im_id:06d}.png"), rgb[..., ::-1])
        cv2.imwrite(str(root / "depth" / f"{im_id:06d}.png"), z)
    cams = {im_id: bop.CameraInfo(K=K, depth_scale=depth_scale) for im_id in ids}
    bop.write_scene_camera(root / "scene_camera.json", cams)
    return root


def _frames(n: int, seed: int = 0, t0: float = 0.0) -> list[Frame]:
    intr = Intrinsics.from_K(K, W, H)
    return [Frame(i, t0 + i / 60.0, rgb, z.astype(np.float32) * np.float32(1e-4), intr)
            for i, (rgb, z) in enumerate(_images(n, seed))]


# ---------------------------------------------------------------------------------------------- pure parts


def test_frame_stats_counts_gaps_as_dropped():
    s = FrameStats()
    for i in (3, 4, 7, 8, 12):
        s.note(i)
    assert (s.delivered, s.dropped, s.last_index) == (5, 2 + 3, 12)


def test_depth_to_z16_rounds_to_units_and_marks_no_return():
    d = np.array([[0.0, 0.00012, np.nan, -1.0, 1.0, 0.00018, np.inf]])
    assert depth_to_z16(d, 1e-4).tolist() == [[0, 1, 0, 0, 10000, 2, 0]]
    assert depth_to_z16(np.array([[6.5535]]), 1e-4).tolist() == [[65535]]
    with pytest.raises(CameraError, match="does not fit Z16"):
        depth_to_z16(np.array([[7.0]]), 1e-4, "frame 3")


# ---------------------------------------------------------------------------------------------- SceneCamera


def test_scene_camera_frames_timestamps_and_depth_units(tmp_path):
    images = _images(4)
    scene = _write_scene(tmp_path / "scene", images, depth_scale=0.1, ids=[0, 1, 2, 5])
    with SceneCamera(scene, rate_hz=30.0) as cam:
        assert isinstance(cam, FrameSource)
        assert cam.intrinsics == Intrinsics(40.0, 41.0, 15.5, 11.25, W, H)
        frames = list(cam.frames())
    assert [f.index for f in frames] == [0, 1, 2, 5]
    assert [f.t for f in frames] == pytest.approx([0.0, 1 / 30, 2 / 30, 5 / 30])
    for f, (rgb, z) in zip(frames, images, strict=True):
        assert np.array_equal(f.rgb, rgb)
        assert f.depth.dtype == np.float32
        assert f.depth[0, 0] == pytest.approx(z[0, 0] * 1e-4, rel=1e-6)  # 0.1 mm units -> m
        assert np.allclose(f.depth, z * 1e-4, rtol=1e-6, atol=0)
        assert f.depth[3, 4] == 0.0
    assert (cam.stats.delivered, cam.stats.dropped) == (4, 2)  # ids 3 and 4 missing


def test_scene_camera_depth_scale_one_mm(tmp_path):
    scene = _write_scene(tmp_path / "s", _images(1), depth_scale=1.0)
    f = next(SceneCamera(scene).frames())
    z = _images(1)[0][1]
    assert f.depth[10, 10] == pytest.approx(z[10, 10] * 1e-3, rel=1e-6)


def test_scene_camera_errors_name_the_file(tmp_path):
    with pytest.raises(CameraError, match="scene folder not found"):
        SceneCamera(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CameraError, match="scene_camera.json"):
        SceneCamera(tmp_path / "empty")
    scene = _write_scene(tmp_path / "s", _images(2))
    (scene / "depth" / "000001.png").unlink()
    cam = SceneCamera(scene)
    with pytest.raises(CameraError, match=r"depth/000001\.png"):
        list(cam.frames())


# ---------------------------------------------------------------------------------------------- recording and playback


@pytest.mark.timeout(60)
def test_scene_recorded_and_played_back_frame_for_frame(tmp_path):
    images = _images(6)
    scene = _write_scene(tmp_path / "scene", images)
    direct = list(SceneCamera(scene, rate_hz=60.0).frames())
    path = tmp_path / "rec.db3"
    assert record_frames(iter(direct), path, depth_units=1e-4) == 6
    assert path.read_bytes()[:16] == b"SQLite format 3\x00"  # librealsense 2.59: ROS 2 bag, sqlite3 storage
    assert [p.name for p in tmp_path.iterdir() if p.is_file()] == ["rec.db3"]  # no temporary left
    with PlaybackCamera(path) as cam:
        assert isinstance(cam, FrameSource)
        assert cam.intrinsics == direct[0].intrinsics
        assert cam.depth_scale == pytest.approx(1e-4, rel=1e-6)
        played = list(cam.frames())
    assert [f.index for f in played] == [f.index for f in direct]
    for a, b in zip(direct, played, strict=True):
        assert abs(a.t - b.t) < 1e-3
        assert np.array_equal(a.rgb, b.rgb)
        assert b.depth.dtype == np.float32 and b.depth.shape == (H, W)
        assert np.abs(a.depth - b.depth).max() <= 0.5e-4 + 1e-6
        assert np.array_equal(a.depth == 0, b.depth == 0)
        assert b.intrinsics == a.intrinsics
    assert (cam.stats.delivered, cam.stats.dropped) == (6, 0)
    assert cam.timestamp_domain == "global_time"


@pytest.mark.timeout(60)
def test_depth_units_survive_and_round_to_one_unit(tmp_path):
    frames = _frames(3)
    path = tmp_path / "mm.db3"
    record_frames(frames, path, depth_units=1e-3, compress=False)
    with PlaybackCamera(path) as cam:
        assert cam.depth_scale == pytest.approx(1e-3, rel=1e-6)
        played = list(cam.frames())
    assert len(played) == 3
    for a, b in zip(frames, played, strict=True):
        assert np.abs(a.depth - b.depth).max() <= 0.5e-3 + 1e-6
        assert np.allclose(b.depth, np.round(a.depth.astype(np.float64) / 1e-3) * 1e-3, atol=1e-6)


@pytest.mark.timeout(60)
def test_playback_counts_frames_missing_from_the_recording(tmp_path):
    frames = [f for f in _frames(6, t0=100.0) if f.index not in (2, 3)]
    frames_by_index = {f.index: f for f in frames}
    path = tmp_path / "gap.db3"
    record_frames(frames, path)
    with PlaybackCamera(path) as cam:
        played = list(cam.frames())
    assert [f.index for f in played] == [0, 1, 4, 5]
    for f in played:
        assert np.abs(f.depth - frames_by_index[f.index].depth).max() <= 0.5e-4 + 1e-6  # the matching depth
        assert np.array_equal(f.rgb, frames_by_index[f.index].rgb)
    assert [f.t for f in played] == pytest.approx([100.0 + i / 60 for i in (0, 1, 4, 5)], abs=1e-3)
    assert (cam.stats.delivered, cam.stats.dropped) == (4, 2)


@pytest.mark.timeout(60)
def test_slow_consumer_loses_nothing_when_not_real_time(tmp_path):
    path = tmp_path / "slow.db3"
    record_frames(_frames(12), path)
    got = []
    with PlaybackCamera(path, realtime=False) as cam:
        for f in cam.frames():
            time.sleep(0.03)  # slower than the recording's 60 Hz
            got.append(f.index)
    assert got == list(range(12))


@pytest.mark.timeout(60)
def test_real_time_playback_of_a_paced_recording_ends(tmp_path):
    path = tmp_path / "paced.db3"
    record_frames(_frames(8), path, pace=True)
    with PlaybackCamera(path, realtime=True) as cam:
        # the message clock follows the pushes: never shorter than the frames' own span (a loaded machine
        # pushes late, so no upper bound but a generous one)
        assert 7 / 60 - 0.01 <= cam.duration_s < 5.0
        got = [f.index for f in cam.frames()]
    # real-time playback may skip frames the reader is late for, never reorder or invent them; it ends
    assert got and got == sorted(set(got)) and set(got) <= set(range(8))


@pytest.mark.timeout(60)
def test_playback_closed_mid_file_does_not_hang(tmp_path):
    path = tmp_path / "r.db3"
    record_frames(_frames(10), path)
    cam = PlaybackCamera(path)
    it = cam.frames()
    assert next(it).index == 0
    assert next(it).index == 1
    cam.close()
    cam.close()
    assert list(it) == []


# ---------------------------------------------------------------------------------------------- errors


def test_missing_recording(tmp_path):
    with pytest.raises(CameraError, match=r"nothere\.db3: recording not found"):
        PlaybackCamera(tmp_path / "nothere.db3")


@pytest.mark.timeout(60)
@pytest.mark.parametrize("content", [b"", b"\x00\x13garbage" * 500, b"SQLite format 3\x00" + b"\xff" * 4000])
def test_corrupt_recording(tmp_path, content):
    path = tmp_path / "bad.db3"
    path.write_bytes(content)
    with pytest.raises(CameraError, match=r"bad\.db3: not a readable RealSense recording"):
        PlaybackCamera(path)


@pytest.mark.timeout(60)
def test_truncated_and_foreign_recordings(tmp_path):
    good = tmp_path / "good.db3"
    record_frames(_frames(4), good, compress=False)
    cut = tmp_path / "cut.db3"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CameraError, match=r"cut\.db3: not a readable"):
        PlaybackCamera(cut)
    other = tmp_path / "other.db3"
    con = sqlite3.connect(other)
    con.execute("create table t (x)")
    con.commit()
    con.close()
    with pytest.raises(CameraError, match=r"other\.db3: not a readable"):
        PlaybackCamera(other)
    nocolor = tmp_path / "nocolor.db3"
    nocolor.write_bytes(good.read_bytes())
    con = sqlite3.connect(nocolor)
    con.execute("delete from messages where topic_id in (select id from topics where name like '%Color%')")
    con.commit()
    con.close()
    with pytest.raises(CameraError, match=r"nocolor\.db3: the recording has no color stream"):
        PlaybackCamera(nocolor)


def test_record_frames_rejects_bad_paths_and_inputs(tmp_path):
    with pytest.raises(CameraError, match=r"x\.bag: .*must end in \.db3"):
        record_frames(_frames(1), tmp_path / "x.bag")
    with pytest.raises(CameraError, match="does not exist"):
        record_frames(_frames(1), tmp_path / "no" / "x.db3")
    with pytest.raises(CameraError, match="no frames"):
        record_frames([], tmp_path / "empty.db3")
    frames = _frames(3)
    frames[2].depth[0, 0] = 9.0
    with pytest.raises(CameraError, match="frame 2: depth 9.000 m does not fit"):
        record_frames(frames, tmp_path / "deep.db3")
    assert list(tmp_path.iterdir()) == []  # nothing half-written


@pytest.mark.skipif(len(rs.context().query_devices()) > 0, reason="a RealSense device is connected")
def test_realsense_without_a_device():
    with pytest.raises(CameraError, match="no RealSense device connected"):
        RealSenseCamera()
    with pytest.raises(CameraError, match="no RealSense device connected"):
        RealSenseCamera(serial="012345678901")


D415_COLOR = [(1920, 1080, 30), (1280, 720, 30), (960, 540, 60), (848, 480, 60), (640, 480, 60), (640, 360, 60),
              (424, 240, 60), (320, 240, 60), (320, 180, 60)]
D415_DEPTH = [(1280, 720, 30), (848, 480, 90), (640, 480, 90), (640, 360, 90), (480, 270, 90), (424, 240, 90)]


def _fake_d415(serial: str):
    """A software device with D415-like sensors: colour rgb8 and depth z16 at each mode's top rate and below."""
    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, "Intel RealSense D415")
    dev.register_info(rs.camera_info.serial_number, serial)
    uid = 0
    for name, kind, fmt, bpp, modes in (("Stereo Module", rs.stream.depth, rs.format.z16, 2, D415_DEPTH),
                                        ("RGB Camera", rs.stream.color, rs.format.rgb8, 3, D415_COLOR)):
        sensor = dev.add_sensor(name)
        for w, h, top in modes:
            for fps in (r for r in (6, 15, 30, 60, 90) if r <= top):
                vs = rs.video_stream()
                vs.type, vs.index, vs.uid, vs.fmt, vs.bpp = kind, 0, uid, fmt, bpp
                vs.fps, vs.width, vs.height = fps, w, h
                intr = rs.intrinsics()
                intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = w, h, w, w, w / 2, h / 2
                vs.intrinsics = intr
                sensor.add_video_stream(vs)
                uid += 1
    return dev


def test_select_device_by_serial():
    a, b = _fake_d415("111"), _fake_d415("222")
    assert select_device([a, b], "222") is b
    assert select_device([a, b], None) is a
    with pytest.raises(CameraError, match=r"serial 999 not found; connected: 111 \(Intel RealSense D415\), 222"):
        select_device([a, b], "999")


def test_stream_modes_checked_against_the_device():
    modes = stream_modes(_fake_d415("111"))
    assert ("color", "rgb8", 640, 480, 60) in modes and ("depth", "z16", 848, 480, 90) in modes
    check_stream_modes(modes, "D415", (640, 480, 60), (640, 480, 60))
    check_stream_modes(modes, "D415", (960, 540, 60), (848, 480, 60))
    with pytest.raises(CameraError, match=r"D415: color 1920x1080@60 \(rgb8\) is not a mode.*1920x1080@30"):
        check_stream_modes(modes, "D415", (1920, 1080, 60), (1280, 720, 30))
    with pytest.raises(CameraError, match=r"depth 960x540@60 \(z16\) is not a mode of this device; its depth "
                                          r"modes are 1280x720@30, 1280x720@15"):
        check_stream_modes(modes, "D415", (960, 540, 60), (960, 540, 60))


# ---------------------------------------------------------------------------------------------- CLI


@pytest.mark.timeout(60)
def test_recording_cli(tmp_path, capsys):
    scene = _write_scene(tmp_path / "scene", _images(3))
    out = tmp_path / "out.db3"
    assert run_cli(main, ["--scene", str(scene), "--out", str(out), "--rate", "30"]) == 0
    info = json.loads((tmp_path / "out.config.json").read_text())
    assert info["frames"] == 3 and info["config"]["rate_hz"] == 30.0
    with PlaybackCamera(out) as cam:
        assert [f.t for f in cam.frames()] == pytest.approx([0.0, 1 / 30, 2 / 30], abs=1e-3)
    capsys.readouterr()
    assert run_cli(main, ["--scene", str(tmp_path / "missing"), "--out", str(tmp_path / "b.db3")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "missing: scene folder not found" in err and "Traceback" not in err
    assert not (tmp_path / "b.db3").exists()


@pytest.mark.timeout(60)
def test_recording_with_unregistered_depth_is_aligned_to_colour(tmp_path):
    """A recording like a live D415's (depth at its own size and intrinsics, 15 mm baseline): playback aligns
    depth to colour with rs.align, so the Frame has colour's size and a flat wall stays at its depth."""
    path = tmp_path / "live_like.db3"
    dev = rs.software_device()
    sensors, profiles = [], []
    for name, kind, fmt, bpp, (w, h, f) in (("Depth", rs.stream.depth, rs.format.z16, 2, (16, 12, 20.0)),
                                            ("Color", rs.stream.color, rs.format.rgb8, 3, (W, H, 40.0))):
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = w, h, f, f, (w - 1) / 2, (h - 1) / 2
        intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.fmt, vs.bpp = kind, 0, len(sensors), fmt, bpp
        vs.fps, vs.width, vs.height, vs.intrinsics = 60, w, h, intr
        sensor = dev.add_sensor(name)
        profiles.append(sensor.add_video_stream(vs).as_video_stream_profile())
        sensors.append(sensor)
    sensors[0].add_read_only_option(rs.option.depth_units, 1e-3)
    ext = rs.extrinsics()
    ext.rotation, ext.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.015, 0.0, 0.0]
    profiles[0].register_extrinsics_to(profiles[1], ext)
    recorder = rs.recorder(str(path), dev, False)
    for s, p in zip(sensors, profiles, strict=True):
        s.open(p)
        s.start(lambda f: None)
    for i in range(3):
        for s, p, pixels, bpp in ((sensors[0], profiles[0], np.full((12, 16), 1000, np.uint16), 2),
                                  (sensors[1], profiles[1], np.full((H, W, 3), 7 * i, np.uint8), 3)):
            fr = rs.software_video_frame()
            fr.pixels, fr.stride, fr.bpp, fr.timestamp = pixels, pixels.shape[1] * bpp, bpp, 1000.0 * i / 60
            fr.domain, fr.frame_number, fr.profile = rs.timestamp_domain.hardware_clock, i, p
            s.on_video_frame(fr)
    for s in sensors:
        s.stop()
        s.close()
    del recorder, sensors, profiles, dev
    with PlaybackCamera(path) as cam:
        assert cam._align is not None
        assert cam.intrinsics == Intrinsics(40.0, 40.0, (W - 1) / 2, (H - 1) / 2, W, H)
        frames = list(cam.frames())
    assert [f.index for f in frames] == [0, 1, 2]
    assert cam.timestamp_domain == "hardware_clock"
    for i, f in enumerate(frames):
        assert f.depth.shape == (H, W) and np.all(f.rgb == 7 * i)
        centre = f.depth[4:20, 4:28]
        assert np.mean(centre == np.float32(1.0)) > 0.9  # a wall 1 m away, seen from 15 mm to the side
