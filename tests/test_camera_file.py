"""The camera parameter file (synth_data/sensor/d415_camera.toml) and its loader; the hand geometry the scenes read
from hand/modelq_params.toml. Expected values come from the files themselves, never copied here."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hand.modelq.description import load_description
from qgait.config import read_toml
from qgait.errors import InputError
from synth_data.scene import clutter
from synth_data.scene.hand_geometry import HAND, load_hand_geometry
from synth_data.sensor.camera import Placement, load_camera, look_at_T_cam_hand
from synth_data.sensor.intrinsics import CAMERA_FILE, D415_640x480


def test_the_shipped_camera_is_the_files():
    cam = load_camera()
    table = read_toml(CAMERA_FILE)
    assert cam.intrinsics == D415_640x480
    assert cam.intrinsics.fx == table["intrinsics"]["fx"] and cam.intrinsics.width == table["intrinsics"]["width"]
    assert cam.placement.distance_m == table["placement"]["distance_m"]
    assert CAMERA_FILE.parent.name == "sensor" and cam.source == str(CAMERA_FILE)


def test_look_at_places_the_camera_where_the_placement_says():
    cam = load_camera()
    T = cam.T_cam_hand
    p = cam.placement
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    eye = np.linalg.inv(T)[:3, 3]  # the camera centre in the hand frame
    assert np.linalg.norm(eye) == pytest.approx(p.distance_m)
    assert math.degrees(math.asin(eye[2] / p.distance_m)) == pytest.approx(p.elevation_deg)
    assert math.degrees(math.atan2(eye[1], eye[0])) == pytest.approx(p.azimuth_deg)
    target = T @ [0.0, 0.0, p.target_height_m, 1.0]  # the target lies on the optical axis
    assert target[0] == pytest.approx(0.0, abs=1e-12) and target[1] == pytest.approx(0.0, abs=1e-12)
    assert (T[:3, :3] @ [0, 0, 1.0])[1] < -0.8  # hand z (out of the palm) points up in the image (camera -y)
    with pytest.raises(ValueError):
        T[0, 0] = 2.0  # the pose is read-only


def test_look_at_by_hand():
    # camera 1 m along hand x at the palm's height, looking at the palm centre: optical axis -x, image right +y,
    # image down -z (rows of R_cam_hand: the camera axes in the hand frame); the palm centre 1 m ahead
    T = look_at_T_cam_hand(Placement(distance_m=1.0, elevation_deg=0.0, azimuth_deg=0.0, target_height_m=0.0))
    assert np.allclose(T[:3, :3], [[0, 1, 0], [0, 0, -1], [-1, 0, 0]]) and np.allclose(T[:3, 3], [0, 0, 1.0])


def test_a_bad_camera_file_names_its_key(tmp_path):
    text = CAMERA_FILE.read_text()
    bad = tmp_path / "cam.toml"
    bad.write_text(text.replace("fx = 615.0", "fx = \"wide\""))
    with pytest.raises(InputError, match=r"cam\.toml: \[intrinsics\] fx"):
        load_camera(bad)
    bad.write_text(text.replace("azimuth_deg", "azimut_deg"))
    with pytest.raises(InputError, match=r"\[placement\] has unknown key.*azimut_deg"):
        load_camera(bad)
    bad.write_text(text.replace("height = 480", ""))
    with pytest.raises(InputError, match=r"\[intrinsics\] is missing required key.*height"):
        load_camera(bad)


def test_the_scenes_draw_the_hand_of_the_parameter_file():
    desc = load_description()
    finger = desc.fingers[0]
    assert finger.distal_link_m == clutter.FINGER_LENGTH_M
    assert finger.link_width_m == clutter.FINGER_WIDTH_M and finger.link_thickness_m == clutter.FINGER_THICKNESS_M
    assert HAND.base_radius_m == tuple(math.hypot(*f.base_xyz_m[:2]) for f in desc.fingers)
    assert HAND.palm_half_m == max(HAND.base_radius_m)
    extents = clutter.finger_model().extents
    assert np.allclose(sorted(extents), sorted([finger.link_thickness_m, finger.link_width_m, finger.distal_link_m]))


def test_a_hand_file_in_another_finger_order_is_refused(tmp_path):
    from qgait.params import HAND_PARAMS_FILE

    bad = tmp_path / "hand.toml"
    bad.write_text(HAND_PARAMS_FILE.read_text().replace("actuator = 3", "actuator = 7"))
    with pytest.raises(InputError, match=r"hand\.toml: \[\[fingers\]\] must be the coupled pair"):
        load_hand_geometry(bad)
