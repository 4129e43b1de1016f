"""The render mesh a model folder carries: an ObjectModel written as binary PLY, read back bit for bit.

    write_render_mesh(model, folder)        -> [render_mesh.ply, render_mesh_tex0.png, ...]
    model = read_render_mesh(folder / "render_mesh.ply")

The file is in metres and in the source mesh's own model frame (nothing recentred, reoriented or rescaled:
the units were fixed once, when the source was loaded). Vertex positions are stored as doubles, colours and
texture coordinates as the float32 values the renderer uses, so a model read back renders exactly as the one
written. What each face carries:

- ``red green blue`` (float, [0, 1]): its plain or base colour;
- ``texcoord`` (a list of 6 floats: u, v per corner, OpenGL convention, v up) and ``texnumber`` (an index into
  the ``comment TextureFile`` lines, -1 for none), when the model is textured, as MeshLab writes them;

and each vertex ``red green blue`` (float) when the model has vertex colours. Textures are PNG files beside the
PLY, named ``<stem>_tex<k>.png``. The model's name and ``info`` travel as JSON in the ``obj_info`` line. MeshLab,
trimesh and Open3D open the file (geometry and colours; the float colours are PLY-legal but less usual than
uchar ones).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from qgait.errors import InputError
from qgait.io import atomic_write_bytes
from synth_data.objects.model import ObjectModel

RENDER_MESH_NAME = "render_mesh.ply"
MAGIC = "comment qgait render mesh"


def _dtypes(has_vcol: bool, has_tex: bool) -> tuple[np.dtype, np.dtype]:
    """Structured (vertex, face) record types of the binary body."""
    vertex = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if has_vcol:
        vertex += [("red", "<f4"), ("green", "<f4"), ("blue", "<f4")]
    face = [("n", "u1"), ("vertex_indices", "<i4", (3,)), ("red", "<f4"), ("green", "<f4"), ("blue", "<f4")]
    if has_tex:
        face += [("nt", "u1"), ("texcoord", "<f4", (6,)), ("texnumber", "<i4")]
    return np.dtype(vertex), np.dtype(face)


def _header(model: ObjectModel, texture_files: list[str]) -> str:
    """The PLY header of a model."""
    has_vcol, has_tex = model.vertex_colours is not None, model.face_texture is not None
    lines = ["ply", "format binary_little_endian 1.0",
             f"{MAGIC}: metres, the source mesh's model frame; synth_data.objects.render_mesh reads it",
             *(f"comment TextureFile {name}" for name in texture_files),
             "obj_info " + json.dumps({"name": model.name, "info": model.info}, sort_keys=True),
             f"element vertex {len(model.vertices)}", "property double x", "property double y", "property double z"]
    if has_vcol:
        lines += ["property float red", "property float green", "property float blue"]
    lines += [f"element face {len(model.faces)}", "property list uchar int vertex_indices",
              "property float red", "property float green", "property float blue"]
    if has_tex:
        lines += ["property list uchar float texcoord", "property int texnumber"]
    return "\n".join(lines + ["end_header"]) + "\n"


def _encode_png(image: np.ndarray) -> bytes:
    """An RGB uint8 image as PNG bytes."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise ValueError("cannot encode the texture as PNG")
    return buf.tobytes()


def write_render_mesh(model: ObjectModel, folder: str | Path, name: str = RENDER_MESH_NAME) -> list[Path]:
    """Write ``model`` as ``folder/name`` (binary PLY) plus its textures (PNG); returns the paths written."""
    folder = Path(folder)
    stem = Path(name).stem
    texture_files = [f"{stem}_tex{k}.png" for k in range(len(model.textures))]
    has_vcol, has_tex = model.vertex_colours is not None, model.face_texture is not None
    vdt, fdt = _dtypes(has_vcol, has_tex)
    v = np.zeros(len(model.vertices), vdt)
    for k, axis in enumerate("xyz"):
        v[axis] = model.vertices[:, k]
    if has_vcol:
        for k, c in enumerate(("red", "green", "blue")):
            v[c] = model.vertex_colours[:, k]
    f = np.zeros(len(model.faces), fdt)
    f["n"] = 3
    f["vertex_indices"] = model.faces
    for k, c in enumerate(("red", "green", "blue")):
        f[c] = model.face_colour[:, k]
    if has_tex:
        f["nt"] = 6
        uv = model.face_uv if model.face_uv is not None else np.zeros((len(model.faces), 3, 2), np.float32)
        f["texcoord"] = uv.reshape(-1, 6)
        f["texnumber"] = model.face_texture
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for texture_file, image in zip(texture_files, model.textures, strict=True):
        written.append(atomic_write_bytes(folder / texture_file, _encode_png(image)))
    body = _header(model, texture_files).encode("ascii") + v.tobytes() + f.tobytes()
    written.append(atomic_write_bytes(folder / name, body))
    return written


def _parse_header(path: Path, data: bytes) -> tuple[dict, int]:
    """Header fields of a render mesh and the body's offset (InputError when it is not one)."""
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise InputError(f"{path}: not a PLY file; restore the model folder or retrain the model")
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    if not any(line.startswith(MAGIC) for line in lines) or "format binary_little_endian 1.0" not in lines:
        raise InputError(f"{path}: not a qgait render mesh (written by synth_data.objects.render_mesh)")
    head: dict = {"textures": [], "counts": {}, "props": {"vertex": [], "face": []}, "obj_info": {}}
    element = None
    for line in lines:
        words = line.split()
        if line.startswith("comment TextureFile "):
            head["textures"].append(line.split(" ", 2)[2])
        elif line.startswith("obj_info "):
            head["obj_info"] = json.loads(line.split(" ", 1)[1])
        elif words[:1] == ["element"]:
            element = words[1]
            head["counts"][element] = int(words[2])
        elif words[:1] == ["property"]:
            head["props"][element].append(words[-1])
    return head, end + len(b"end_header\n")


def read_render_mesh(path: str | Path) -> ObjectModel:
    """The ObjectModel of a render mesh written by :func:`write_render_mesh` (InputError when unreadable)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: render mesh not found; restore the model folder or retrain the model")
    data = path.read_bytes()
    head, offset = _parse_header(path, data)
    has_vcol = "red" in head["props"]["vertex"]
    has_tex = "texcoord" in head["props"]["face"]
    vdt, fdt = _dtypes(has_vcol, has_tex)
    nv, nf = head["counts"].get("vertex", 0), head["counts"].get("face", 0)
    if len(data) != offset + nv * vdt.itemsize + nf * fdt.itemsize:
        raise InputError(f"{path}: truncated or altered ({len(data)} bytes, expected "
                         f"{offset + nv * vdt.itemsize + nf * fdt.itemsize}); restore the model folder")
    v = np.frombuffer(data, vdt, nv, offset)
    f = np.frombuffer(data, fdt, nf, offset + nv * vdt.itemsize)
    textures = []
    for name in head["textures"]:
        import cv2

        img = cv2.imread(str(path.parent / name), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"{path.parent / name}: texture of {path.name} missing or unreadable; "
                             "restore the model folder")
        textures.append(np.ascontiguousarray(img[..., ::-1]))
    info = head["obj_info"]
    return ObjectModel(
        name=info.get("name", path.stem),
        vertices=np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64),
        faces=np.ascontiguousarray(f["vertex_indices"], dtype=np.int32),
        face_colour=np.stack([f["red"], f["green"], f["blue"]], axis=1).astype(np.float32),
        vertex_colours=np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.float32) if has_vcol else None,
        face_uv=np.ascontiguousarray(f["texcoord"].reshape(-1, 3, 2), dtype=np.float32) if has_tex else None,
        face_texture=f["texnumber"].astype(np.int16) if has_tex else None,
        textures=textures,
        source=str(path),
        info=info.get("info", {}),
    )
