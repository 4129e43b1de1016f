"""Loading object models: OBJ/PLY/STL/glTF meshes with their colour, units fixed, or a builtin object by name.

The model itself (synth_data.objects.model.ObjectModel) is imported here too, so either module names it.

A model is kept in the user's own model frame (never recentred or reoriented) in metres. Units are
fixed here, once, at the boundary: ``--units m|cm|mm``, ``--scale`` (a factor) or ``--size`` (target
largest extent in metres; not together with ``--units`` or ``--scale``). A mesh whose largest extent falls
outside 1 cm - 50 cm with none of those given is refused with a message that prints the extent and suggests a
flag; whatever the flags, an object whose largest extent after them falls outside
``qgait.validate.OBJECT_EXTENT_M`` (2 mm - 1 m) is refused too (a mesh in millimetres read as metres).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from qgait import validate
from qgait.errors import InputError
from synth_data.objects import procedural
from synth_data.objects.cao import read_cao
from synth_data.objects.model import ObjectModel

UNIT_FACTORS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
"""Metres per unit for the accepted ``--units`` values."""

PLAUSIBLE_EXTENT_M = (0.01, 0.5)
"""Largest extent (metres) accepted without an explicit units/scale/size flag."""

MESH_SUFFIXES = {".obj", ".ply", ".stl", ".gltf", ".glb", ".off", ".cao"}

DEFAULT_COLOUR = (0.7, 0.7, 0.7)
"""Plain colour (linear RGB in [0, 1]) of a mesh that carries none."""


file_sha256 = validate.sha256_file
"""SHA-256 hex digest of a file's bytes (qgait.validate's)."""


def _colour_arrays(geom: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """Plain face colour, vertex colours, per-corner UVs and the texture image of one trimesh part."""
    m = len(geom.faces)
    face_colour = np.tile(np.asarray(DEFAULT_COLOUR, dtype=np.float32), (m, 1))
    vertex_colours = uv = image = None
    visual = geom.visual
    if isinstance(visual, trimesh.visual.TextureVisuals):
        material = visual.material
        factor = getattr(material, "baseColorFactor", None)
        if factor is None:
            factor = getattr(material, "diffuse", None)
        if factor is not None:
            face_colour[:] = np.asarray(factor, dtype=np.float32)[:3] / 255.0
        tex = getattr(material, "baseColorTexture", None)
        if tex is None:
            tex = getattr(material, "image", None)
        if tex is not None and visual.uv is not None and len(visual.uv) == len(geom.vertices):
            image = np.asarray(tex.convert("RGB"), dtype=np.uint8)
            uv = np.asarray(visual.uv, dtype=np.float32)[geom.faces]
    elif isinstance(visual, trimesh.visual.ColorVisuals):
        if visual.kind == "vertex":
            vertex_colours = np.asarray(visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0
        elif visual.kind == "face":
            face_colour = np.asarray(visual.face_colors, dtype=np.float32)[:, :3] / 255.0
    return face_colour, vertex_colours, uv, image


def _merge_parts(parts: list[trimesh.Trimesh], name: str) -> ObjectModel:
    """One ObjectModel from several coloured trimesh parts (a glTF scene's nodes, already transformed)."""
    verts, faces, face_col, vcols, face_uv, face_tex, textures = [], [], [], [], [], [], []
    offset = 0
    any_vcol = any(
        isinstance(p.visual, trimesh.visual.ColorVisuals) and p.visual.kind == "vertex" for p in parts
    )
    for part in parts:
        fc, vc, uv, image = _colour_arrays(part)
        n, m = len(part.vertices), len(part.faces)
        verts.append(np.asarray(part.vertices, dtype=np.float64))
        faces.append(np.asarray(part.faces, dtype=np.int64) + offset)
        face_col.append(fc)
        if any_vcol:
            vcols.append(vc if vc is not None else np.tile(fc[:1], (n, 1)))
        if image is not None:
            face_uv.append(uv)
            face_tex.append(np.full(m, len(textures), dtype=np.int16))
            textures.append(image)
        else:
            face_uv.append(np.zeros((m, 3, 2), dtype=np.float32))
            face_tex.append(np.full(m, -1, dtype=np.int16))
        offset += n
    has_tex = bool(textures)
    return ObjectModel(
        name=name,
        vertices=np.concatenate(verts),
        faces=np.concatenate(faces).astype(np.int32),
        face_colour=np.concatenate(face_col).astype(np.float32),
        vertex_colours=np.concatenate(vcols).astype(np.float32) if any_vcol else None,
        face_uv=np.concatenate(face_uv) if has_tex else None,
        face_texture=np.concatenate(face_tex) if has_tex else None,
        textures=textures,
    )


def _read_parts(path: Path) -> list[trimesh.Trimesh]:
    """The triangle parts of a mesh file, with scene-graph transforms applied (raises InputError)."""
    try:
        loaded = trimesh.load(str(path), process=False, force=None)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise InputError(f"{path}: cannot read this mesh file ({type(exc).__name__}: {exc}); "
                         "check that it is a valid OBJ, PLY, STL or glTF/GLB file") from None
    if isinstance(loaded, trimesh.Scene):
        parts = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
    elif isinstance(loaded, trimesh.Trimesh):
        parts = [loaded]
    else:
        parts = []
    parts = [p for p in parts if len(p.faces) > 0]
    if not parts:
        raise InputError(f"{path}: the file holds no triangle faces (a point cloud or an empty mesh?); "
                         "give a mesh with faces")
    return parts


def _read_cao_parts(path: Path) -> list[trimesh.Trimesh]:
    """The one plain-coloured part of a ViSP .cao model; a closed model is turned to face outwards."""
    vertices, faces = read_cao(path)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if mesh.is_watertight and mesh.volume < 0:
        mesh = trimesh.Trimesh(vertices, faces[:, ::-1].copy(), process=False)
    return [mesh]


def resolve_scale(extent: float, units: str | None, scale: float | None, size: float | None,
                  source: str) -> tuple[float, str]:
    """Metres per source unit and the units label, from the flags and the raw largest extent.

    ``size`` (metres, the target largest extent) alone; else ``units`` times ``scale``; else ``scale``
    alone; else the mesh must already be in metres and 1 cm - 50 cm large. ``size`` with ``units`` or
    ``scale`` is refused (they would disagree), and so is a result outside ``validate.OBJECT_EXTENT_M``.
    """
    if units is not None and units not in UNIT_FACTORS:
        raise InputError(f"--units {units!r} is not one of m, cm, mm")
    if scale is not None and not (np.isfinite(scale) and scale > 0):
        raise InputError(f"--scale {scale} must be a positive number")
    flags = {"--units": units, "--scale": scale, "--size": size}
    if size is not None:
        if not (np.isfinite(size) and size > 0):
            raise InputError(f"--size {size} must be a positive length in metres")
        if units is not None or scale is not None:
            other = f"--units {units}" if units is not None else f"--scale {scale:g}"
            raise InputError(f"{source}: {other} and --size {size:g} both set the object's size; give only one "
                             "(--size METRES alone scales the largest extent to that length)")
        validate.object_extent(size, source, flags)
        return size / extent, "size"
    factor = UNIT_FACTORS[units] if units else 1.0
    if scale is not None:
        factor *= scale
    if units is None and scale is None:
        lo, hi = PLAUSIBLE_EXTENT_M
        if not lo <= extent <= hi:
            units_hint = ("--units mm, " if 10 <= extent <= 500 else
                          "--units cm, " if 1 <= extent <= 50 else "")
            raise InputError(
                f"{source}: the largest extent is {extent:.4g} in the file's units, outside "
                f"{lo * 100:.0f} cm - {hi * 100:.0f} cm if read as metres; say what the units are or how "
                f"large it is, e.g. {units_hint}--size 0.1 (largest extent in metres) "
                f"or --scale {0.1 / extent:.3g}")
        return 1.0, "m"
    validate.object_extent(extent * factor, source, flags)
    return factor, (units or "m") if scale is None else f"{units or 'm'}*{scale:g}"


def load_mesh(path: str | Path, units: str | None = None, scale: float | None = None,
              size: float | None = None, symmetric: bool = False) -> ObjectModel:
    """Load a mesh file (OBJ, PLY, STL, OFF, glTF/GLB, ViSP .cao; multi-part scenes merged) into metres.

    Raises InputError for a missing or unreadable file, no faces, NaN vertices, a degenerate size, an
    implausible size with no units/scale/size flag, or one outside 2 mm - 1 m after the flags.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: mesh file not found; give the path of an OBJ, PLY, STL or glTF file "
                         "or a builtin object name (cube, sphere)")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not a mesh file")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{path}: unsupported mesh format {path.suffix!r}; use one of "
                         f"{', '.join(sorted(MESH_SUFFIXES))}")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: the file is empty; give a mesh with faces")
    parts = _read_cao_parts(path) if path.suffix.lower() == ".cao" else _read_parts(path)
    model = _merge_parts(parts, name=path.stem)
    if not np.all(np.isfinite(model.vertices)):
        bad = int((~np.isfinite(model.vertices)).any(axis=1).sum())
        raise InputError(f"{path}: {bad} vertices have NaN or infinite coordinates; repair the mesh")
    extent = float(model.extents.max())
    if not extent > 1e-12:
        raise InputError(f"{path}: the mesh has zero size (all vertices coincide); repair the mesh")
    factor, label = resolve_scale(extent, units, scale, size, str(path))
    model.vertices = model.vertices * factor
    model.scale, model.units = factor, label
    model.source, model.sha256, model.symmetric = str(path), file_sha256(path), symmetric
    return model


def load_model(spec: str | Path, units: str | None = None, scale: float | None = None,
               size: float | None = None, symmetric: bool = False) -> ObjectModel:
    """A builtin object by name (``cube``, ``sphere``) or a mesh file by path, in metres."""
    if str(spec) in procedural.BUILTINS:
        model = procedural.BUILTINS[str(spec)]()
        if size is not None or scale is not None:
            factor, _ = resolve_scale(float(model.extents.max()), None, scale, size, str(spec))
            model.vertices = model.vertices * factor
            model.scale = factor
        return model
    return load_mesh(spec, units=units, scale=scale, size=size, symmetric=symmetric)
