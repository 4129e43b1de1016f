"""The wall-clock sim camera's renderer in a child process, off the parent's global interpreter lock.

    rp = RenderProcess(model, cfg, seed, bank_size)      # starts the child; it builds its scene and bank
    rgb, depth, T_cam_obj, visib, cpu_s = rp.render(k, T_hand_obj, rotary_rad, push_rad, reach)
    rp.close()                                           # child ended, shared memory unlinked; safe to call twice

SimCamera(realtime=True, render="process") (control.run's default for the trained tracker) renders through this,
so the camera's ray casting and noise run on another core than the tracker, truly in parallel. The child is a
fresh interpreter (``python -m tracking.cameras.sim_process``, started with subprocess: nothing of the parent's
threads, locks or main module) that builds the very same in-process windowed camera,
``SimCamera(realtime=True, render="thread")`` with the model, config and seed sent to it, and renders with its
``render_state``: a frame from the child equals, bit for bit, the in-process render of the same state.

Per frame the parent sends the world's state at the frame's grid time (index k, ``T_hand_obj`` 4x4 m, the
posture's rotary angle rad, the two push angles rad, the four reaches in bounding radii) over a socket pair
(multiprocessing Connection); the child writes rgb (H, W, 3) uint8 and depth (H, W) float32 m into one POSIX
shared-memory buffer and answers with the truth (``T_cam_obj``, visible fraction) and the render's CPU time (s).
The exchange is strictly one request, one answer (the parent's "sim-camera" thread asks for the next frame only
once it has copied the last out), so one buffer is the whole ring; the copy means a frame handed on never changes
under its reader.

Shutdown, on every path: :meth:`RenderProcess.close` (SimCamera.close, control.run's finally) asks the child to
stop, then terminates and at last kills it, and unlinks the shared memory; the same runs when the object is
collected or the interpreter exits (``weakref.finalize``). The child ignores SIGINT (the parent's handler stops
the run and closes the camera), unblocks SIGTERM/SIGHUP (a parent that blocked them while starting it does not
make it unkillable), and ends by itself when the parent dies, SIGKILL included: its end of the socket pair reads
EOF (or its parent's pid changes). The segment is the parent's alone (multiprocessing.shared_memory, registered
with the parent's resource tracker, which unlinks it if the parent dies without closing; the child maps it by
path and registers nothing). An error in the child is sent back and raised in the parent (RuntimeError naming
it); a child that dies closes its end, which the parent reads as EOF and raises RuntimeError with the exit code:
the parent never hangs on a dead child (a start or a frame beyond ``START_TIMEOUT_S`` / ``FRAME_TIMEOUT_S`` also
raises).
"""

from __future__ import annotations

import contextlib
import mmap
import os
import signal
import subprocess
import sys
import threading
import time
import traceback
import weakref
from multiprocessing import Pipe, shared_memory
from multiprocessing.connection import Connection, wait
from pathlib import Path

import numpy as np

START_TIMEOUT_S = 300.0
"""Longest wait (s) for the child to import, build its scene and bank and render its warm-up frame."""
FRAME_TIMEOUT_S = 60.0
"""Longest wait (s) for one frame from a started child."""
REPO_ROOT = Path(__file__).resolve().parents[2]


def _views(buf, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """rgb (H, W, 3) uint8 and depth (H, W) float32 on one buffer of H * W * 7 bytes."""
    h, w = shape
    return (np.ndarray((h, w, 3), np.uint8, buffer=buf),
            np.ndarray((h, w), np.float32, buffer=buf, offset=h * w * 3))


class _Parts:
    """What a RenderProcess owns (the child, its connection, the shared memory and the views on it), closable
    without the RenderProcess itself (the finalizer holds this, not it)."""

    def __init__(self, proc: subprocess.Popen, conn: Connection, shm: shared_memory.SharedMemory,
                 shape: tuple[int, int]) -> None:
        self.proc, self.conn, self.shm = proc, conn, shm
        self.lock = threading.Lock()  # one exchange at a time; close waits for the one under way
        self.rgb, self.depth = _views(shm.buf, shape)
        self.closed = False

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        got = self.lock.acquire(timeout=1.0)  # an exchange under way ends when the child does (EOF)
        try:
            if got:
                with contextlib.suppress(OSError, ValueError):
                    self.conn.send(("stop",))
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(2.0)
        finally:
            if got:
                self.lock.release()
        if self.proc.poll() is None:
            self.proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(2.0)
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        with self.lock:  # no reader left in the buffer
            self.rgb = self.depth = None
            self.conn.close()
            self.shm.close()
            with contextlib.suppress(FileNotFoundError):
                self.shm.unlink()


class RenderProcess:
    """The windowed sim camera's renderer in a child process (module docstring)."""

    def __init__(self, model, cfg, seed: int, bank_size: int) -> None:
        cam = cfg.intrinsics
        shape = (int(cam.height), int(cam.width))
        shm = shared_memory.SharedMemory(create=True, size=shape[0] * shape[1] * 7)  # rgb 3 B + depth 4 B a pixel
        parent, child = Pipe(duplex=True)
        try:
            env = dict(os.environ)
            env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT)] + [p for p in (env.get("PYTHONPATH"),) if p])
            proc = subprocess.Popen([sys.executable, "-m", "tracking.cameras.sim_process", str(child.fileno()),
                                     str(os.getpid())], pass_fds=[child.fileno()], env=env, stdin=subprocess.DEVNULL)
        except BaseException:
            parent.close()
            shm.close()
            shm.unlink()
            raise
        finally:
            child.close()  # the child's end lives in the child alone: its death ends the connection here
        self.parts = _Parts(proc, parent, shm, shape)
        self._finalizer = weakref.finalize(self, self.parts.close)
        self._ready = False
        with contextlib.suppress(OSError):  # a child that already died: the first exchange says so
            parent.send(("setup", model, cfg, int(seed), int(bank_size), shm.name, shape))

    @property
    def pid(self) -> int:
        """The child's process id."""
        return self.parts.proc.pid

    @property
    def shm_name(self) -> str:
        """The shared memory segment's name (/dev/shm/<name> on Linux)."""
        return self.parts.shm.name

    def _recv(self, timeout_s: float):
        p = self.parts
        if not wait([p.conn], timeout=timeout_s):
            raise RuntimeError(f"SimCamera render process: no answer in {timeout_s:.0f} s")
        try:
            msg = p.conn.recv()
        except (EOFError, OSError):
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.proc.wait(2.0)
            raise RuntimeError(f"SimCamera render process exited (exit code {p.proc.poll()})") from None
        if msg[0] == "error":
            raise RuntimeError(f"SimCamera render process failed: {msg[1]}")
        return msg

    def wait_ready(self) -> None:
        """Block until the child has built its scene and rendered its warm-up frame (RuntimeError if it died)."""
        with self.parts.lock:
            self._wait_ready()

    def _wait_ready(self) -> None:
        if self.parts.closed:
            raise RuntimeError("SimCamera render process: closed")
        if not self._ready:
            msg = self._recv(START_TIMEOUT_S)
            if msg[0] != "ready":
                raise RuntimeError(f"SimCamera render process: unexpected message {msg[0]!r} at start")
            self._ready = True

    def render(self, k: int, T_hand_obj: np.ndarray, rotary_rad: float, push_rad, reach):
        """Frame k of the state: (rgb copy, depth copy, T_cam_obj (4x4, m), visible fraction, render CPU s)."""
        p = self.parts
        with p.lock:
            self._wait_ready()
            with contextlib.suppress(OSError):  # a dead child: its EOF is read next
                p.conn.send(("render", int(k), np.asarray(T_hand_obj, float), float(rotary_rad),
                             tuple(float(v) for v in push_rad), tuple(float(v) for v in reach)))
            msg = self._recv(FRAME_TIMEOUT_S)
            if msg[0] != "frame" or msg[1] != k:
                raise RuntimeError(f"SimCamera render process: expected frame {k}, got {msg[:2]!r}")
            return p.rgb.copy(), p.depth.copy(), msg[2], msg[3], msg[4]

    def close(self) -> None:
        """End the child and unlink the shared memory (safe to call twice)."""
        self._finalizer()


class _Posture:
    def __init__(self, rotary_rad: float, push_rad: tuple, reach: tuple) -> None:
        self.rotary_rad, self.push_rad, self.reach = rotary_rad, push_rad, reach


def child_main(fd: int, ppid: int) -> None:
    """The child: receive the camera's setup, build the in-process windowed camera, render each requested state
    into the shared memory (mapped by path, so nothing is registered with a resource tracker)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM, signal.SIGHUP})
    conn = Connection(fd)
    buf = rgb = depth = None
    try:
        _, model, cfg, seed, bank_size, shm_name, shape = conn.recv()
        from tracking.cameras.sim import SimCamera

        shm_fd = os.open(f"/dev/shm/{shm_name}", os.O_RDWR)
        try:
            buf = mmap.mmap(shm_fd, shape[0] * shape[1] * 7)
        finally:
            os.close(shm_fd)
        rgb, depth = _views(buf, shape)
        cam = SimCamera(None, model, None, cfg, seed=seed, realtime=True, bank_size=bank_size, render="thread")
        cam.render_state(0, cam.setup.T_hand_obj[0], _Posture(0.0, (0.0, 0.0), (1.0, 1.0, 1.0, 1.0)))  # warm-up
        conn.send(("ready",))
        while True:
            if not conn.poll(1.0):
                if os.getppid() != ppid:
                    break
                continue
            msg = conn.recv()
            if msg[0] == "stop":
                break
            _, k, T, rotary, push, reach = msg
            t0 = time.thread_time()
            frame, truth = cam.render_state(k, T, _Posture(rotary, push, reach))
            if frame.rgb.shape != rgb.shape or frame.depth.shape != depth.shape or frame.depth.dtype != np.float32:
                raise ValueError(f"frame of shape {frame.rgb.shape} / depth {frame.depth.shape} "
                                 f"{frame.depth.dtype}, expected {rgb.shape} / {depth.shape} float32")
            rgb[...] = frame.rgb
            depth[...] = frame.depth
            conn.send(("frame", k, truth.T_cam_obj, truth.visib_fract, time.thread_time() - t0))
    except (EOFError, BrokenPipeError, ConnectionResetError):
        pass  # the parent is gone
    except BaseException as exc:  # noqa: BLE001 -- sent to the parent, which raises it
        with contextlib.suppress(OSError, ValueError):
            conn.send(("error", f"{type(exc).__name__}: {exc} ({traceback.format_exc(limit=-2).strip()})"))
    finally:
        rgb = depth = None
        if buf is not None:
            buf.close()
        conn.close()


if __name__ == "__main__":
    child_main(int(sys.argv[1]), int(sys.argv[2]))
