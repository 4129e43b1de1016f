"""The range of real RGB-D cameras training pairs are drawn over: colour intrinsics, distances, depth profiles.

Read from synth_data/sensor/camera_range.toml (every number there says where it comes from): colour focal length
fx log-uniform over ``fx_px`` (at 640 px width; a resolution of another width scales it), a small fy/fx and
principal-point jitter, one of the listed resolutions; the object's distance; and the depth profiles (D415, D435,
Azure Kinect, YCB-Video-like), each a set of synth_data.sensor.d415.D415Model parameters, drawn by weight among
those whose minimum range lies nearer than the object.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qgait.config import build_dataclass, read_toml
from qgait.errors import InputError
from synth_data.sensor.d415 import D415Model
from synth_data.sensor.intrinsics import Intrinsics

RANGE_FILE = Path(__file__).resolve().with_name("camera_range.toml")


@dataclass(frozen=True)
class CameraRange:
    """What a camera-range pair draws from. Pixels at 640 px width, metres."""

    fx_px: tuple[float, float]
    aspect_jitter: float
    principal_jitter_px: float
    resolutions: tuple[tuple[int, int], ...]
    distance_m: tuple[float, float]
    profiles: tuple[tuple[str, float, D415Model], ...]  # (name, weight, sensor model)

    def to_dict(self) -> dict:
        """JSON-able form (recorded in pair metadata and model cards)."""
        return {"fx_px": list(self.fx_px), "aspect_jitter": self.aspect_jitter,
                "principal_jitter_px": self.principal_jitter_px, "resolutions": [list(r) for r in self.resolutions],
                "distance_m": list(self.distance_m),
                "profiles": {name: {"weight": w, **model.to_dict()} for name, w, model in self.profiles}}

    def sample_intrinsics(self, rng: np.random.Generator) -> Intrinsics:
        """A random colour camera of the range."""
        w, h = self.resolutions[int(rng.integers(len(self.resolutions)))]
        scale = w / 640.0
        fx = float(np.exp(rng.uniform(np.log(self.fx_px[0]), np.log(self.fx_px[1])))) * scale
        fy = fx * (1.0 + rng.uniform(-self.aspect_jitter, self.aspect_jitter))
        jx, jy = rng.uniform(-self.principal_jitter_px, self.principal_jitter_px, 2) * scale
        return Intrinsics(fx, fy, float((w - 1) / 2 + jx), float((h - 1) / 2 + jy), int(w), int(h))

    def sample_profile(self, rng: np.random.Generator, nearest_m: float) -> tuple[str, D415Model]:
        """A depth profile, by weight, among those whose minimum range is nearer than ``nearest_m`` (all of
        them when none is)."""
        usable = [p for p in self.profiles if p[2].min_depth_m < nearest_m] or list(self.profiles)
        weights = np.array([p[1] for p in usable], float)
        name, _, model = usable[int(rng.choice(len(usable), p=weights / weights.sum()))]
        return name, model


def camera_range_from_dict(data: dict, source: str = "<pair config>") -> CameraRange:
    """A CameraRange from its ``to_dict`` form (a data set's metadata or a model card)."""
    profiles = []
    for name, table in data["profiles"].items():
        table = dict(table)
        weight = float(table.pop("weight"))
        table = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}
        profiles.append((name, weight, build_dataclass(D415Model, table, source=source, section=f"profiles.{name}",
                                                       base=D415Model())))
    return CameraRange(fx_px=tuple(data["fx_px"]), aspect_jitter=float(data["aspect_jitter"]),
                       principal_jitter_px=float(data["principal_jitter_px"]),
                       resolutions=tuple(tuple(int(x) for x in r) for r in data["resolutions"]),
                       distance_m=tuple(data["distance_m"]), profiles=tuple(profiles))


def load_camera_range(path: str | Path | None = None) -> CameraRange:
    """The camera range of a parameter file (default synth_data/sensor/camera_range.toml); InputError names a bad
    key or value with the file."""
    path = Path(path) if path is not None else RANGE_FILE
    data = read_toml(path)
    try:
        intr, dist, tables = data["intrinsics"], data["distance"], data["profiles"]
        profiles = {}
        for name, table in tables.items():
            table = dict(table)
            weight = table.pop("weight", 1.0)
            if not weight > 0:
                raise InputError(f"{path}: [profiles.{name}] weight {weight} must be positive")
            base = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}
            model = build_dataclass(D415Model, base, source=path, section=f"profiles.{name}", base=D415Model())
            profiles[name] = {"weight": float(weight), **model.to_dict()}
        rng = camera_range_from_dict({"fx_px": intr["fx_px"], "aspect_jitter": intr["aspect_jitter"],
                                      "principal_jitter_px": intr["principal_jitter_px"],
                                      "resolutions": intr["resolutions"], "distance_m": dist["range_m"],
                                      "profiles": profiles}, str(path))
    except KeyError as exc:
        raise InputError(f"{path}: missing entry {exc.args[0]!r}; see synth_data/sensor/camera_range.toml") from None
    lo, hi = rng.fx_px
    if not 0 < lo <= hi:
        raise InputError(f"{path}: [intrinsics] fx_px {list(rng.fx_px)} must be two positive focal lengths, low first")
    if not 0 < rng.distance_m[0] <= rng.distance_m[1]:
        raise InputError(f"{path}: [distance] range_m {list(rng.distance_m)} must be two positive distances, "
                         "near first")
    if not rng.profiles:
        raise InputError(f"{path}: no [profiles.*] table; give at least one depth profile")
    return rng
