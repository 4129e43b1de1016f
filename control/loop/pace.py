"""control.run's real-time figures and issue 14's targets: frames tracked per second, frames dropped, the pose age
at each controller decision and at each first read, bus polls per second, CPU time per thread, and the verdict
against ``REALTIME_TARGETS`` (the bus's rate against an idle loop is control.realtime_bench's).
"""

from __future__ import annotations

import numpy as np

REALTIME_TARGETS = {"frames_per_s": 60.0, "dropped_fraction": 0.01, "pose_age_p99_ms": 35.0}
"""Issue 14's wall-clock targets: frames tracked per second (the camera's rate), fraction of the camera's grid
dropped and pose age at the controller's decisions, p99 (at most). The bus's poll rate against an idle loop needs
the idle loop: control.realtime_bench measures it."""


def frames_per_s_floor() -> float:
    """The tracked frame rate (Hz) that meets the frame-rate target: the camera's 60 Hz less the share of frames
    the dropped-frames target lets go (59.4 Hz); a tracker that keeps the camera's pace but drops one frame
    tracks 59.97 frames/s, which a bare ">= 60" would count against it twice."""
    return REALTIME_TARGETS["frames_per_s"] * (1.0 - REALTIME_TARGETS["dropped_fraction"])


def source_ages(source) -> list[float]:
    """The age (s) of each new estimate when the controller first read it (TimedSource), taken or not."""
    return list(source.ages) if source is not None else []


def decision_ages(loop) -> list[float]:
    """The age (s) of each pose a decision of ObjectControl took, when it took it (a pose read but refused, e.g.
    one taken before the last action ended, is not in it)."""
    return [a for control in (loop.controls if loop is not None else []) for a in control.pose_ages_s]


def percentiles_ms(v: list[float]) -> dict | None:
    """Median, p95, p99 and max (ms) of ``v`` (s) with its count; None for none."""
    if not v:
        return None
    a = np.asarray(v) * 1e3
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "n": int(a.size)}


def camera_cpu(camera) -> dict[str, float]:
    """The wall-clock sim camera's CPU time (s): its rendering, in its thread or its child process, and with a
    child process the "sim-camera" thread's own (pacing, the world's state, the exchange, the copy)."""
    if getattr(camera, "process", None) is not None:
        return {"sim camera process (render)": camera.render_cpu_s,
                "sim camera thread (requests)": camera.request_cpu_s}
    return {"sim camera thread (render)": camera.render_cpu_s}


def pace_verdict(rt: dict) -> dict:
    """Whether a run's real-time figures met REALTIME_TARGETS: each target's value and verdict, and all of them
    (the frame rate against :func:`frames_per_s_floor`)."""
    age = (rt.get("pose_age_ms") or {}).get("p99")
    got = {"frames_per_s": rt.get("frames_per_s"), "dropped_fraction": rt.get("dropped_fraction"),
           "pose_age_p99_ms": age}
    met = {k: (v is not None and (v >= frames_per_s_floor() if k == "frames_per_s" else v <= REALTIME_TARGETS[k]))
           for k, v in got.items()}
    return {"targets": dict(REALTIME_TARGETS), "frames_per_s_floor": frames_per_s_floor(), "values": got,
            "met": met, "all_met": all(met.values()),
            "bus_poll_rate": "against the idle loop: python -m control.realtime_bench"}


def realtime_figures(stats, camera, ages: list[float], bus, cpu_s: dict[str, float], wall: float,
                     render_cpu_s: float, first_read_ages: list[float] | None = None) -> dict:
    """Frames tracked per second, frames dropped (of the camera's grid), pose age at the controller's decisions
    (ms: ``ages``, s, the poses the decisions took) and at its first read of each estimate (``first_read_ages``, s),
    bus polls per second (over the run and inside the driver's waits), CPU seconds and share of a core per thread."""
    frames = stats.frames if stats is not None else 0
    wall_s = stats.wall_s if stats is not None and stats.wall_s > 0 else wall
    first = stats is not None and stats.frames
    dropped = 0
    if camera is not None and getattr(camera, "stats", None) is not None and camera.stats.delivered:
        dropped = camera.stats.dropped
    span = frames + dropped
    return {
        "frames_tracked": frames,
        "frames_per_s": frames / wall_s if wall_s > 0 and first else 0.0,
        "frames_dropped": dropped,
        "dropped_fraction": dropped / span if span else 0.0,
        "track_ms": percentiles_ms(stats.latencies) if stats is not None else None,
        "pose_age_ms": percentiles_ms(ages),
        "pose_age_first_read_ms": percentiles_ms(first_read_ages or []),
        "bus_polls": len(bus.polls) if bus is not None else 0,
        "bus_polls_per_s": len(bus.polls) / wall if bus is not None and wall > 0 else 0.0,
        "bus_polls_per_s_in_motion": bus.poll_rate_in_motion() if bus is not None else None,
        "render_cpu_s": render_cpu_s,
        "cpu_s": cpu_s,
        "cpu_share_of_one_core": {k: v / wall for k, v in cpu_s.items()} if wall > 0 else {},
        "cpu_ms_per_frame": {k: v * 1e3 / frames for k, v in cpu_s.items()} if frames else {},
        "frames_rendered": int(getattr(camera, "rendered", 0) or 0),
        "render_cpu_ms_per_frame": (render_cpu_s * 1e3 / camera.rendered
                                    if getattr(camera, "rendered", 0) else None),
        "stream_error": stats.error if stats is not None else None,
    }
