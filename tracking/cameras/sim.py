"""The simulated D415 watching a :class:`hand.worlds.kinematic.SimHand` world: RGB-D frames at 60 Hz.

    camera = SimCamera(world, load_model("cube"), seed=0)
    frame = camera.render(k)        # frame k at t = k / 60 s: rgb uint8, depth float32 m, true poses

The scene is synth_data.scene.hand_scene's (the one the tracking sequences use, so the tracker sees what it was
evaluated on): a fixed calibrated camera (``T_cam_hand``), the palm plate and hand body on a textured table
before a textured wall, the object at ``T_cam_obj = T_cam_hand @ T_hand_obj`` and the four two-link fingers
whose pads touch the object where the gait state puts them (holding fingers touching it, released ones
``release_factor`` bounding radii out), the D415 sensor model with the scene's light, white balance, blur
and exposure drift, per-frame noise seeded from (seed, frame index). Here the finger contacts come from the
world's :class:`hand.worlds.kinematic.FingerPosture`: the coupled pair's contact directions turn with the palm rotary, a
pushing finger's contact rolls about hand x with the object it pushes.

``hand_scene.render_frame`` reads frame k's object pose and finger contacts from per-frame arrays of its
``Setup``; this module gives it a Setup whose arrays are read-only broadcast views of the one frame it renders
(no copies), so nothing of hand_scene is duplicated here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from hand.worlds.kinematic import FingerPosture, SimHand
from synth_data.objects.mesh import ObjectModel
from synth_data.scene.hand_scene import Setup, make_setup, render_frame
from synth_data.scene.motion import SequenceConfig
from synth_data.sensor.intrinsics import Intrinsics


@dataclass
class CameraFrame:
    """One simulated frame: index, time (s), rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 = no
    return), and the true poses it was rendered at (4x4, m); ``visib_fract`` of the object."""

    index: int
    t: float
    rgb: np.ndarray
    depth: np.ndarray
    T_cam_obj: np.ndarray
    T_hand_obj: np.ndarray
    visib_fract: float


def contact_directions(rest: np.ndarray, posture: FingerPosture) -> np.ndarray:
    """Unit contact directions (4, 3), hand frame, of the fingers in a posture, from their rest directions
    (pair a, pair b, finger 3, finger 4): the pair turned about z by the rotary, 3 and 4 about x by their push."""
    rest = np.asarray(rest, float)
    Rz = Rotation.from_rotvec([0.0, 0.0, posture.rotary_rad]).as_matrix()
    dirs = np.empty((4, 3))
    dirs[:2] = rest[:2] @ Rz.T
    for j in range(2):
        Rx = Rotation.from_rotvec([posture.push_rad[j], 0.0, 0.0]).as_matrix()
        dirs[2 + j] = Rx @ rest[2 + j]
    return dirs


class SimCamera:
    """Renders the world at ``cfg.fps_hz`` through synth_data.scene.hand_scene (see the module docstring)."""

    def __init__(self, world: SimHand, model: ObjectModel, cfg: SequenceConfig | None = None, seed: int = 0) -> None:
        cfg = dataclasses.replace(cfg or SequenceConfig(), n_frames=1)
        self.world, self.model, self.cfg, self.seed = world, model, cfg, int(seed)
        self.setup: Setup = make_setup(model, cfg, self.seed)
        self.centre_obj = np.asarray(model.bounding_sphere[0], float)
        rest = np.asarray(self.setup.rest, float)  # (4, 3), or (n, 4, 3) where hand_scene keeps it per frame
        self.rest = rest[0] if rest.ndim == 3 else rest
        self._rest_per_frame = rest.ndim == 3

    @property
    def T_cam_hand(self) -> np.ndarray:
        """The fixed camera's calibration: hand frame to camera frame (4x4, m)."""
        return self.setup.T_cam_hand.copy()

    @property
    def intrinsics(self) -> Intrinsics:
        """The colour (and aligned depth) intrinsics."""
        return self.cfg.intrinsics

    @property
    def fps_hz(self) -> float:
        """Frame rate (Hz)."""
        return self.cfg.fps_hz

    def time_of(self, index: int) -> float:
        """Capture time (s) of frame ``index``."""
        return index / self.cfg.fps_hz

    def frame_setup(self, index: int, T_hand_obj: np.ndarray, posture: FingerPosture) -> Setup:
        """A hand_scene Setup whose frame ``index`` shows the object at T_hand_obj with the given posture."""
        n = index + 1
        s = self.setup
        centre = T_hand_obj[:3, :3] @ self.centre_obj + T_hand_obj[:3, 3]
        track = dataclasses.replace(s.track, centre_hand=np.broadcast_to(centre, (n, 3)))
        rest = np.broadcast_to(self.rest, (n, 4, 3)) if self._rest_per_frame else self.rest
        return dataclasses.replace(
            s, track=track, T_hand_obj=np.broadcast_to(T_hand_obj, (n, 4, 4)), rest=rest,
            contact_dirs=np.broadcast_to(contact_directions(self.rest, posture), (n, 4, 3)),
            contact_reach=np.broadcast_to(np.asarray(posture.reach, float), (n, 4)),
            rotary=np.broadcast_to(np.float64(posture.rotary_rad), (n,)))

    def render(self, index: int) -> CameraFrame:
        """Frame ``index`` (time index / fps) of the world as the D415 sees it; the time must not be in the
        world's future."""
        if index < 0:
            raise ValueError(f"SimCamera: frame index must be >= 0, got {index}")
        t = self.time_of(index)
        if t > self.world.t + 1e-9:
            raise ValueError(f"SimCamera: frame {index} at {t:.4f} s is after the world's time {self.world.t:.4f} s")
        T_hand_obj = self.world.pose_at(t)
        f = render_frame(self.frame_setup(index, T_hand_obj, self.world.posture_at(t)), index)
        return CameraFrame(index, t, f["rgb"], f["depth"], f["T_cam_obj"].copy(), T_hand_obj,
                           float(f["info"].visib_fract))
