"""The scene of a tracking sequence: a Model Q-like hand holding the object before a fixed D415, one frame.

A fixed, calibrated camera (``T_cam_hand`` and its intrinsics from the camera parameter file,
synth_data.sensor.camera), a palm plate on a hand body on a textured table before a textured wall, and
four fingers of two links each (synth_data.scene.clutter.finger_model) whose pads touch the object where its
surface meets the contact direction (never beyond its bounding sphere) and follow the gait of
synth_data.scene.motion. The hand's geometry is hand/modelq_params.toml's (synth_data.scene.hand_geometry):
each finger's base stands at the file's radius from the palm centre (turned with the palm rotary for the
coupled pair) and the palm plate reaches the farthest bases; the object's size enters through the contacts,
on its surface, from which each distal link leaves toward its base, so a larger object spreads the fingers
wider as on the real hand. A finger that would hide more than ``max_occlusion`` of the object is lowered down
its side (20 degrees at a time), then lifted away. Every frame goes through the D415 model
(synth_data.sensor.d415) with the sequence's light, white balance, blur and slow exposure drift.

Masks for BOP's gt info come from the renderer: the object alone (on a padded canvas when it reaches past
the image border), and the composite of object, fingers and static scene (instance id 1 = the object).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace

import numpy as np
import trimesh

from synth_data.bop import scene as bop
from synth_data.objects.model import ObjectModel
from synth_data.renderer.raycast import Light, RenderResult, cast_target, render
from synth_data.scene import clutter, motion
from synth_data.scene.hand_geometry import HAND
from synth_data.scene.motion import SequenceConfig, Track
from synth_data.sensor.camera import Camera, load_camera
from synth_data.sensor.d415 import noisy_depth, noisy_rgb
from synth_data.sensor.intrinsics import Intrinsics

PAD_PX = 200
"""Margin of the padded canvas the object is rendered on alone (px_count_all / bbox_obj count its
truncated part, as bop_toolkit's calc_gt_info does)."""
PROXIMAL_STEP_M = 0.005
"""Proximal links are made in lengths of this step (each length's ray-casting scene is built once)."""
PALM_THICKNESS_M = 0.012
BODY_HEIGHT_M = 0.08


def _solid(name: str, extents: tuple[float, float, float], centre: tuple[float, float, float],
           colour: tuple[float, float, float]) -> ObjectModel:
    """A plain-coloured box (extents and centre in metres, its own frame = the hand frame)."""
    box = trimesh.creation.box(extents=extents)
    box.apply_translation(centre)
    key = f"{name}:{extents}:{centre}:{colour}"
    return ObjectModel(name=name, vertices=np.asarray(box.vertices, float), faces=np.asarray(box.faces, np.int32),
                       face_colour=np.tile(np.asarray(colour, np.float32), (len(box.faces), 1)),
                       source=f"builtin:{name}", sha256=hashlib.sha256(key.encode()).hexdigest())


_PROXIMALS: dict[int, ObjectModel] = {}


def proximal_model(length_m: float) -> ObjectModel:
    """A proximal link: the finger model stretched to ``length_m`` rounded up to PROXIMAL_STEP_M (cached per
    length), tip at the origin, running along +z, pad facing -x."""
    steps = max(2, int(np.ceil(length_m / PROXIMAL_STEP_M - 1e-9)))
    if steps not in _PROXIMALS:
        distal = clutter.finger_model()
        v = distal.vertices.copy()
        v[:, 2] *= steps * PROXIMAL_STEP_M / clutter.FINGER_LENGTH_M
        _PROXIMALS[steps] = replace(distal, name=f"finger_proximal_{steps}", vertices=v,
                                    sha256=hashlib.sha256(f"{distal.sha256}:{steps}".encode()).hexdigest())
    return _PROXIMALS[steps]


@dataclass
class Setup:
    """Everything a frame needs that is fixed for the sequence (built identically in every process)."""

    model: ObjectModel
    cfg: SequenceConfig
    seed: int
    track: Track
    T_cam_hand: np.ndarray
    rest: np.ndarray  # (n, 4, 3) rest contact directions per frame
    radius: float
    base_radius: tuple[float, ...]  # (4,) m: each finger's base from the palm centre, FINGERS order
    palm_half: float
    light: Light
    white_balance: np.ndarray  # (3,)
    blur_px: float
    gamma: float
    gain0: float
    gain_period_s: float
    gain_phase: float
    wall_texture_seed: int
    statics: list[tuple[ObjectModel, np.ndarray]]  # (model, T_cam_x) of palm, body, table, wall
    T_hand_obj: np.ndarray  # (n, 4, 4) the track's poses
    contact_dirs: np.ndarray  # (n, 4, 3) finger contact directions, hand frame
    contact_reach: np.ndarray  # (n, 4) in radii (1 = touching)
    rotary: np.ndarray  # (n,) palm rotary angle, rad
    distal: ObjectModel

    def gain(self, k: int) -> float:
        """Exposure gain of frame k (slow drift about the sequence's gain)."""
        t = k / self.cfg.fps_hz
        return self.gain0 * (1 + self.cfg.exposure_drift * np.sin(2 * np.pi * t / self.gain_period_s + self.gain_phase))


def make_setup(model: ObjectModel, cfg: SequenceConfig, seed: int, camera: Camera | None = None) -> Setup:
    """The sequence's fixed parts drawn from ``seed``: motion, rest contacts, light, sensor drift, scene.

    The camera stands where ``camera`` places it and, when it is given, images with its intrinsics; by default
    it is the camera parameter file's, imaging with ``cfg.intrinsics`` (by default the same file's).
    """
    if camera is None:
        camera = load_camera()
    else:
        cfg = replace(cfg, intrinsics=camera.intrinsics)
    centre_obj, radius = model.bounding_sphere
    track = motion.gait_track(cfg, np.random.default_rng([seed, 1]), radius, centre_obj)
    rng = np.random.default_rng([seed, 2])
    rest = motion.rest_contacts(cfg, rng, track)
    s = cfg.sensor
    travel = np.array([rng.uniform(-0.4, 0.4), rng.uniform(0.3, 0.8), 1.0])  # from above the camera, downward
    light = Light(direction=tuple((travel / np.linalg.norm(travel)).tolist()),
                  diffuse=float(rng.uniform(*cfg.light_diffuse)), ambient=float(rng.uniform(*cfg.light_ambient)))
    wb = 1.0 + rng.uniform(-1, 1, 3) * s.white_balance
    blur, gamma, gain0 = rng.uniform(*s.blur_sigma_px), rng.uniform(*s.gamma), rng.uniform(*s.exposure_gain)
    period, phase = rng.uniform(*cfg.exposure_period_s), rng.uniform(0, 2 * np.pi)
    tex_seed = int(rng.integers(0, 2**31))
    T_cam_hand = camera.T_cam_hand.copy()
    dirs, reach = motion.finger_contacts(track, rest, cfg.release_factor)
    base_radius, palm_half = HAND.base_radius_m, HAND.palm_half_m
    tex_rng = np.random.default_rng(tex_seed)
    wall = clutter.textured_plane(clutter.random_texture(tex_rng), side_m=3.0, repeats=6.0, name="wall")
    table = clutter.textured_plane(clutter.random_texture(tex_rng), side_m=3.0, repeats=8.0, name="table")
    az = np.radians(camera.placement.azimuth_deg)
    n = np.array([np.cos(az), np.sin(az), 0.0])
    T_hand_wall = np.eye(4)
    T_hand_wall[:3, :3] = np.stack([np.array([-np.sin(az), np.cos(az), 0.0]), [0.0, 0.0, 1.0], n], axis=1)
    T_hand_wall[:3, 3] = -n * cfg.wall_distance_m + [0.0, 0.0, 0.3]
    T_hand_table = np.eye(4)
    T_hand_table[2, 3] = -PALM_THICKNESS_M - BODY_HEIGHT_M
    palm = _solid("palm", (2 * palm_half, 2 * palm_half, PALM_THICKNESS_M), (0, 0, -PALM_THICKNESS_M / 2),
                  (0.18, 0.18, 0.2))
    body = _solid("hand_body", (1.7 * palm_half, 1.7 * palm_half, BODY_HEIGHT_M),
                  (0, 0, -PALM_THICKNESS_M - BODY_HEIGHT_M / 2), (0.32, 0.33, 0.36))
    statics = [(palm, T_cam_hand), (body, T_cam_hand), (table, T_cam_hand @ T_hand_table),
               (wall, T_cam_hand @ T_hand_wall)]
    return Setup(model=model, cfg=cfg, seed=seed, track=track, T_cam_hand=T_cam_hand, rest=rest, radius=radius,
                 base_radius=base_radius, palm_half=palm_half, light=light, white_balance=wb, blur_px=float(blur),
                 gamma=float(gamma), gain0=float(gain0), gain_period_s=float(period), gain_phase=float(phase),
                 wall_texture_seed=tex_seed, statics=statics, T_hand_obj=track.T_hand_obj, contact_dirs=dirs,
                 contact_reach=reach, rotary=motion.palm_rotary_angle(track), distal=clutter.finger_model())


def surface_distance(model: ObjectModel, T_hand_obj: np.ndarray, centre_hand: np.ndarray, dirs: np.ndarray,
                     radius: float) -> np.ndarray:
    """Distance (m) from the object's centre to its surface along each hand-frame direction (k, 3), by
    casting rays inward from just outside the bounding sphere; within [0.3, 1] x radius (radius if missed)."""
    import open3d as o3d

    T_obj_hand = np.linalg.inv(T_hand_obj)
    start = 1.05 * radius
    origins = (centre_hand + dirs * start) @ T_obj_hand[:3, :3].T + T_obj_hand[:3, 3]
    rays = np.concatenate([origins, -dirs @ T_obj_hand[:3, :3].T], axis=1).astype(np.float32)
    t_hit = cast_target(model).scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)["t_hit"].numpy()
    dist = np.where(np.isfinite(t_hit), start - t_hit, radius)
    return np.clip(dist, 0.3 * radius, radius)


def _frame_basis(x_hint: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Rotation with z axis ``z`` and x axis the part of ``x_hint`` normal to it."""
    z = z / np.linalg.norm(z)
    x = x_hint - z * (x_hint @ z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def finger_links(setup: Setup, k: int, dirs: np.ndarray, reach: np.ndarray,
                 present: np.ndarray) -> list[tuple[ObjectModel, np.ndarray]]:
    """The distal and proximal links (model, hand-frame pose) of the present fingers at frame k.

    Each pad touches the object's surface along its contact direction (times its reach), facing the
    centre; the distal link leaves the contact tangentially toward the finger's base on the palm (on a
    circle of its base_radius at the contact's azimuth, turned with the palm rotary for the coupled pair); the
    proximal link runs from the knuckle to the base and just into the palm plate.
    """
    centre = setup.track.centre_hand[k]
    dist = surface_distance(setup.model, setup.T_hand_obj[k], centre, dirs, setup.radius) * reach
    rotary = setup.rotary[k]
    half_t = clutter.FINGER_THICKNESS_M / 2
    poses = []
    for i in np.nonzero(present)[0]:
        d = dirs[i]
        az = np.arctan2(setup.rest[k, i, 1], setup.rest[k, i, 0]) + (rotary if i < 2 else 0.0)
        base = np.array([setup.base_radius[i] * np.cos(az), setup.base_radius[i] * np.sin(az), 0.0])
        contact = centre + d * dist[i]
        u = (base - contact) - d * ((base - contact) @ d)
        if np.linalg.norm(u) < 1e-6:
            u = np.array([0.0, 0.0, -1.0])
        T_d = np.eye(4)
        T_d[:3, :3] = _frame_basis(d, u)
        T_d[:3, 3] = contact + d * half_t
        knuckle = T_d[:3, 3] + T_d[:3, 2] * clutter.FINGER_LENGTH_M
        T_p = np.eye(4)
        T_p[:3, :3] = _frame_basis(d, base - knuckle)
        T_p[:3, 3] = knuckle
        length = float(np.linalg.norm(base - knuckle)) + PALM_THICKNESS_M / 2
        poses += [(setup.distal, T_d), (proximal_model(length), T_p)]
    return poses


def composite(layers: list[RenderResult], ids: list[np.ndarray]) -> tuple[np.ndarray, ...]:
    """Per pixel the nearest of several renders of the same camera (0 depth = nothing there): rgb, depth (m),
    normals and the instance id from ``ids`` (one int array per layer; 0 where nothing is hit)."""
    base = layers[-1]
    depth = np.where(base.depth > 0, base.depth, np.inf).astype(np.float32)
    rgb, normals = base.rgb.copy(), base.normals.copy()
    inst = np.where(base.depth > 0, ids[-1], 0).astype(np.int32)
    for layer, lid in zip(layers[-2::-1], ids[-2::-1], strict=True):
        ys, xs = np.nonzero(layer.depth > 0)
        closer = layer.depth[ys, xs] < depth[ys, xs]
        ys, xs = ys[closer], xs[closer]
        depth[ys, xs] = layer.depth[ys, xs]
        rgb[ys, xs] = layer.rgb[ys, xs]
        normals[ys, xs] = layer.normals[ys, xs]
        inst[ys, xs] = lid[ys, xs]
    depth[~np.isfinite(depth)] = 0.0
    return rgb, depth, normals, inst


def bbox_xywh(mask: np.ndarray, offset: int = 0) -> list[int]:
    """BOP bbox (x, y, w, h) of a mask's pixels as bop_toolkit's calc_2d_bbox (w = x_max - x_min), shifted by
    ``-offset``; [-1, -1, -1, -1] for an empty mask."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()) - offset, int(ys.min()) - offset, int(xs.max() - xs.min()), int(ys.max() - ys.min())]


_STATIC: dict = {}


def static_layer(setup: Setup) -> RenderResult:
    """The palm, hand body, table and wall rendered once per process (they never move)."""
    key = (setup.seed, json.dumps(setup.cfg.to_dict(), sort_keys=True, default=str), setup.model.uid,
           setup.T_cam_hand.tobytes())
    if key not in _STATIC:
        _STATIC.clear()
        models, poses = zip(*setup.statics, strict=True)
        _STATIC[key] = render(list(models), list(poses), setup.cfg.intrinsics, light=setup.light,
                              instance_ids=[2, 3, 4, 5], nthreads=1)
    return _STATIC[key]


def render_object_alone(model: ObjectModel, T_cam_obj: np.ndarray, cam: Intrinsics,
                        light: Light) -> tuple[RenderResult, np.ndarray, int]:
    """The object alone in the image, its whole silhouette (bool, on a canvas padded by ``pad`` px when it
    reaches past the image border) and that pad."""
    centre, radius = model.bounding_sphere
    c = T_cam_obj[:3, :3] @ centre + T_cam_obj[:3, 3]
    inside = c[2] - radius > 0.05
    if inside:
        uv = cam.project(c[None])[0]
        reach = 1.2 * radius / (c[2] - radius) * max(cam.fx, cam.fy) + 2
        inside = reach <= uv[0] <= cam.width - 1 - reach and reach <= uv[1] <= cam.height - 1 - reach
    if inside:
        obj = render(model, T_cam_obj, cam, light=light, nthreads=1)
        return obj, obj.mask > 0, 0
    big = Intrinsics(cam.fx, cam.fy, cam.cx + PAD_PX, cam.cy + PAD_PX, cam.width + 2 * PAD_PX, cam.height + 2 * PAD_PX)
    full = render(model, T_cam_obj, big, light=light, nthreads=1)
    inner = (slice(PAD_PX, PAD_PX + cam.height), slice(PAD_PX, PAD_PX + cam.width))
    obj = RenderResult(full.rgb[inner], full.depth[inner], full.mask[inner], full.normals[inner], cam)
    return obj, full.mask > 0, PAD_PX


def lower_worst_finger(inst: np.ndarray, obj_mask: np.ndarray, px_all: int, max_occlusion: float,
                       dirs: np.ndarray, level: np.ndarray, present: np.ndarray) -> bool:
    """One step of the fingers' occlusion rule: when more than ``max_occlusion`` of the object's ``px_all`` pixels
    are hidden by fingers (instance ids 10-17 in ``inst``), lower the finger hiding most by 20 deg of elevation
    (``dirs``, unit contact directions, changed in place; ``level`` counts the lowerings), or after three lowerings
    lift it out of view (``present``). Returns whether a finger was moved, so the frame must be drawn again."""
    occluded = obj_mask & (inst != 1)
    if px_all == 0 or np.count_nonzero(occluded) <= max_occlusion * px_all:
        return False
    by = inst[occluded]
    by = by[(by >= 10) & (by < 18)]
    if by.size == 0:
        return False
    worst = int(np.argmax(np.bincount((by - 10) // 2, minlength=4)))
    level[worst] += 1
    if level[worst] > 3:  # lowered three times and still in the way: lift it out of view
        present[worst] = False
    else:
        el = np.arcsin(np.clip(dirs[worst, 2], -1, 1)) - np.radians(20.0)
        az = np.arctan2(dirs[worst, 1], dirs[worst, 0])
        dirs[worst] = [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
    return True


def render_frame(setup: Setup, k: int) -> dict:
    """Frame k: the sensor's rgb (uint8) and depth (m), the clean composite and masks, and its BOP gt info."""
    cfg, cam = setup.cfg, setup.cfg.intrinsics
    T_cam_obj = setup.T_cam_hand @ setup.T_hand_obj[k]
    obj, obj_full, pad = render_object_alone(setup.model, T_cam_obj, cam, setup.light)
    obj_mask = obj.mask > 0
    px_all = int(np.count_nonzero(obj_full))
    dirs, reach = setup.contact_dirs[k].copy(), setup.contact_reach[k].copy()
    present = np.ones(4, bool)
    level = np.zeros(4, int)
    static = static_layer(setup)
    while True:
        links = finger_links(setup, k, dirs, reach, present)
        ids = [10 + 2 * i + j for i in np.nonzero(present)[0] for j in (0, 1)]
        fingers = render([m for m, _ in links], [setup.T_cam_hand @ T for _, T in links], cam, light=setup.light,
                         instance_ids=ids, nthreads=1)
        rgb, depth, normals, inst = composite([obj, fingers, static],
                                              [obj.mask.astype(np.int32), fingers.mask.astype(np.int32),
                                               static.mask.astype(np.int32) + 100 * (static.mask > 0)])
        visib = inst == 1
        if not lower_worst_finger(inst, obj_mask, px_all, cfg.max_occlusion, dirs, level, present):
            break
    rng = np.random.default_rng([setup.seed, 3, k])
    sensor = cfg.sensor
    noisy_d = noisy_depth(depth, normals, cam, rng, sensor)
    frame_sensor = replace(sensor, exposure_gain=(setup.gain(k),) * 2, gamma=(setup.gamma,) * 2, white_balance=0.0,
                           blur_sigma_px=(setup.blur_px,) * 2)
    balanced = np.clip(rgb.astype(np.float32) * setup.white_balance + 0.5, 0, 255).astype(np.uint8)
    noisy_c = noisy_rgb(balanced, rng, frame_sensor)
    px_visib = int(np.count_nonzero(visib))
    info = bop.GtInfo(bbox_obj=tuple(bbox_xywh(obj_full, pad)) if px_visib else (-1, -1, -1, -1),
                      bbox_visib=tuple(bbox_xywh(visib)), px_count_all=px_all,
                      px_count_valid=int(np.count_nonzero(obj_mask & (noisy_d > 0))), px_count_visib=px_visib,
                      visib_fract=px_visib / px_all if px_all else 0.0)
    return {"rgb": noisy_c, "depth": noisy_d, "clean_depth": depth, "inst": inst, "obj_mask": obj_mask,
            "info": info, "T_cam_obj": T_cam_obj, "fingers_present": int(present.sum()),
            "fingers_lowered": int(np.count_nonzero(level))}
