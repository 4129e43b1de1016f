"""Write our own Frames as a real RealSense recording, through pyrealsense2's software_device and recorder.

A software device with two sensors (depth Z16 with its depth units as a read-only option, colour RGB8),
both with the Frame's intrinsics and identity extrinsics (depth is already registered to colour), is
wrapped in ``rs.recorder``; each Frame is pushed as one depth and one colour software frame with
timestamp ``Frame.t`` (s -> ms, global time domain) and frame number ``Frame.index``. librealsense 2.59
writes a ROS 2 bag: one SQLite3 file that must be named ``*.db3`` (rosbag2 storage, CDR messages).
``tracking.cameras.realsense.PlaybackCamera`` reads it back.

The bag's message times are the host times at which the frames reached the recorder, not ``Frame.t``:
a real-time playback follows the push timing, so pass ``pace=True`` to push at ``Frame.t`` in wall time
when the recording is for real-time playback. The default (non-real-time) playback is unaffected.

As a script (exit code 2 and one message on a bad input)::

    python -m tracking.recording --scene DIR --out FILE.db3 [--rate 60] [--depth-units 0.0001]
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from qgait.errors import run_cli

if TYPE_CHECKING:  # imported where used: --help and argument errors answer before numpy and librealsense load
    import numpy as np

    from tracking.runtime.frame import Frame

MAX_Z16 = 65535
"""Largest depth value a Z16 pixel holds, in depth units."""


@dataclass
class RecordConfig:
    """How a recording is written: stream rate (Hz), depth units (m per Z16 step), compression, pacing."""

    rate_hz: float = 60.0
    depth_units: float = 1e-4
    compress: bool = True
    pace: bool = False


def depth_to_z16(depth_m: np.ndarray, depth_units: float, where: str = "depth") -> np.ndarray:
    """Depth (H, W) in metres (0, NaN, inf or negative: no return) as uint16 in units of depth_units m."""
    import numpy as np

    from tracking.cameras.base import CameraError

    d = np.asarray(depth_m, dtype=np.float64)
    units = np.where(np.isfinite(d) & (d > 0), d / depth_units, 0.0)
    top = float(units.max(initial=0.0))
    if top > MAX_Z16 + 0.5:
        raise CameraError(f"{where}: depth {top * depth_units:.3f} m does not fit Z16 at {depth_units:g} m per "
                          f"unit (at most {MAX_Z16 * depth_units:.3f} m); use larger depth units")
    return np.ascontiguousarray(np.round(units).astype(np.uint16))


class _SoftwareCamera:
    """A pyrealsense2 software_device with a depth and a colour sensor of one size and intrinsics (and the
    ``rs.recorder`` wrapping it, kept alive here: the bag is finished when it is destroyed)."""

    def __init__(self, frame: Frame, depth_units: float, fps: int, name: str, serial: str) -> None:
        from tracking.cameras.realsense import _rs

        rs = self.rs = _rs()
        h, w = frame.depth.shape
        self.size = (w, h)
        self.recorder: Any = None
        self.depth_units = float(depth_units)
        self.device = rs.software_device()
        self.device.register_info(rs.camera_info.name, name)
        self.device.register_info(rs.camera_info.serial_number, serial)
        self.depth_sensor = self.device.add_sensor("Depth")
        self.color_sensor = self.device.add_sensor("Color")
        intr = rs.intrinsics()
        intr.width, intr.height = w, h
        intr.fx, intr.fy = frame.intrinsics.fx, frame.intrinsics.fy
        intr.ppx, intr.ppy = frame.intrinsics.cx, frame.intrinsics.cy
        intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
        self.depth_profile = self.depth_sensor.add_video_stream(
            self._stream(rs.stream.depth, 0, rs.format.z16, 2, fps, intr)).as_video_stream_profile()
        self.depth_sensor.add_read_only_option(rs.option.depth_units, self.depth_units)
        self.color_profile = self.color_sensor.add_video_stream(
            self._stream(rs.stream.color, 1, rs.format.rgb8, 3, fps, intr)).as_video_stream_profile()
        identity = rs.extrinsics()
        identity.rotation, identity.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
        self.depth_profile.register_extrinsics_to(self.color_profile, identity)

    def _stream(self, kind: Any, uid: int, fmt: Any, bpp: int, fps: int, intr: Any) -> Any:
        vs = self.rs.video_stream()
        vs.type, vs.index, vs.uid, vs.fmt, vs.bpp, vs.fps = kind, 0, uid, fmt, bpp, fps
        vs.width, vs.height, vs.intrinsics = intr.width, intr.height, intr
        return vs

    def start(self) -> None:
        """Open and start both sensors (their frames go to the recorder, the callbacks drop them)."""
        self.depth_sensor.open(self.depth_profile)
        self.color_sensor.open(self.color_profile)
        self.depth_sensor.start(lambda f: None)
        self.color_sensor.start(lambda f: None)

    def stop(self) -> None:
        """Stop and close both sensors."""
        for s in (self.depth_sensor, self.color_sensor):
            s.stop()
            s.close()

    def push(self, frame: Frame) -> None:
        """Push one Frame as a depth and a colour software frame (timestamp ms, global time domain)."""
        import numpy as np

        from tracking.cameras.base import CameraError

        rs = self.rs
        where = f"frame {frame.index}"
        if (frame.depth.shape[1], frame.depth.shape[0]) != self.size or frame.rgb.shape != (*frame.depth.shape, 3):
            raise CameraError(f"{where}: rgb {frame.rgb.shape} / depth {frame.depth.shape} differ from the first "
                              f"frame's {self.size[0]}x{self.size[1]}; a recording has one image size")
        if frame.rgb.dtype != np.uint8:
            raise CameraError(f"{where}: rgb must be uint8, got {frame.rgb.dtype}")
        z16 = depth_to_z16(frame.depth, self.depth_units, where)
        rgb = np.ascontiguousarray(frame.rgb)
        w = self.size[0]
        for sensor, profile, pixels, bpp in ((self.depth_sensor, self.depth_profile, z16, 2),
                                             (self.color_sensor, self.color_profile, rgb, 3)):
            f = rs.software_video_frame()
            f.pixels, f.stride, f.bpp = pixels, w * bpp, bpp
            f.timestamp, f.domain = frame.t * 1000.0, rs.timestamp_domain.global_time
            f.frame_number, f.profile = int(frame.index), profile
            if bpp == 2:
                f.depth_units = self.depth_units
            sensor.on_video_frame(f)


def record_frames(frames: Iterable[Frame], path: str | Path, depth_units: float = 1e-4, fps: int = 60,
                  compress: bool = True, pace: bool = False, name: str = "qgait software camera",
                  serial: str = "qgait-0") -> int:
    """Record Frames to a librealsense ROS 2 bag ``path`` (.db3) and return how many were written.

    ``depth_units`` is metres per Z16 step (1e-4: 0.1 mm, up to 6.55 m); ``fps`` the streams' nominal
    rate; ``compress`` librealsense's lossless frame compression; ``pace`` pushes each frame at its
    ``Frame.t`` in wall time (for real-time playback). Written to a temporary name, then renamed; a
    CameraError (nothing written) for a bad path, no frames, or frames of different sizes.
    """
    from qgait.io import commit
    from tracking.cameras.base import CameraError
    from tracking.cameras.realsense import _rs, check_recording_path

    path = check_recording_path(path)
    if depth_units <= 0:
        raise CameraError(f"depth units {depth_units}: must be positive (metres per Z16 step)")
    rs = _rs()
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}-{time.monotonic_ns()}.db3")
    cam = None
    n = 0
    try:
        start = t0 = None
        for frame in frames:
            if cam is None:
                cam = _SoftwareCamera(frame, depth_units, fps, name, serial)
                cam.recorder = rs.recorder(str(tmp), cam.device, compress)
                cam.start()
                start, t0 = time.monotonic(), frame.t
            if pace:
                wait = start + (frame.t - t0) - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            cam.push(frame)
            n += 1
        if cam is None:
            raise CameraError(f"{path}: no frames to record")
        cam.stop()
        cam = None
        gc.collect()  # the recorder (held by cam) writes and closes the bag when it is destroyed
        commit(tmp, path)
    except BaseException:
        cam = None
        gc.collect()
        if tmp.exists():
            tmp.unlink()
        raise
    return n


# ---------------------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m tracking.recording``."""
    p = argparse.ArgumentParser(prog="python -m tracking.recording",
                                description="Record a BOP scene as a RealSense ROS 2 bag (.db3).")
    p.add_argument("--scene", required=True, help="BOP scene folder (rgb/, depth/, scene_camera.json)")
    p.add_argument("--out", required=True, help="output recording, FILE.db3")
    p.add_argument("--config", help="TOML/YAML file with a [recording] table of RecordConfig fields")
    p.add_argument("--rate", type=float, dest="rate_hz", help="frame rate in Hz (t = image id / rate); default 60")
    p.add_argument("--depth-units", type=float, help="metres per Z16 depth step; default 0.0001")
    p.add_argument("--no-compress", dest="compress", action="store_false", default=None,
                   help="store frames uncompressed")
    p.add_argument("--pace", action="store_true", default=None, help="push frames in real time (for real-time "
                   "playback)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Record ``--scene`` to ``--out`` and write the configuration used beside it (FILE.config.json)."""
    args = build_parser().parse_args(argv)
    cfg = RecordConfig()
    if args.config:
        from qgait.config import load_overrides

        cfg = dataclasses.replace(cfg, **load_overrides(args.config, "recording",
                                                        {f.name for f in dataclasses.fields(RecordConfig)}))
    cli = {k: getattr(args, k) for k in ("rate_hz", "depth_units", "compress", "pace") if getattr(args, k) is not None}
    cfg = dataclasses.replace(cfg, **cli)
    from qgait.progress import progress
    from tracking.cameras.realsense import _rs, check_recording_path
    from tracking.cameras.scene import SceneCamera

    out = check_recording_path(args.out)
    cam = SceneCamera(args.scene, rate_hz=cfg.rate_hz)
    bar = progress(total=len(cam.im_ids), desc="recording", unit="frame", every=100)

    def counted(frames):
        for frame in frames:
            yield frame
            bar.update(1)

    try:
        n = record_frames(counted(cam.frames()), out, depth_units=cfg.depth_units, fps=max(1, round(cfg.rate_hz)),
                          compress=cfg.compress, pace=cfg.pace)
    finally:
        bar.close()
    info = {"config": dataclasses.asdict(cfg), "scene": str(args.scene), "frames": n,
            "format": "ROS 2 bag, SQLite3 (.db3), written by librealsense " + _rs().__version__}
    from qgait.io import atomic_write_text

    atomic_write_text(out.with_suffix(".config.json"), json.dumps(info, indent=2) + "\n")
    print(f"{out}: {n} frames")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
