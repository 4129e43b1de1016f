"""RealSense frame sources: a live D415 and a recorded ``.bag``/``.db3`` file played back, both FrameSources.

pyrealsense2 is imported only when a RealSense source is opened. Units at the boundary: RealSense depth is
uint16 in the device's depth units (``get_depth_scale()``, metres per unit), timestamps are milliseconds;
both are converted to metres and seconds here, once.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from qgait.io import commit
from synth_data.sensor.intrinsics import Intrinsics
from tracking.cameras.base import WAIT_S, CameraError, FrameStats, _Closing
from tracking.runtime.frame import Frame


def _rs() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise CameraError("pyrealsense2 is not installed: pip install pyrealsense2 (Intel RealSense SDK 2)") from None
    return rs


def intrinsics_from_rs(intr: Any) -> Intrinsics:
    """Our Intrinsics (px) from an ``rs.intrinsics`` (fx, fy, ppx, ppy, width, height; distortion dropped)."""
    return Intrinsics(float(intr.fx), float(intr.fy), float(intr.ppx), float(intr.ppy),
                      int(intr.width), int(intr.height))


def stream_modes(device: Any) -> set[tuple[str, str, int, int, int]]:
    """Every (stream, format, width, height, fps) video mode a RealSense device's sensors offer."""
    modes = set()
    for sensor in device.query_sensors():
        for p in sensor.get_stream_profiles():
            if p.is_video_stream_profile():
                v = p.as_video_stream_profile()
                modes.add((p.stream_type().name, p.format().name, v.width(), v.height(), p.fps()))
    return modes


def _mode_list(modes: Iterable[tuple[str, str, int, int, int]], stream: str, fmt: str) -> str:
    got = sorted({(w, h, f) for s, m, w, h, f in modes if s == stream and m == fmt}, reverse=True)
    return ", ".join(f"{w}x{h}@{f}" for w, h, f in got) or "none"


def check_stream_modes(modes: set[tuple[str, str, int, int, int]], name: str, color: tuple[int, int, int],
                       depth: tuple[int, int, int]) -> None:
    """CameraError unless the device offers colour rgb8 and depth z16 at (width, height, fps) each."""
    for stream, fmt, (w, h, f) in (("color", "rgb8", color), ("depth", "z16", depth)):
        if (stream, fmt, w, h, f) not in modes:
            raise CameraError(f"{name}: {stream} {w}x{h}@{f} ({fmt}) is not a mode of this device; "
                              f"its {stream} modes are {_mode_list(modes, stream, fmt)}")


def select_device(devices: Sequence[Any], serial: str | None) -> Any:
    """The device with this serial number (or the only/first one when serial is None); CameraError if none."""
    rs = _rs()
    if not devices:
        raise CameraError("no RealSense device connected: plug the D415 into a USB 3 port and check it with "
                          "rs-enumerate-devices, or run without a camera (--camera playback FILE.db3 or "
                          "--camera sim --scene DIR)")
    if serial is None:
        return devices[0]
    found = []
    for d in devices:
        s = d.get_info(rs.camera_info.serial_number)
        if s == str(serial):
            return d
        found.append(f"{s} ({d.get_info(rs.camera_info.name)})")
    raise CameraError(f"RealSense device with serial {serial} not found; connected: {', '.join(found)}")


def _colour_array(frame: Any, rs: Any, where: str) -> np.ndarray:
    fmt = frame.get_profile().format()
    data = np.asanyarray(frame.get_data())
    if fmt == rs.format.rgb8:
        return data.copy()
    if fmt == rs.format.bgr8:
        return data[..., ::-1].copy()
    if fmt == rs.format.rgba8:
        return data[..., :3].copy()
    if fmt == rs.format.bgra8:
        return data[..., 2::-1].copy()
    raise CameraError(f"{where}: colour format {fmt.name} is not supported; record colour as rgb8 or bgr8")


def _already_aligned(depth_profile: Any, color_profile: Any) -> bool:
    """Whether depth is registered to colour already: same intrinsics and identity (or no) extrinsics."""
    di = depth_profile.as_video_stream_profile().get_intrinsics()
    ci = color_profile.as_video_stream_profile().get_intrinsics()
    same = (di.width, di.height, di.fx, di.fy, di.ppx, di.ppy, list(di.coeffs)) == \
        (ci.width, ci.height, ci.fx, ci.fy, ci.ppx, ci.ppy, list(ci.coeffs))
    if not same:
        return False
    try:
        e = depth_profile.get_extrinsics_to(color_profile)
    except RuntimeError:
        return True
    return bool(np.allclose(np.reshape(e.rotation, (3, 3)), np.eye(3)) and np.allclose(e.translation, 0.0))


class _RsSource(_Closing):
    """What a live and a recorded RealSense have in common: a started pipeline turned into Frames."""

    where: str
    stats: FrameStats
    intrinsics: Intrinsics
    depth_scale: float
    timestamp_domain: str | None

    def _setup(self, profile: Any) -> None:
        """Read intrinsics, depth units and alignment from a started pipeline profile."""
        rs = self._rs
        depth_p, color_p = profile.get_stream(rs.stream.depth), profile.get_stream(rs.stream.color)
        self.intrinsics = intrinsics_from_rs(color_p.as_video_stream_profile().get_intrinsics())
        self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self._align = None if _already_aligned(depth_p, color_p) else rs.align(rs.stream.color)
        self.stats = FrameStats()
        self.timestamp_domain = None

    def _to_frame(self, frameset: Any) -> Frame | None:
        """A Frame from a pipeline frameset (aligned to colour first if needed); None if one stream is missing
        or the colour frame was delivered already."""
        color = frameset.get_color_frame()
        if not color:
            return None
        index = int(color.get_frame_number())
        if self.stats.last_index is not None and index <= self.stats.last_index:
            # The pipeline completes a frameset it could not match with the other stream's last frame;
            # a colour frame already delivered is not a new frame (seen in playback across frame gaps).
            self.stats.repeated += 1
            return None
        if self._align is not None:
            frameset = self._align.process(frameset)
        depth, color = frameset.get_depth_frame(), frameset.get_color_frame()
        if not depth or not color:
            return None
        rgb = _colour_array(color, self._rs, self.where)
        z = (np.asanyarray(depth.get_data()).astype(np.float64) * self.depth_scale).astype(np.float32)
        if z.shape != rgb.shape[:2]:
            raise CameraError(f"{self.where}: depth {z.shape[1]}x{z.shape[0]} is not aligned to colour "
                              f"{rgb.shape[1]}x{rgb.shape[0]}")
        self.timestamp_domain = color.get_frame_timestamp_domain().name
        self.stats.note(index)
        return Frame(index=index, t=color.get_timestamp() / 1000.0, rgb=rgb, depth=z, intrinsics=self.intrinsics)

    def close(self) -> None:
        """Stop the pipeline (idempotent)."""
        pipe, self._pipe = getattr(self, "_pipe", None), None
        if pipe is not None:
            with contextlib.suppress(RuntimeError):
                pipe.stop()


class RealSenseCamera(_RsSource):
    """A live RealSense (D415) through a pyrealsense2 pipeline: depth z16 aligned to colour rgb8.

    ``width``, ``height``, ``fps`` choose the colour mode, ``depth_width``/``depth_height`` the depth mode
    (default: the colour size). The device's own colour intrinsics and depth units are used; ``Frame.t`` is
    the frame's hardware-derived timestamp (``get_timestamp()`` ms -> s; its domain, usually global_time,
    in ``timestamp_domain``); dropped frames are counted from gaps in the colour frame numbers. With
    ``record_to`` (a .db3 path) the stream is also recorded by librealsense (to a temporary name, renamed
    on close).
    """

    def __init__(self, serial: str | None = None, width: int = 640, height: int = 480, fps: int = 60,
                 depth_width: int | None = None, depth_height: int | None = None,
                 record_to: str | Path | None = None, timeout_s: float = 5.0) -> None:
        rs = self._rs = _rs()
        self.timeout_s = timeout_s
        self._pipe = None
        self._record_tmp = self._record_to = None
        device = select_device(list(rs.context().query_devices()), serial)
        self.serial = device.get_info(rs.camera_info.serial_number)
        self.where = f"RealSense {device.get_info(rs.camera_info.name)} (serial {self.serial})"
        dsize = (depth_width or width, depth_height or height)
        check_stream_modes(stream_modes(device), self.where, (width, height, fps), (*dsize, fps))
        cfg = rs.config()
        cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.depth, dsize[0], dsize[1], rs.format.z16, fps)
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        if record_to is not None:
            self._record_to = Path(record_to)
            self._record_tmp = _temp_recording_path(self._record_to)
            cfg.enable_record_to_file(str(self._record_tmp))
        pipe = rs.pipeline()
        try:
            profile = pipe.start(cfg)
        except RuntimeError as e:
            raise CameraError(f"{self.where}: cannot start streaming ({e}); unplug and replug it, and check "
                              "that no other program uses it") from None
        self._pipe = pipe
        self._setup(profile)

    def frames(self) -> Iterator[Frame]:
        """Live frames until closed; CameraError when the device sends nothing for ``timeout_s``."""
        while self._pipe is not None:
            ok, frameset = self._pipe.try_wait_for_frames(int(self.timeout_s * 1000))
            if not ok:
                raise CameraError(f"{self.where}: no frames for {self.timeout_s:g} s; check the USB 3 cable "
                                  "and power, then replug the camera")
            frame = self._to_frame(frameset)
            if frame is not None:
                yield frame

    def close(self) -> None:
        """Stop streaming; a recording is closed and renamed onto its final name."""
        super().close()
        tmp, self._record_tmp = self._record_tmp, None
        if tmp is not None:
            import gc

            gc.collect()  # the recorder writes its file when the pipeline's device is released
            if tmp.exists():
                commit(tmp, self._record_to)


def check_recording_path(path: str | Path) -> Path:
    """The output path of a recording, checked: librealsense 2.59 writes only ``*.db3``, into an existing folder."""
    path = Path(path)
    if path.suffix != ".db3":
        raise CameraError(f"{path}: librealsense 2.59 records ROS 2 bags only: the name must end in .db3")
    if not path.parent.is_dir():
        raise CameraError(f"{path}: folder {path.parent} does not exist; create it first")
    return path


def _temp_recording_path(path: Path) -> Path:
    """A temporary name beside ``path`` that librealsense accepts (it must end in .db3); checks the path."""
    path = check_recording_path(path)
    return path.with_name(f".{path.stem}.tmp-{os.getpid()}-{time.monotonic_ns()}.db3")


class PlaybackCamera(_RsSource):
    """A RealSense recording (.db3 ROS 2 bag as librealsense 2.59 writes it, or a ROS 1 .bag) as a camera.

    With ``realtime`` False (the default) playback waits for the consumer, so no frame is lost however
    slowly frames are read; with True it follows the recording's clock (librealsense's message times) and a
    slow consumer loses frames. ``frames()`` ends cleanly at the end of the file. Depth that is already
    registered to colour (same intrinsics, identity extrinsics: recordings made by tracking.recording) is
    passed through unchanged; other recordings (a live D415) are aligned to colour with ``rs.align``.
    """

    def __init__(self, path: str | Path, realtime: bool = False, stall_s: float = 10.0) -> None:
        rs = self._rs = _rs()
        self.path = Path(path)
        self.where = str(self.path)
        self.realtime = realtime
        self.stall_s = stall_s
        self._pipe = None
        if not self.path.is_file():
            raise CameraError(f"{self.path}: recording not found; record one with --record FILE.db3 or "
                              "python -m tracking.recording --scene DIR --out FILE.db3")
        pipe, cfg = rs.pipeline(), rs.config()
        cfg.enable_device_from_file(str(self.path), repeat_playback=False)
        try:
            resolved = cfg.resolve(rs.pipeline_wrapper(pipe))
        except RuntimeError as e:
            reason = str(e).split("Reason: ")[-1]
            raise CameraError(f"{self.path}: not a readable RealSense recording ({reason}); it may be truncated "
                              "or not a recording: record it again") from None
        streams = {p.stream_type() for p in resolved.get_streams()}
        missing = [s.name for s in (rs.stream.depth, rs.stream.color) if s not in streams]
        if missing:
            raise CameraError(f"{self.path}: the recording has no {' or '.join(missing)} stream; "
                              "record depth and colour")
        self._playback = resolved.get_device().as_playback()
        self._playback.set_real_time(realtime)
        # Started paused: the pipeline starts the sensors one by one, and the reading thread would otherwise
        # begin before the colour sensor is started and lose the first frames (2.59.1: 3 runs in 60).
        # resume() waits for the reading thread, which in non-real-time mode waits for the consumer: called
        # from this thread it stalled for librealsense's 10 s flush timeout in 3 runs of 40, so it runs in
        # a helper thread (pyrealsense2 releases the GIL) while frames() consumes (0 stalls in 100 runs).
        self._playback.pause()
        try:
            profile = pipe.start(cfg)
        except RuntimeError as e:
            raise CameraError(f"{self.path}: cannot play the recording ({e}); record it again") from None
        self._pipe = pipe
        self._setup(profile)
        self._resume = threading.Thread(target=self._playback.resume, name="playback-resume", daemon=True)
        self._resume.start()

    @property
    def duration_s(self) -> float:
        """The recording's length in seconds (librealsense's message clock)."""
        return self._playback.get_duration().total_seconds()

    def frames(self) -> Iterator[Frame]:
        """Every frame of the file, in order; ends at the end of the file (CameraError if playback stalls)."""
        rs = self._rs
        last = time.monotonic()
        while self._pipe is not None:
            ok, frameset = self._pipe.try_wait_for_frames(int(WAIT_S * 1000))
            if ok:
                last = time.monotonic()
                frame = self._to_frame(frameset)
                if frame is not None:
                    yield frame
                continue
            if self._playback.current_status() == rs.playback_status.stopped:
                return
            if time.monotonic() - last > self.stall_s:
                raise CameraError(f"{self.path}: playback sent no frame for {self.stall_s:g} s and did not "
                                  "reach the end; the file may be damaged")

    def close(self) -> None:
        """Stop the playback (idempotent)."""
        resume = getattr(self, "_resume", None)
        if resume is not None:
            resume.join(timeout=15.0)  # bounded by librealsense's own 10 s flush timeout
        super().close()
