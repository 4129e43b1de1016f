"""Real RGB-D samples without ground truth: reading them, aligning their depth to colour, and fitting a reference pose.

The ViSP cube (../shared/real_rgbd/visp_cube, its README): 640 x 480 colour JPEGs (intrinsics in cube.xml), depth
in the depth camera (cube_depth.xml; 8-byte header, uint16 millimetres) and ``depth_M_color.txt``, the colour
camera's pose in the depth camera. ``aligned_depth`` moves every depth point into the colour camera and splats it
over the colour pixels its depth pixel covers (nearest surface kept), so a ``Frame`` holds depth aligned to colour
as the tracker expects. ``fit_pose`` finds the object by global registration (tracking.runtime.registration) and
refines it by ICP on all the depth points near the model; ``depth_residual`` is the median |observed - rendered|
depth over the object's pixels at that pose. Errors between poses are taken up to the object's symmetries
(``symmetric_error``: for a cube, its 24 rotations about its centre). Metres, radians unless named.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from qgait.errors import InputError
from synth_data.objects.model import ObjectModel
from synth_data.renderer.raycast import render
from synth_data.sensor.intrinsics import Intrinsics
from tracking.runtime.frame import Frame
from tracking.runtime.icp import ICPConfig, backproject, facing_points, refine
from tracking.runtime.registration import RegistrationConfig, Workspace, octahedral_rotations, register

VISP_CUBE = Path(__file__).resolve().parents[1].parent / "shared" / "real_rgbd" / "visp_cube"


def read_visp_camera(path: Path, width: int = 640, height: int = 480) -> Intrinsics:
    """The ``<camera>`` block (px, py, u0, v0) of a ViSP XML file as Intrinsics."""
    text = path.read_text()
    values = {}
    for key in ("px", "py", "u0", "v0"):
        found = re.search(rf"<camera>.*?<{key}>\s*([-0-9.eE+]+)\s*</{key}>", text, re.S)
        if found is None:
            raise InputError(f"{path}: no <camera><{key}> entry; is this a ViSP camera file?")
        values[key] = float(found.group(1))
    return Intrinsics(values["px"], values["py"], values["u0"], values["v0"], width, height)


def read_visp_depth(path: Path) -> np.ndarray:
    """A ViSP depth .bin (height, width uint32 header, then uint16 mm) as float32 metres, 0 = no return."""
    data = path.read_bytes()
    if len(data) < 8:
        raise InputError(f"{path}: too short for a depth image")
    h, w = (int(x) for x in np.frombuffer(data[:8], "<u4"))
    if len(data) != 8 + 2 * h * w:
        raise InputError(f"{path}: {len(data)} bytes, not the 8 + 2 x {h} x {w} its header says")
    return np.frombuffer(data[8:], "<u2").reshape(h, w).astype(np.float32) * 1e-3


def aligned_depth(depth: np.ndarray, depth_cam: Intrinsics, colour_cam: Intrinsics,
                  T_depth_colour: np.ndarray) -> np.ndarray:
    """Depth (metres) of the depth camera re-projected into the colour camera: each valid depth pixel becomes a
    point, moved into the colour frame and splatted over the colour pixels its footprint covers (nearest kept)."""
    pts = backproject(depth, depth_cam)
    T = np.linalg.inv(T_depth_colour)  # depth frame -> colour frame
    p = pts @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    u = colour_cam.fx * p[:, 0] / z + colour_cam.cx
    v = colour_cam.fy * p[:, 1] / z + colour_cam.cy
    half = 0.5 * colour_cam.fx / depth_cam.fx  # a depth pixel's half width in colour pixels
    out = np.full((colour_cam.height, colour_cam.width), np.inf, np.float32)
    # the colour pixels whose centres lie in [u - half, u + half) (a thousandth of a pixel of slack for rounding)
    lo_u, hi_u = np.ceil(u - half - 1e-3).astype(int), np.ceil(u + half + 1e-3).astype(int)
    lo_v, hi_v = np.ceil(v - half - 1e-3).astype(int), np.ceil(v + half + 1e-3).astype(int)
    span = int(np.ceil(2 * half)) + 1
    for du in range(span):
        for dv in range(span):
            uu, vv = lo_u + du, lo_v + dv
            ok = (uu < hi_u) & (vv < hi_v) & (uu >= 0) & (vv >= 0) & (uu < colour_cam.width) & \
                (vv < colour_cam.height)
            np.minimum.at(out, (vv[ok], uu[ok]), z[ok].astype(np.float32))
    out[~np.isfinite(out)] = 0.0
    return out


@dataclass
class RealSample:
    """A real sequence: frames with depth aligned to colour, and the object it shows."""

    name: str
    frames: list[Frame]
    intrinsics: Intrinsics
    depth_intrinsics: Intrinsics
    mesh: Path


def load_visp_cube(folder: Path = VISP_CUBE) -> RealSample:
    """The ten ViSP cube frames (colour intrinsics of cube.xml, depth aligned to them; 30 fps times assumed)."""
    if not folder.is_dir():
        raise InputError(f"{folder}: the ViSP cube sample is not there; it ships in ../shared/real_rgbd/visp_cube")
    colour_cam = read_visp_camera(folder / "cube.xml")
    depth_cam = read_visp_camera(folder / "cube_depth.xml")
    T_depth_colour = np.loadtxt(folder / "depth_M_color.txt").reshape(4, 4)
    frames = []
    for k, path in enumerate(sorted(folder.glob("color_image_*.jpg"))):
        bgr = cv2.imread(str(path))
        if bgr is None:
            raise InputError(f"{path}: cannot read the image")
        depth = read_visp_depth(folder / path.name.replace("color_image_", "depth_image_").replace(".jpg", ".bin"))
        frames.append(Frame(k, k / 30.0, np.ascontiguousarray(bgr[:, :, ::-1]),
                            aligned_depth(depth, depth_cam, colour_cam, T_depth_colour), colour_cam))
    return RealSample("visp_cube", frames, colour_cam, depth_cam, folder / "cube.cao")


# ---------------------------------------------------------------------------------------------- poses

def symmetries(model: ObjectModel) -> list[np.ndarray]:
    """Model-frame transforms (4x4) that leave the object's shape unchanged: a box with three equal extents has
    the cube's 24 rotations about its centre; anything else only the identity."""
    ext = model.extents
    if np.ptp(ext) > 1e-6 * ext.max():
        return [np.eye(4)]
    c = 0.5 * (model.vertices.min(axis=0) + model.vertices.max(axis=0))
    out = []
    for R in octahedral_rotations():
        S = np.eye(4)
        S[:3, :3] = R
        S[:3, 3] = c - R @ c
        out.append(S)
    return out


def symmetric_error(T_est: np.ndarray, T_ref: np.ndarray, centre: np.ndarray,
                    syms: list[np.ndarray]) -> tuple[float, float]:
    """(translation error of the object's centre in metres, smallest rotation error in degrees over ``syms``)."""
    c_est = T_est[:3, :3] @ centre + T_est[:3, 3]
    c_ref = T_ref[:3, :3] @ centre + T_ref[:3, 3]
    angles = [Rotation.from_matrix(T_est[:3, :3].T @ (T_ref @ S)[:3, :3]).magnitude() for S in syms]
    return float(np.linalg.norm(c_est - c_ref)), float(np.degrees(min(angles)))


def closest_symmetric(T: np.ndarray, T_ref: np.ndarray, syms: list[np.ndarray]) -> np.ndarray:
    """Of T's symmetric variants (T @ S), the one whose rotation is nearest T_ref's."""
    angles = [Rotation.from_matrix(T_ref[:3, :3].T @ (T @ S)[:3, :3]).magnitude() for S in syms]
    return T @ syms[int(np.argmin(angles))]


def depth_residual(model: ObjectModel, T: np.ndarray, frame: Frame) -> float:
    """Median |observed - rendered| depth (metres) over the pixels where the object is rendered at T and the
    frame has depth within 2 cm (the rest is occlusion or background)."""
    ren = render(model, T, frame.intrinsics, nthreads=1)
    obj = (ren.mask == 1) & (frame.depth > 0)
    diff = np.abs(frame.depth[obj] - ren.depth[obj])
    diff = diff[diff < 0.02]
    return float(np.median(diff)) if len(diff) else float("nan")


def object_on_table(model: ObjectModel, frame: Frame, seed: int = 0) -> Workspace:
    """A box around the object standing on the frame's dominant plane (a table): the depth pixels 5 mm - 1.5
    object sizes above the plane, split into connected image regions; of those whose 3D spread (2-98 percentile
    diagonal) is within a factor of two of the object's diameter, the one with the most pixels (InputError when
    there is none)."""
    pts = backproject(frame.depth, frame.intrinsics)
    v, u = np.nonzero(frame.depth > 0)
    rng = np.random.default_rng(seed)
    sub = rng.choice(len(pts), min(len(pts), 20_000), replace=False)
    normal, best = None, -1
    for _ in range(300):
        a, b, c = pts[sub[rng.choice(len(sub), 3, replace=False)]]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        count = int(np.sum(np.abs((pts[sub] - a) @ n) < 0.004))
        if count > best:
            normal, origin, best = n, a, count
    if normal @ origin > 0:  # the normal points from the table toward the camera
        normal = -normal
    height = (pts - origin) @ normal
    above = (height > 0.005) & (height < 1.5 * model.diameter)
    mask = np.zeros(frame.depth.shape, np.uint8)
    mask[v[above], u[above]] = 1
    n_labels, labels = cv2.connectedComponents(mask)
    label_of = labels[v, u]
    best_region = None
    for k in range(1, n_labels):
        region = pts[above & (label_of == k)]
        if len(region) < 50:
            continue
        spread = float(np.linalg.norm(np.percentile(region, 98, axis=0) - np.percentile(region, 2, axis=0)))
        if abs(np.log(spread / model.diameter)) < np.log(2.0) and (best_region is None or
                                                                   len(region) > len(best_region)):
            best_region = region
    if best_region is None:
        raise InputError("no region above the table has the object's size; the object was not found")
    return Workspace(centre=tuple(np.median(best_region, axis=0)), half_extents=(model.diameter,) * 3)


def fit_pose(model: ObjectModel, frame: Frame, seed: int = 0, T_start: np.ndarray | None = None) -> np.ndarray:
    """The object's pose in a real frame: global registration in a box around the object on the table
    (``object_on_table``; skipped when ``T_start`` is given), then point-to-plane ICP on the depth points within
    0.75 object diameters of it, three times with tighter correspondences (6, 3, 1.5 mm)."""
    points, normals = model.surface_samples(4000, seed=0)
    if T_start is None:
        ws = object_on_table(model, frame, seed)
        found = register(frame.depth, frame.intrinsics, points, normals, ws,
                         RegistrationConfig(voxel_m=0.003), np.random.default_rng(seed))
        T = found.T_cam_obj
    else:
        T = np.asarray(T_start, float)
    scene = backproject(frame.depth, frame.intrinsics)
    rng = np.random.default_rng(seed)
    for corr in (0.006, 0.003, 0.0015):
        centre = T[:3, :3] @ model.bounding_sphere[0] + T[:3, 3]
        near = scene[np.linalg.norm(scene - centre, axis=1) < model.diameter * 0.75]
        pts, nrm = facing_points(points, normals, T)
        T = refine(near, pts, nrm, T, ICPConfig(max_correspondence_m=corr, iterations=50, max_points=4000,
                                                 single_thread=True, kernel_scale_m=corr / 2), rng).T_cam_obj
    return T
