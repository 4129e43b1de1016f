"""In-hand finger-gaiting motion of a grasped object, frame by frame at the camera rate: pure functions.

The object is held over the palm of a Model Q-like hand (DESIGN.md hand frame: origin at the palm centre,
z out of the palm, x along the coupled pair's contacts, y along the individually actuated pair). A
trajectory is a series of gaits, alternately about the hand's x axis (roll, finger pushing) and z axis
(yaw, palm rotary), each of 1-4 strokes in one sense: a stroke is an extrinsic rotation about that axis
through the object's centre with a smooth (raised-cosine) speed profile, followed by a regrasp (the
fingers switch contacts: the object jumps a few degrees within a few frames, drawn as
synth_data.scene.grasp_noise draws every regrasp jump) and a pause. On top: a
slow drift of the rotation about the uncontrolled y axis, small smooth translations, and a few sudden
perturbations, alternately a push of 1-2 cm that the compliant grasp then slowly absorbs and a twist of
10-20 degrees that stays. Every draw comes from the Generator passed in.

Per frame k the rotation is ``R_k = Rot(w_k) R_{k-1}`` with ``w_k`` a rotation vector in the hand frame
(the increment between frames k-1 and k); the object's bounding-sphere centre is at ``centre_hand[k]``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from synth_data.scene.grasp_noise import regrasp_jump
from synth_data.sensor.d415 import D415Model
from synth_data.sensor.intrinsics import D415_640x480, Intrinsics

AXES = {"x": np.array([1.0, 0.0, 0.0]), "y": np.array([0.0, 1.0, 0.0]), "z": np.array([0.0, 0.0, 1.0])}
"""Hand-frame unit axes by name."""


@dataclass(frozen=True)
class SequenceConfig:
    """One tracking sequence: motion, hand, camera, scene and sensor. SI units; angles in degrees.

    Ranges ``(lo, hi)`` are drawn uniformly once per stroke / event / sequence, as their comment says.
    """

    n_frames: int = 600
    fps_hz: float = 60.0
    # ---- motion (synth_data.scene.motion)
    object_height_m: tuple[float, float] = (0.05, 0.08)  # object centre above the palm (per sequence)
    palm_clearance_m: float = 0.012  # least gap between the object's bounding sphere and the palm
    start_pause_s: float = 0.3  # still at the start (the tracker's first frames)
    gait_speed_deg_s: tuple[float, float] = (15.0, 45.0)  # mean angular speed of a stroke
    stroke_deg: tuple[float, float] = (10.0, 35.0)  # angle turned by one stroke
    strokes_per_gait: tuple[int, int] = (1, 4)  # strokes about the same axis and sense in a row
    pause_s: tuple[float, float] = (0.15, 0.6)  # still after each regrasp
    regrasp_deg: tuple[float, float] = (2.0, 5.0)  # slip when the fingers switch contacts
    regrasp_frames: int = 3  # frames the regrasp jump is spread over
    drift_deg: float = 6.0  # amplitude of the slow rotation drift about the hand y axis
    drift_period_s: tuple[float, float] = (6.0, 20.0)  # periods of its two sine components
    translation_m: float = 0.003  # amplitude of the small smooth translations, per axis
    translation_period_s: tuple[float, float] = (3.0, 10.0)
    perturbations_per_s: float = 0.3  # sudden pushes / twists per second of sequence
    first_perturbation_s: float = 1.5  # none before this time
    perturbation_push_m: tuple[float, float] = (0.01, 0.02)  # size of a push
    perturbation_twist_deg: tuple[float, float] = (10.0, 20.0)  # size of a twist
    perturbation_frames: tuple[int, int] = (1, 2)  # frames a perturbation happens within
    push_recovery_s: float = 0.6  # time constant of the compliant return after a push
    # ---- hand (synth_data.bop.sequence)
    contact_elevation_deg: tuple[float, float] = (-10.0, 40.0)  # contacts above the equator (new at each regrasp)
    release_factor: float = 1.3  # a released finger's pad sits this many radii from the centre
    max_occlusion: float = 0.4  # fingers never hide more than this fraction of the object
    # ---- camera and scene (synth_data.bop.sequence)
    camera_distance_m: float = 0.45  # camera to palm centre
    camera_elevation_deg: float = 30.0  # camera above the palm plane, seen from the palm centre
    camera_azimuth_deg: float = -55.0  # from the hand x axis, about z
    wall_distance_m: float = 0.5  # background wall behind the hand, from the palm centre
    light_diffuse: tuple[float, float] = (0.6, 0.9)
    light_ambient: tuple[float, float] = (0.25, 0.4)
    exposure_drift: float = 0.05  # relative amplitude of the slow exposure drift (per sequence)
    exposure_period_s: tuple[float, float] = (8.0, 20.0)
    depth_scale_mm: float = 1.0  # depth PNG units (mm per unit), as the D415's z16 stream
    intrinsics: Intrinsics = D415_640x480
    sensor: D415Model = field(default_factory=D415Model)

    @property
    def duration_s(self) -> float:
        """Length of the sequence in seconds."""
        return self.n_frames / self.fps_hz

    def to_dict(self) -> dict:
        """JSON-able form (recorded in sequence_meta.json)."""
        return asdict(self)


@dataclass
class Track:
    """A trajectory of T_hand_obj at the camera rate, with what happens when.

    ``phase[k]``: ``pause``, ``stroke_x``, ``stroke_z``, ``regrasp`` or ``perturbation``;
    ``gait_axis[k]`` / ``gait_angle_rad[k]``: the stroke under way and the angle turned since its start
    (fingers carrying the object turn with it; back to 0 over the regrasp); ``events``: JSON-able dicts
    with ``kind`` (``stroke``, ``regrasp``, ``perturbation``) and ``frames`` (first, last inclusive).
    """

    R_hand_obj: np.ndarray  # (n, 3, 3)
    centre_hand: np.ndarray  # (n, 3) metres: the object's bounding-sphere centre in the hand frame
    centre_obj: np.ndarray  # (3,) metres: that centre in the object's model frame
    timestamps_s: np.ndarray  # (n,)
    phase: list[str]
    gait_axis: list[str]
    gait_angle_rad: np.ndarray  # (n,)
    events: list[dict]
    height_m: float  # nominal centre height above the palm

    @property
    def T_hand_obj(self) -> np.ndarray:
        """(n, 4, 4) poses of the object in the hand frame, metres."""
        n = len(self.R_hand_obj)
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, :3] = self.R_hand_obj
        T[:, :3, 3] = self.centre_hand - np.einsum("nij,j->ni", self.R_hand_obj, self.centre_obj)
        return T

    def event_frames(self, kind: str) -> list[int]:
        """All frames (sorted) covered by events of one kind."""
        out: set[int] = set()
        for e in self.events:
            if e["kind"] == kind:
                out.update(range(e["frames"][0], e["frames"][1] + 1))
        return sorted(out)


def raised_cosine_steps(total: float, n: int) -> np.ndarray:
    """n increments summing to ``total`` whose rate follows sin^2 (smooth start and stop)."""
    w = np.sin(np.pi * (np.arange(n) + 0.5) / n) ** 2
    return total * w / w.sum()


def smooth_signal(t: np.ndarray, amplitude: float, periods: tuple[float, float], rng: np.random.Generator,
                  dims: int = 1) -> np.ndarray:
    """A slow bounded signal (len(t), dims): two sines per dimension with random periods and phases,
    peak value at most ``amplitude`` (in its units)."""
    out = np.zeros((len(t), dims))
    for d in range(dims):
        for _ in range(2):
            period = rng.uniform(*periods)
            out[:, d] += 0.5 * amplitude * np.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi))
    return out


def _gait_schedule(cfg: SequenceConfig, rng: np.random.Generator, inc: np.ndarray, phase: list[str],
                   gait_axis: list[str], gait_angle: np.ndarray, events: list[dict]) -> None:
    """Fill rotation increments (hand frame), phases and gait angles with strokes, regrasps and pauses."""
    n, fps = cfg.n_frames, cfg.fps_hz
    k = int(round(cfg.start_pause_s * fps))
    axis = "z" if rng.random() < 0.5 else "x"
    while k < n:
        axis = "x" if axis == "z" else "z"  # gaits alternate between the two rotation modes
        sign = 1.0 if rng.random() < 0.5 else -1.0
        for _ in range(int(rng.integers(cfg.strokes_per_gait[0], cfg.strokes_per_gait[1] + 1))):
            if k >= n:
                return
            angle = np.radians(rng.uniform(*cfg.stroke_deg))
            speed = np.radians(rng.uniform(*cfg.gait_speed_deg_s))
            steps = raised_cosine_steps(sign * angle, max(3, int(round(angle / speed * fps))))
            first = k
            done = 0.0
            for s in steps:
                if k >= n:
                    break
                inc[k] += s * AXES[axis]
                done += s
                phase[k], gait_axis[k], gait_angle[k] = f"stroke_{axis}", axis, done
                k += 1
            events.append({"kind": "stroke", "axis": axis, "frames": [first, k - 1],
                           "angle_deg": float(np.degrees(done))})
            # regrasp: the fingers return to their rest positions and the object slips a little
            m = cfg.regrasp_frames
            jump_axis, jump = regrasp_jump(rng, cfg.regrasp_deg)
            first = k
            for j, s in enumerate(raised_cosine_steps(jump, m)):
                if k >= n:
                    break
                inc[k] += s * jump_axis
                phase[k], gait_axis[k], gait_angle[k] = "regrasp", axis, done * (1 - (j + 1) / m)
                k += 1
            if k > first:
                events.append({"kind": "regrasp", "axis": axis, "frames": [first, k - 1],
                               "jump_deg": float(np.degrees(jump)), "jump_axis": jump_axis.tolist()})
            k += int(round(rng.uniform(*cfg.pause_s) * fps))


def _perturbations(cfg: SequenceConfig, rng: np.random.Generator, inc: np.ndarray, push: np.ndarray,
                   phase: list[str], events: list[dict]) -> None:
    """Add sudden twists (into the rotation increments) and pushes (offsets decaying back), alternately (the
    first drawn), at random times, one in each of equal spans of the sequence after ``first_perturbation_s``."""
    n, fps = cfg.n_frames, cfg.fps_hz
    lo, hi = cfg.first_perturbation_s, cfg.duration_s - 0.3
    count = int(round(cfg.perturbations_per_s * cfg.duration_s))
    if count < 1 or hi <= lo:
        return
    edges = np.linspace(lo, hi, count + 1)
    t = np.arange(n) / fps
    first_push = rng.random() < 0.5
    for j in range(count):
        k0 = int(round(rng.uniform(edges[j], edges[j + 1]) * fps))
        m = int(rng.integers(cfg.perturbation_frames[0], cfg.perturbation_frames[1] + 1))
        k1 = min(k0 + m, n) - 1
        if k0 >= n:
            continue
        direction = rng.standard_normal(3)
        direction /= np.linalg.norm(direction)
        if (j % 2 == 0) == first_push:
            size = rng.uniform(*cfg.perturbation_push_m)
            direction[2] *= 0.5  # pushes come mostly from the side
            direction /= np.linalg.norm(direction)
            ramp = np.clip((t - t[k0] + 1.0 / fps) / ((k1 - k0 + 1) / fps), 0, 1)
            decay = np.where(np.arange(n) > k1, np.exp(-(t - t[k1]) / cfg.push_recovery_s), 1.0)
            push[:] += (ramp * decay)[:, None] * direction * size
            event = {"kind": "perturbation", "type": "push", "frames": [k0, k1], "size_m": float(size),
                     "direction": direction.tolist()}
        else:
            size = np.radians(rng.uniform(*cfg.perturbation_twist_deg))
            for s, k in zip(raised_cosine_steps(size, k1 - k0 + 1), range(k0, k1 + 1), strict=True):
                inc[k] += s * direction
            event = {"kind": "perturbation", "type": "twist", "frames": [k0, k1],
                     "size_deg": float(np.degrees(size)), "axis": direction.tolist()}
        for k in range(k0, k1 + 1):
            phase[k] = "perturbation"
        events.append(event)


def gait_track(cfg: SequenceConfig, rng: np.random.Generator, radius_m: float,
               centre_obj: np.ndarray | None = None) -> Track:
    """A finger-gaiting trajectory of ``cfg.n_frames`` frames for an object whose bounding sphere has
    radius ``radius_m`` (metres) and centre ``centre_obj`` (model frame, metres; default the origin)."""
    n, fps = cfg.n_frames, cfg.fps_hz
    if n < 1:
        raise ValueError(f"n_frames must be at least 1, got {n}")
    t = np.arange(n) / fps
    inc = np.zeros((n, 3))
    push = np.zeros((n, 3))
    phase, gait_axis = ["pause"] * n, [""] * n
    gait_angle = np.zeros(n)
    events: list[dict] = []
    height = max(rng.uniform(*cfg.object_height_m), radius_m + cfg.palm_clearance_m)
    R0 = Rotation.random(random_state=rng)
    _gait_schedule(cfg, rng, inc, phase, gait_axis, gait_angle, events)
    drift = smooth_signal(t, np.radians(cfg.drift_deg), cfg.drift_period_s, rng)[:, 0]
    inc[1:] += np.diff(drift)[:, None] * AXES["y"]
    wobble = smooth_signal(t, cfg.translation_m, cfg.translation_period_s, rng, dims=3)
    _perturbations(cfg, rng, inc, push, phase, events)
    inc[0] = 0.0
    rots = [R0]
    for k in range(1, n):
        rots.append(Rotation.from_rotvec(inc[k]) * rots[-1])
    R = np.stack([r.as_matrix() for r in rots])
    centre = np.array([0.0, 0.0, height]) + wobble - wobble[0] + push
    events.sort(key=lambda e: (e["frames"][0], e["kind"]))
    return Track(R_hand_obj=R, centre_hand=centre,
                 centre_obj=np.zeros(3) if centre_obj is None else np.asarray(centre_obj, float),
                 timestamps_s=t, phase=phase, gait_axis=gait_axis, gait_angle_rad=gait_angle, events=events,
                 height_m=float(height))


FINGERS = ("coupled_a", "coupled_b", "single_3", "single_4")
"""The Model Q's four fingers: the coupled pair (actuator 1, on +-x at palm rotary zero) and the
individually actuated pair (actuators 3 and 4, on +-y)."""


def rest_contacts(cfg: SequenceConfig, rng: np.random.Generator, track: Track) -> np.ndarray:
    """Per frame the fingers' rest contact directions (n, 4, 3) from the object's centre, hand frame, in
    FINGERS order: azimuths 0, 180, 90, 270 degrees (with a few degrees of jitter, fixed per sequence);
    elevations drawn from contact_elevation_deg at the start and anew at every regrasp (the fingers take
    new contacts), moving there linearly over the regrasp's frames."""
    n = len(track.phase)
    az = np.radians(np.array([0.0, 180.0, 90.0, 270.0]) + rng.uniform(-8, 8, 4))
    cur = np.radians(rng.uniform(*cfg.contact_elevation_deg, 4))
    el = np.repeat(cur[None], n, axis=0)
    for e in track.events:
        if e["kind"] != "regrasp":
            continue
        a, b = e["frames"]
        new = np.radians(rng.uniform(*cfg.contact_elevation_deg, 4))
        w = (np.arange(a, b + 1) - a + 1) / (b - a + 1)
        el[a:b + 1] = cur + (new - cur) * w[:, None]
        el[b + 1:] = new
        cur = new
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def finger_contacts(track: Track, rest: np.ndarray, release_factor: float) -> tuple[np.ndarray, np.ndarray]:
    """Per frame the fingers' contact directions (n, 4, 3), hand frame, and their reach (n, 4) in radii of the
    bounding sphere (1 = touching, ``release_factor`` = lifted off), following the gait from the per-frame
    rest directions ``rest`` (n, 4, 3).

    A z stroke turns the coupled pair with the palm rotary (its directions rotate about z with the object)
    while the individually actuated pair lets go; an x stroke rolls the object on the coupled pair's axis
    while the individually actuated pair pushes (their contacts rotate about x with it). Over a regrasp
    everything returns to rest (``gait_angle_rad`` goes back to 0).
    """
    n = len(track.gait_angle_rad)
    dirs = np.array(rest, dtype=float, copy=True)
    reach = np.ones((n, 4))
    for k in range(n):
        axis, angle = track.gait_axis[k], track.gait_angle_rad[k]
        if not axis:
            continue
        R = Rotation.from_rotvec(angle * AXES[axis]).as_matrix()
        if axis == "z":
            dirs[k, :2] = rest[k, :2] @ R.T
            lift = 1.0 if track.phase[k] != "stroke_z" else release_factor
            reach[k, 2:] = lift
        else:
            dirs[k, 2:] = rest[k, 2:] @ R.T
    return dirs, reach


def palm_rotary_angle(track: Track) -> np.ndarray:
    """The palm rotary angle (n,) in radians: the z-stroke gait angle (0 at rest)."""
    return np.where(np.array(track.gait_axis) == "z", track.gait_angle_rad, 0.0)
