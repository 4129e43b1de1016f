"""A BOP scene (rgb/, depth/, scene_camera.json) played as a camera (a FrameSource).

The scene is named by its folder, or by a dataset folder holding one scene (synth_data.bop.scene.scene_folder):
a sequence written by ``synth_data/render.py --sequence`` plays from the folder it was written to.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from pathlib import Path

from synth_data.sensor.intrinsics import Intrinsics
from tracking.cameras.base import CameraError, FrameStats, _Closing
from tracking.runtime.frame import Frame


class SceneCamera(_Closing):
    """A BOP scene (rgb/, depth/, scene_camera.json; its folder or a dataset folder holding it) played as a camera.

    Frame ``index`` is the BOP image id and ``t = index / rate_hz`` seconds; depth is converted from
    ``depth_scale`` millimetres to metres. With ``realtime`` the frames are paced at ``rate_hz`` in wall
    time; otherwise they come as fast as the consumer reads them.
    """

    def __init__(self, scene_dir: str | Path, rate_hz: float = 60.0, realtime: bool = False) -> None:
        from synth_data.bop import scene as bop

        if rate_hz <= 0:
            raise CameraError(f"rate {rate_hz} Hz: the frame rate must be positive")
        if not Path(scene_dir).is_dir():
            raise CameraError(f"{scene_dir}: scene folder not found; give a BOP scene folder (rgb/, depth/, "
                              "scene_camera.json) or a dataset holding one, e.g. one written by synth_data/render.py")
        try:
            self.scene_dir = bop.scene_folder(scene_dir)
        except bop.BopFormatError as e:
            raise CameraError(f"{e}; a BOP scene folder needs scene_camera.json") from None
        try:
            self.cameras = bop.read_scene_camera(self.scene_dir / "scene_camera.json")
        except bop.BopFormatError as e:
            raise CameraError(f"{e}; a BOP scene folder needs scene_camera.json") from None
        if not self.cameras:
            raise CameraError(f"{self.scene_dir / 'scene_camera.json'}: no images listed")
        self.rate_hz = float(rate_hz)
        self.realtime = realtime
        self.stats = FrameStats()
        first = self._read(self.im_ids[0])
        self.intrinsics = first.intrinsics

    @property
    def im_ids(self) -> list[int]:
        """The scene's image ids, sorted."""
        return sorted(self.cameras)

    def _read(self, im_id: int) -> Frame:
        from synth_data.bop import scene as bop

        rgb_path, depth_path = self._image(("rgb", "gray"), im_id), self._image(("depth",), im_id)
        cam = self.cameras[im_id]
        try:
            rgb = bop.read_rgb(rgb_path)
            depth = bop.read_depth(depth_path, cam.depth_scale)
        except bop.BopFormatError as e:
            raise CameraError(str(e)) from None
        if depth.shape != rgb.shape[:2]:
            raise CameraError(f"{depth_path}: depth is {depth.shape[1]}x{depth.shape[0]} but the colour image "
                              f"{rgb_path.parent.name}/{rgb_path.name} is {rgb.shape[1]}x{rgb.shape[0]}; depth must "
                              "be aligned to colour: render or export the scene again")
        intr = Intrinsics.from_K(cam.K, rgb.shape[1], rgb.shape[0])
        return Frame(index=im_id, t=im_id / self.rate_hz, rgb=rgb, depth=depth, intrinsics=intr)

    def _image(self, folders: Sequence[str], im_id: int) -> Path:
        for folder in folders:
            for ext in (".png", ".jpg", ".tif"):
                p = self.scene_dir / folder / f"{im_id:06d}{ext}"
                if p.is_file():
                    return p
        raise CameraError(f"{self.scene_dir / folders[0] / f'{im_id:06d}.png'}: image {im_id} of "
                          "scene_camera.json not found")

    def frames(self) -> Iterator[Frame]:
        """The scene's images as Frames in image-id order (see the class docstring)."""
        start = time.monotonic()
        t0 = self.im_ids[0] / self.rate_hz
        for im_id in self.im_ids:
            frame = self._read(im_id)
            if self.realtime:
                wait = start + (frame.t - t0) - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            self.stats.note(frame.index)
            yield frame

    def close(self) -> None:
        """Nothing to release; present for the FrameSource protocol."""
