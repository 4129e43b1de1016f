"""Training pairs for the tracker, as se(3)-TrackNet makes them.

A pair is what the tracker sees in one step: an observed RGB-D crop of the object at pose B (with
clutter, fingers, lighting changes and D415 noise) and a clean rendering at pose A = B perturbed
(direction uniform on the sphere, magnitude |N(0, max)| truncated at max), both cropped with the same
window computed from pose A.

Two options make pairs camera-independent (the defaults keep the pairs every earlier data set holds, and their
metadata, which names neither option):

- ``crop_scheme="area"``: the observed crop is rendered at the camera's own resolution over the window (at most
  ``supersample`` x the crop, at least 8 px), the sensor noise is applied there, and it is resampled to the crop by
  synth_data.sensor.resample's ``area`` scheme, as the tracker resamples a real frame; ``bilinear`` renders it at the
  crop's resolution directly.
- ``camera_range``: each pair draws its colour camera, distance and depth profile from a
  synth_data.sensor.profiles.CameraRange (synth_data/sensor/camera_range.toml) instead of the fixed
  ``intrinsics``, ``distance_m`` and ``sensor``. The labels are B relative to A in the camera frame:
``d_t = t_B - t_A`` (metres) and ``d_rot = rotvec(R_B R_A^T)`` (radians), so that
``R_B = Rot(d_rot) R_A`` and ``t_B = t_A + d_t``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from synth_data.objects.model import ObjectModel
from synth_data.renderer.raycast import Light, cast_target, crop_window, render
from synth_data.scene import clutter
from synth_data.sensor import kernels as noise_kernels
from synth_data.sensor.d415 import D415Model, noisy_depth, noisy_rgb
from synth_data.sensor.intrinsics import D415_640x480, Intrinsics
from synth_data.sensor.profiles import CameraRange, camera_range_from_dict
from synth_data.sensor.resample import resample_crop
from synth_data.vec3 import norm3, random_rotation, rotvec_matrix

DRAWS = 3
"""Version of how pairs are drawn from a seed, recorded in a data set's metadata (a folder without it is version 1):
raised whenever the same seed and configuration give other pairs (other draws, or other occluders such as the
hand's fingertips when its parameter file changes), so that a folder begun by another version is not completed
with pairs of this one."""


@dataclass(frozen=True)
class PairConfig:
    """How pairs are drawn. Lengths in metres, angles in degrees, crop sizes in pixels."""

    crop_px: int = 128
    crop_margin: float = 1.1
    max_translation_m: float = 0.02
    max_rotation_deg: float = 15.0
    distance_m: tuple[float, float] = (0.3, 0.8)
    centre_region: float = 0.6  # the object's centre projects inside this central fraction of the image
    fingers: tuple[int, int] = (0, 4)  # number of Model Q fingertips, inclusive range
    distractors: tuple[int, int] = (0, 3)
    distractor_pool: int = 256  # distinct random distractor objects per data set, drawn from per pair
    background_prob: float = 0.9  # else no background (no return, black)
    background_pool: int = 24  # distinct random background textures per data set
    light_diffuse: tuple[float, float] = (0.3, 1.0)
    light_ambient: tuple[float, float] = (0.15, 0.55)
    intrinsics: Intrinsics = D415_640x480
    sensor: D415Model = field(default_factory=D415Model)
    crop_scheme: str = "bilinear"  # how the observed crop is made (see the module's docstring)
    supersample: int = 2  # crop_scheme "area": the observed crop is rendered at most this x crop_px
    camera_range: CameraRange | None = None  # None: the fixed intrinsics, distance_m and sensor

    def to_dict(self) -> dict:
        """JSON-able form (recorded in metadata and model cards); the camera-independence options appear only
        when set, so a configuration without them reads as every earlier data set's metadata does."""
        d = asdict(replace(self, camera_range=None))
        d["intrinsics"] = asdict(self.intrinsics)
        if self.crop_scheme == "bilinear":
            for key in ("crop_scheme", "supersample"):
                d.pop(key)
        d.pop("camera_range")
        if self.camera_range is not None:
            d["camera_range"] = self.camera_range.to_dict()
        return d


def pair_config_from_dict(data: dict) -> PairConfig:
    """The PairConfig of a ``to_dict`` form (a data set's metadata or a run's configuration)."""
    d = dict(data)
    d["intrinsics"] = Intrinsics(**d["intrinsics"])
    d["sensor"] = D415Model(**{k: tuple(v) if isinstance(v, list) else v for k, v in d["sensor"].items()})
    if d.get("camera_range") is not None:
        d["camera_range"] = camera_range_from_dict(d["camera_range"])
    return PairConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def sample_perturbation(rng: np.random.Generator, max_translation: float,
                        max_rotation: float) -> tuple[np.ndarray, np.ndarray]:
    """A random (translation (3,) metres, rotation vector (3,) radians): each a direction uniform on the
    sphere times a magnitude |N(0, max)| truncated (redrawn) at max."""

    def one(limit: float) -> np.ndarray:
        d = rng.standard_normal(3)
        d /= norm3(d)
        while True:
            mag = abs(rng.normal(0.0, limit))
            if mag <= limit:
                return d * mag

    return one(max_translation), one(max_rotation)


def perturb_pose(T: np.ndarray, d_t: np.ndarray, d_rot: np.ndarray) -> np.ndarray:
    """The pose ``T`` moved by a camera-frame translation d_t (metres) and rotation vector d_rot (rad):
    R' = Rot(d_rot) R, t' = t + d_t."""
    out = np.eye(4)
    out[:3, :3] = rotvec_matrix(d_rot) @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + d_t
    return out


def relative_labels(T_A: np.ndarray, T_B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d_t, d_rot) with T_B = perturb_pose(T_A, d_t, d_rot): metres and radians, camera frame."""
    d_t = T_B[:3, 3] - T_A[:3, 3]
    d_rot = Rotation.from_matrix(T_B[:3, :3] @ T_A[:3, :3].T).as_rotvec()
    return d_t, d_rot


def sample_object_pose(model: ObjectModel, cfg: PairConfig, rng: np.random.Generator,
                       cam: Intrinsics | None = None) -> np.ndarray:
    """A random T_cam_obj: any orientation, centre at ``distance_m`` (the camera range's when it has one)
    projecting near the centre of the image of ``cam`` (default: the configuration's intrinsics)."""
    cam = cfg.intrinsics if cam is None else cam
    z = rng.uniform(*(cfg.distance_m if cfg.camera_range is None else cfg.camera_range.distance_m))
    lo, hi = 0.5 - cfg.centre_region / 2, 0.5 + cfg.centre_region / 2
    u, v = rng.uniform(lo, hi) * cam.width, rng.uniform(lo, hi) * cam.height
    centre_cam = np.array([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z])
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = centre_cam - T[:3, :3] @ model.bounding_sphere[0]
    return T


def random_light(cfg: PairConfig, rng: np.random.Generator) -> Light:
    """A directional light from the camera's side of the scene with random strength."""
    d = rng.standard_normal(3)
    d[2] = abs(d[2]) + 0.3
    return Light(direction=tuple((d / norm3(d)).tolist()), diffuse=rng.uniform(*cfg.light_diffuse),
                 ambient=rng.uniform(*cfg.light_ambient))


class PairMaker:
    """Draws training pairs of one object; holds the background and distractor pools, which depend only on
    the seed, and builds their ray-casting structures once."""

    def __init__(self, model: ObjectModel, cfg: PairConfig, seed: int):
        self.model, self.cfg = model, cfg
        pool_rng = np.random.default_rng([seed, 7_777])
        self.backgrounds = [clutter.textured_plane(clutter.random_texture(pool_rng), name=f"bg{k}",
                                                   repeats=float(pool_rng.uniform(1, 8)))
                            for k in range(cfg.background_pool)]
        self.distractors = clutter.distractor_pool(np.random.default_rng([seed, 7_778]), max(cfg.distractor_pool, 1))
        self.finger = clutter.finger_model()
        self.render_light = Light()
        for m in [model, self.finger, *self.backgrounds, *self.distractors]:
            cast_target(m)  # built now, not during the first pairs
        warm_up(self)

    def make(self, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """One pair: obs_rgb, obs_depth (metres), ren_rgb, ren_depth (metres), d_t, d_rot, T_A, T_B, window
        (x0, y0, side in full-image pixels), obs_object_px (pixels of the object visible)."""
        cfg, model = self.cfg, self.model
        cam, sensor, profile = cfg.intrinsics, cfg.sensor, None
        if cfg.camera_range is not None:
            cam = cfg.camera_range.sample_intrinsics(rng)
        T_B = sample_object_pose(model, cfg, rng, cam)
        d_t, d_rot = sample_perturbation(rng, cfg.max_translation_m, np.radians(cfg.max_rotation_deg))
        T_A = perturb_pose(T_B, -d_t, -d_rot)  # so that perturb_pose(T_A, d_t, d_rot) == T_B, as labelled
        centre, _ = model.bounding_sphere
        window = crop_window(T_A, centre, model.diameter, cam, cfg.crop_margin)
        crop_cam = cam.crop(*window, cfg.crop_px)
        if cfg.camera_range is not None:
            nearest = float((T_B[:3, :3] @ centre + T_B[:3, 3])[2]) - model.diameter / 2
            profile, sensor = cfg.camera_range.sample_profile(rng, nearest)
        obs_px = cfg.crop_px
        if cfg.crop_scheme == "area":  # the camera's own resolution over the window, within bounds
            obs_px = int(min(max(8, round(window[2])), cfg.supersample * cfg.crop_px))
        obs_cam = cam.crop(*window, obs_px)

        centre_B = T_B[:3, :3] @ centre + T_B[:3, 3]
        radius = model.diameter / 2
        models, poses = [model], [T_B]
        for _ in range(int(rng.integers(cfg.fingers[0], cfg.fingers[1] + 1))):
            models.append(self.finger)
            poses.append(clutter.place_finger(centre_B, radius, rng))
        for _ in range(int(rng.integers(cfg.distractors[0], cfg.distractors[1] + 1))):
            models.append(self.distractors[int(rng.integers(len(self.distractors)))])
            poses.append(clutter.distractor_pose(centre_B, radius, rng))
        if rng.random() < cfg.background_prob:
            models.append(self.backgrounds[int(rng.integers(len(self.backgrounds)))])
            poses.append(clutter.background_pose(centre_B[2] + radius, rng))
        obs = render(models, poses, obs_cam, light=random_light(cfg, rng), nthreads=1)
        ren = render(model, T_A, crop_cam, light=self.render_light, nthreads=1)
        pixel_scale = obs_cam.fx / cam.fx
        obs_rgb = noisy_rgb(obs.rgb, rng, sensor, pixel_scale, fast_noise=True)
        obs_depth = noisy_depth(obs.depth, obs.normals, obs_cam, rng, sensor, fast_noise=True)
        object_px = np.count_nonzero(obs.mask == 1)
        if cfg.crop_scheme == "area":  # resampled as the tracker resamples a frame's window
            obs_rgb, obs_depth = resample_crop(obs_rgb, obs_depth, (0.0, 0.0, float(obs_px)), cfg.crop_px, "area")
            object_px = round(object_px * (cfg.crop_px / obs_px) ** 2)
        extra = {}
        if cfg.camera_range is not None:
            extra = {"camera": np.array([cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height], np.float32),
                     "profile": np.int8([p[0] for p in cfg.camera_range.profiles].index(profile))}
        return {
            "obs_rgb": obs_rgb,
            "obs_depth": obs_depth,
            "ren_rgb": ren.rgb,
            "ren_depth": ren.depth,
            "d_t": d_t.astype(np.float32),
            "d_rot": d_rot.astype(np.float32),
            "T_A": T_A.astype(np.float32),
            "T_B": T_B.astype(np.float32),
            "window": np.asarray(window, np.float32),
            "obs_object_px": np.int32(object_px),
            **extra,
        }


def warm_up(maker: PairMaker) -> None:
    """Compile (or load from numba's on-disk cache) every kernel a pair needs, by making throw-away pairs from
    a generator of its own (the maker's pools and caches are left as they were), so that the first real pair
    does not pay for it."""
    rng = np.random.default_rng(0)
    cfg = maker.cfg
    small = replace(cfg, crop_px=16, fingers=(1, 1), distractors=(1, 1), background_prob=1.0)
    warm = PairMaker.__new__(PairMaker)
    warm.__dict__.update(maker.__dict__, cfg=small)
    for _ in range(2):
        stack_pairs([warm.make(rng)])
    for blur in (0.0, 0.5):  # the colour noise with and without blur
        noisy_rgb(np.zeros((8, 8, 3), np.uint8), rng, replace(cfg.sensor, blur_sigma_px=(blur, blur)))


def stack_pairs(pairs: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Pairs stacked into arrays; depth stored as uint16 tenths of a millimetre (0 = no return)."""
    depth_keys = ("obs_depth", "ren_depth")
    out = {k: np.stack([p[k] for p in pairs]) for k in pairs[0] if k not in depth_keys}
    for k in depth_keys:
        if k not in pairs[0]:
            continue
        if all(p[k].dtype == np.float32 for p in pairs):  # one compiled pass per pair, no float copy
            out[k] = np.empty((len(pairs), *pairs[0][k].shape), np.uint16)
            for i, p in enumerate(pairs):
                noise_kernels.to_tenths_mm(np.ascontiguousarray(p[k]), out[k][i])
        else:
            out[k] = np.clip(np.round(np.stack([p[k] for p in pairs]) * 10_000.0), 0, 65_535).astype(np.uint16)
    return {k: out[k] for k in pairs[0]}


def unstack_depth(depth_u16: np.ndarray) -> np.ndarray:
    """Depth in metres (float32) from the uint16 tenths of a millimetre of a shard."""
    return depth_u16.astype(np.float32) * 1e-4
