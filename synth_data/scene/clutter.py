"""What surrounds the object in training data: Model Q fingertips, distractor objects, backgrounds.

All models here are built procedurally in metres; placements are 4x4 ``T_cam_x`` poses drawn from a
numpy Generator. The fingertips are the hand's distal links, of the size hand/modelq_params.toml gives
(synth_data.scene.hand_geometry).
"""

from __future__ import annotations

import hashlib
import math

import cv2
import numpy as np
import trimesh

from synth_data.objects.model import ObjectModel
from synth_data.scene.hand_geometry import HAND
from synth_data.vec3 import norm3, random_rotation, rotvec_matrix

FINGER_WIDTH_M = HAND.link.link_width_m
"""Width of a Model Q finger link (m), from hand/modelq_params.toml."""
FINGER_THICKNESS_M = HAND.link.link_thickness_m
"""Thickness of a finger link, pad face to back (m), from hand/modelq_params.toml."""
FINGER_LENGTH_M = HAND.link.distal_link_m
"""Length of the distal link (m), from hand/modelq_params.toml."""


def _solid(name: str, mesh: trimesh.Trimesh, colour: np.ndarray) -> ObjectModel:
    """An ObjectModel of one plain colour (RGB in [0, 1]) from a trimesh."""
    m = len(mesh.faces)
    key = f"{name}:{np.round(mesh.vertices, 6).tobytes().hex()[:64]}:{np.round(colour, 3)}"
    return ObjectModel(name=name, vertices=np.asarray(mesh.vertices, float), faces=np.asarray(mesh.faces, np.int32),
                       face_colour=np.tile(np.asarray(colour, np.float32), (m, 1)), source=f"builtin:{name}",
                       sha256=hashlib.sha256(key.encode()).hexdigest())


def finger_model(colour: tuple[float, float, float] = (0.12, 0.12, 0.14),
                 pad_colour: tuple[float, float, float] = (0.35, 0.33, 0.3)) -> ObjectModel:
    """A Model Q distal finger link: a box with its tip at the origin, running along +z, pad facing -x."""
    box = trimesh.creation.box(extents=(FINGER_THICKNESS_M, FINGER_WIDTH_M, FINGER_LENGTH_M))
    box.apply_translation((0, 0, FINGER_LENGTH_M / 2))
    model = _solid("finger", box, np.asarray(colour))
    centres = box.triangles_center
    pad = centres[:, 0] < -FINGER_THICKNESS_M / 2 + 1e-9
    model.face_colour[pad] = pad_colour
    model.sha256 = hashlib.sha256((model.sha256 + str(pad_colour)).encode()).hexdigest()
    return model


def place_finger(centre_cam: np.ndarray, radius: float, rng: np.random.Generator,
                 contact_dir: np.ndarray | None = None) -> np.ndarray:
    """A pose T_cam_finger whose pad touches the object's bounding sphere (centre, radius in metres).

    The contact direction is random, biased toward the sides of the object as seen from the camera
    (where a hand's fingers are), unless given; the link leaves the object roughly tangentially.
    """
    if contact_dir is None:
        d0, d1, d2 = rng.standard_normal(3).tolist()
        d2 *= 0.5
    else:
        d0, d1, d2 = (float(v) for v in contact_dir)
    d0, d1, d2 = _unit(d0, d1, d2)
    a0, a1, a2 = rng.standard_normal(3).tolist()
    k = a0 * d0 + a1 * d1 + a2 * d2
    a0, a1, a2 = _unit(a0 - k * d0, a1 - k * d1, a2 - k * d2)
    a0, a1, a2 = _unit(a0 + 0.4 * d0, a1 + 0.4 * d1, a2 + 0.4 * d2)  # mostly tangential, a little outward
    k = d0 * a0 + d1 * a1 + d2 * a2
    x0, x1, x2 = _unit(d0 - k * a0, d1 - k * a1, d2 - k * a2)  # pad normal (-x) faces the object
    y0, y1, y2 = a1 * x2 - a2 * x1, a2 * x0 - a0 * x2, a0 * x1 - a1 * x0  # y = a x x
    reach = radius * rng.uniform(0.75, 1.0)
    half = FINGER_THICKNESS_M / 2
    c0, c1, c2 = (float(v) for v in centre_cam)
    T = np.array([[x0, y0, a0, c0 + d0 * reach + x0 * half],
                  [x1, y1, a1, c1 + d1 * reach + x1 * half],
                  [x2, y2, a2, c2 + d2 * reach + x2 * half],
                  [0.0, 0.0, 0.0, 1.0]])
    return T


def _unit(x: float, y: float, z: float) -> tuple[float, float, float]:
    """The 3-vector (x, y, z) scaled to unit length."""
    n = 1.0 / math.sqrt(x * x + y * y + z * z)
    return x * n, y * n, z * n


def random_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A random RGB texture (size x size, uint8): blobs, stripes, checks, shapes and lines mixed."""
    kind = int(rng.integers(0, 4))
    base = rng.integers(0, 256, 3)
    img = np.empty((size, size, 3), np.uint8)
    img[:] = base
    if kind == 0:  # smooth colour blobs
        coarse = rng.integers(0, 256, (int(rng.integers(2, 9)),) * 2 + (3,)).astype(np.uint8)
        img = cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)
    elif kind == 1:  # stripes
        period = int(rng.integers(6, 48))
        other = rng.integers(0, 256, 3)
        stripes = (np.arange(size) // period) % 2 == 1
        img[:, stripes] = other
        img = cv2.warpAffine(img, cv2.getRotationMatrix2D((size / 2, size / 2), float(rng.uniform(0, 180)), 1.5),
                             (size, size), borderMode=cv2.BORDER_REFLECT)
    elif kind == 2:  # checks
        period = int(rng.integers(8, 64))
        other = rng.integers(0, 256, 3)
        yy, xx = np.mgrid[:size, :size]
        img[((yy // period) + (xx // period)) % 2 == 1] = other
    for _ in range(int(rng.integers(0, 12))):  # shapes and lines on top
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        p = tuple(int(v) for v in rng.integers(0, size, 2))
        q = tuple(int(v) for v in rng.integers(0, size, 2))
        if rng.random() < 0.5:
            cv2.line(img, p, q, colour, int(rng.integers(1, 6)))
        else:
            cv2.rectangle(img, p, q, colour, -1 if rng.random() < 0.5 else 2)
    noise = rng.normal(0, rng.uniform(0, 12), img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def textured_plane(texture: np.ndarray, side_m: float = 2.0, repeats: float = 4.0, name: str = "plane") -> ObjectModel:
    """A square plane (side metres) in the z = 0 plane of its frame, normal +z, tiled with a texture."""
    h = side_m / 2
    verts = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    uv = np.array([[0, 0], [repeats, 0], [repeats, repeats], [0, repeats]], np.float32)
    digest = hashlib.sha256(texture.tobytes() + f"{side_m}:{repeats}".encode()).hexdigest()
    return ObjectModel(name=name, vertices=verts, faces=faces, face_colour=np.ones((2, 3), np.float32),
                       face_uv=uv[faces], face_texture=np.zeros(2, np.int16), textures=[texture],
                       source=f"builtin:{name}", sha256=digest)


def background_pose(object_depth: float, rng: np.random.Generator, gap: tuple[float, float] = (0.04, 0.6),
                    max_tilt_deg: float = 35.0) -> np.ndarray:
    """A pose T_cam_plane for a background plane facing the camera, ``gap`` metres behind an object at
    ``object_depth``: half a turn about x (the plane's +z normal toward the camera), then a tilt about an axis
    in the image plane of ``max_tilt_deg`` x u x |g| / sqrt(2) (u uniform in [0, 1), g two standard normals:
    on average 0.44 x max_tilt_deg; over it in about one draw in eleven)."""
    tilt = rotvec_matrix(np.array([*rng.standard_normal(2), 0.0]) * (np.radians(max_tilt_deg) / np.sqrt(2)
                                                                      * rng.random()))
    T = np.eye(4)
    T[:3, :3] = tilt * _FLIP_X  # tilt @ diag(1, -1, -1)
    T[:3, 3] = [0.0, 0.0, object_depth + rng.uniform(*gap)]
    return T


_FLIP_X = np.array([1.0, -1.0, -1.0])
"""Half a turn about x, diag(1, -1, -1), as the column factors it applies to a matrix it follows."""


def distractor_model(rng: np.random.Generator) -> ObjectModel:
    """A random box, cylinder or ball of 2-8 cm with a random plain colour."""
    kind = int(rng.integers(0, 3))
    s = rng.uniform(0.02, 0.08)
    if kind == 0:
        extents = rng.uniform(0.3, 1.0, 3) * s
        mesh = trimesh.creation.box(extents=extents)
        radius = float(np.linalg.norm(extents)) / 2
    elif kind == 1:
        r = s * rng.uniform(0.15, 0.5)
        mesh = trimesh.creation.cylinder(radius=r, height=s, sections=24)
        radius = float(np.hypot(r, s / 2))
    else:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=s / 2)
        radius = s / 2
    model = _solid(f"distractor{kind}", mesh, rng.uniform(0.05, 1.0, 3))
    # each distractor is new, so its minimum enclosing sphere (centred, known in closed form) is set
    # here rather than searched for: that search cost more than rendering it
    model.__dict__["_bsphere"] = (np.zeros(3), radius * (1 + 1e-9))
    return model


def distractor_pool(rng: np.random.Generator, n: int) -> list[ObjectModel]:
    """``n`` random distractors (distractor_model), drawn once per data set and reused across pairs, so that
    each has its ray-casting structure built once per process rather than once per pair."""
    return [distractor_model(rng) for _ in range(n)]


def distractor_pose(centre_cam: np.ndarray, radius: float, rng: np.random.Generator) -> np.ndarray:
    """A random pose near an object (centre, radius in metres), beside, behind, or now and then in front."""
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    direction = rng.standard_normal(3)
    direction[2] = abs(direction[2]) * (1 if rng.random() < 0.8 else -0.5)
    direction /= norm3(direction)
    T[:3, 3] = centre_cam + direction * radius * rng.uniform(1.8, 4.0)
    return T
