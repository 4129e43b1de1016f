"""Training-pair data sets on disk: shards of pairs plus a metadata JSON, resumable and deterministic.

Shard k holds pairs drawn from ``numpy.random.default_rng([seed, k])``, so the same seed gives the same
bytes whatever the number of workers, and an interrupted run resumes by making only the missing shards.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qgait.errors import InputError
from qgait.io import json_round_trip, write_json
from qgait.progress import progress as progress_bar
from synth_data.objects.model import ObjectModel
from synth_data.training.pairs import DRAWS, PairConfig, PairMaker, stack_pairs, unstack_depth
from synth_data.training.shards import DEFLATE, read_npz, write_npz

FORMAT = "qgait-pairs/1"

PAIR_SHARD_STORED = frozenset({"obs_rgb"})
"""Pair arrays written uncompressed: the noisy observed colour crop deflates by only about 15 %, not worth its time;
the noisy depth deflates about 2.4x and is compressed."""
PAIR_SHARD_LEVEL = 1
"""Deflate level of the other pair arrays (shards.write_npz): the fastest."""


@dataclass(frozen=True)
class DatasetSpec:
    """A pair data set: which object, how many pairs, how they are drawn and stored."""

    n_pairs: int
    seed: int = 0
    shard_size: int = 2000
    cfg: PairConfig = PairConfig()

    def shard_sizes(self) -> list[int]:
        """Number of pairs in each shard."""
        full, rest = divmod(self.n_pairs, self.shard_size)
        return [self.shard_size] * full + ([rest] if rest else [])


def metadata(model: ObjectModel, spec: DatasetSpec) -> dict:
    """The metadata JSON of a data set (what a reader needs to trust and use the shards)."""
    return {
        "format": FORMAT,
        "object": {"name": model.name, "source": model.source, "sha256": model.sha256, "units": model.units,
                   "scale": model.scale, "diameter_m": model.diameter, "symmetric": model.symmetric},
        "n_pairs": spec.n_pairs, "seed": spec.seed, "shard_size": spec.shard_size,
        "shards": [f"shard_{k:05d}.npz" for k in range(len(spec.shard_sizes()))],
        "pair_config": spec.cfg.to_dict(), "draws": DRAWS,
        "shard_storage": {"deflate": DEFLATE.split()[0], "level": PAIR_SHARD_LEVEL,
                          "stored": sorted(PAIR_SHARD_STORED)},
        "depth_storage": "uint16, units of 0.1 mm, 0 = no return",
        "labels": "d_t = t_B - t_A (m), d_rot = rotvec(R_B R_A^T) (rad), camera frame",
    }


_WORKER: dict = {}


def _init_worker(model: ObjectModel, cfg: PairConfig, seed: int, pool: bool = False) -> None:
    """Per-process state: the pair maker (its render caches live in the process). In a pool's worker process
    (``pool``) OpenCV runs on one thread: the workers already keep every core busy."""
    if pool:
        import cv2

        cv2.setNumThreads(1)
    _WORKER["maker"] = PairMaker(model, cfg, seed)


def _make_shard(job: tuple[int, int, int, str]) -> int:
    """Draw and write one shard (index, size, seed, path); returns its number of pairs."""
    index, size, seed, path = job
    rng = np.random.default_rng([seed, index])
    maker: PairMaker = _WORKER["maker"]
    write_npz(path, stack_pairs([maker.make(rng) for _ in range(size)]), level=PAIR_SHARD_LEVEL,
              stored=PAIR_SHARD_STORED)
    return size


def generate(model: ObjectModel, out: str | Path, spec: DatasetSpec, workers: int = 2,
             progress: bool = True) -> dict:
    """Make (or complete) the data set in ``out``; returns its metadata. Existing shards are kept."""
    out = Path(out)
    meta = metadata(model, spec)
    meta_path = out / "metadata.json"
    if meta_path.exists():
        import json

        try:
            old = json.loads(meta_path.read_text())
        except ValueError:
            raise InputError(f"{meta_path}: not valid JSON; remove the folder or pick another --out") from None
        if old != json_round_trip(meta):  # compare as JSON: tuples in the config read back as lists
            raise InputError(f"{out}: holds pairs made with other settings (object, seed, size, config or the "
                             "version of the pair draws differ); use a new --out folder or delete this one")
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(".*.tmp*"):  # temporary files of qgait.io.atomic_write
        stale.unlink()
    write_json(meta_path, meta)
    jobs = [(k, n, spec.seed, str(out / name)) for k, (n, name) in enumerate(zip(spec.shard_sizes(), meta["shards"],
                                                                                strict=True))
            if not (out / name).exists()]
    done = spec.n_pairs - sum(j[1] for j in jobs)
    bar = progress_bar(total=spec.n_pairs, initial=done, unit="pair", desc=f"pairs {model.name}",
                       every=spec.shard_size, enabled=progress)  # a terminal's bar, else a line per shard
    if workers <= 1 or len(jobs) <= 1:
        _init_worker(model, spec.cfg, spec.seed)
        for job in jobs:
            bar.update(_make_shard(job))
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_worker, initargs=(model, spec.cfg, spec.seed, True)) as pool:
            for n in pool.imap_unordered(_make_shard, jobs):
                bar.update(n)
    bar.close()
    return meta


def iter_pairs(folder: str | Path) -> Iterator[dict[str, np.ndarray]]:
    """Yield each shard of a data set as arrays, depth converted back to float32 metres."""
    import json

    folder = Path(folder)
    meta_path = folder / "metadata.json"
    if not meta_path.exists():
        raise InputError(f"{folder}: no metadata.json; make pairs with synth_data/render.py --pairs N --out DIR")
    meta = json.loads(meta_path.read_text())
    for name in meta["shards"]:
        path = folder / name
        if not path.exists():
            raise InputError(f"{path}: shard missing; run the same render command again to finish the data set")
        arrays = read_npz(path)
        for k in ("obs_depth", "ren_depth"):
            arrays[k] = unstack_depth(arrays[k])
        yield arrays
