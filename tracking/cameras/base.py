"""The camera port: what every frame source (BOP scene, live RealSense D415, recording, simulated camera) gives.

All three yield the same :class:`tracking.runtime.frame.Frame` (rgb uint8, depth float32 metres aligned to colour,
the colour stream's intrinsics, a timestamp in seconds and the source's frame number), so the tracker
cannot tell them apart. Each counts the frames it delivered and the frames it lost (gaps in the frame
numbers) in ``stats``, and is a context manager that closes its device or file.

pyrealsense2 is imported only when a RealSense source is opened, so ``SceneCamera`` works without it.
Units at the boundary: RealSense depth is uint16 in the device's depth units (``get_depth_scale()``,
metres per unit), timestamps are milliseconds; BOP depth is uint16 in ``depth_scale`` millimetres.
Both are converted to metres and seconds here, once.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from qgait.errors import InputError
from synth_data.sensor.intrinsics import Intrinsics
from tracking.runtime.frame import Frame

WAIT_S = 0.2
"""How long one ``try_wait_for_frames`` call of a playback waits before it checks the playback status (s)."""


class CameraError(InputError):
    """A camera or recording cannot be used; the message names the device or file and what to do."""


@dataclass
class FrameStats:
    """Frames delivered by a source, frames lost on the way (gaps in the source's frame numbers) and
    framesets skipped because they repeated an already delivered colour frame (``repeated``)."""

    delivered: int = 0
    dropped: int = 0
    repeated: int = 0
    last_index: int | None = None

    def note(self, index: int) -> None:
        """Count one delivered frame with frame number ``index``; a jump of k > 1 counts k - 1 dropped."""
        if self.last_index is not None and index > self.last_index + 1:
            self.dropped += index - self.last_index - 1
        self.delivered += 1
        self.last_index = index


@runtime_checkable
class FrameSource(Protocol):
    """Anything that yields aligned RGB-D Frames: a simulated, live or recorded camera."""

    intrinsics: Intrinsics
    stats: FrameStats

    def frames(self) -> Iterator[Frame]:
        """The frames, in order, until the source ends (a live camera does not end)."""
        ...

    def close(self) -> None:
        """Release the device or file; safe to call twice."""
        ...

    def __enter__(self) -> FrameSource: ...

    def __exit__(self, *exc: object) -> None: ...


class _Closing:
    """Context-manager behaviour shared by the sources: ``with Source(...) as cam:`` closes on exit."""

    def close(self) -> None:  # pragma: no cover - overridden
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
