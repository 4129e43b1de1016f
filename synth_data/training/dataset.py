"""Training-pair data sets on disk: shards of pairs plus a metadata JSON, resumable, deterministic, checksummed.

Shard k holds pairs drawn from ``numpy.random.default_rng([seed, k])``, so the same seed gives the same
bytes whatever the number of workers, and an interrupted run resumes by making only the missing shards.
Each finished shard's sha256 is recorded in metadata.json (``shard_sha256``, name -> hex digest, written after
the shard itself). A resumed run keeps a shard only when its bytes match that record (a shard with no record,
from a run stopped between the two writes or a data set older than the record, when it reads back whole with
the right number of pairs); any other is named and rendered again. A reader (``read_shard``) refuses a shard
whose bytes differ from the record, naming it and the command that renders it again.
"""

from __future__ import annotations

import multiprocessing as mp
import sys
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qgait import validate
from qgait.errors import InputError, worker_ignores_interrupt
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
HASHES = "shard_sha256"
"""The metadata key of the shards' sha256 digests (name -> hex), filled in as shards are finished."""
RENDER_AGAIN = "run the same synth_data/render.py --pairs command again: it renders this shard again"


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
        HASHES: {},
    }


def _settings(meta: dict) -> dict:
    """A metadata dict without its shard hashes: what two runs must share for one to resume the other."""
    return {k: v for k, v in meta.items() if k != HASHES}


def shard_problem(path: Path, n_pairs: int | None = None) -> str | None:
    """Why a shard without a recorded hash cannot be used (unreadable, a failed CRC, the wrong number of pairs),
    or None when it reads back whole."""
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
        if bad is not None:
            return f"entry {bad} fails its CRC"
        arrays = read_npz(path)
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError, KeyError) as exc:
        return f"unreadable: {type(exc).__name__}: {exc}"
    sizes = {len(v) for v in arrays.values() if np.ndim(v)}
    if n_pairs is not None and sizes != {n_pairs}:
        return f"holds {sorted(sizes)} pairs, not {n_pairs}"
    return None


_WORKER: dict = {}


def _init_worker(model: ObjectModel, cfg: PairConfig, seed: int, pool: bool = False) -> None:
    """Per-process state: the pair maker (its render caches live in the process). In a pool's worker process
    (``pool``) OpenCV runs on one thread: the workers already keep every core busy."""
    if pool:
        import cv2

        worker_ignores_interrupt()
        cv2.setNumThreads(1)
    _WORKER["maker"] = PairMaker(model, cfg, seed)


def _make_shard(job: tuple[int, int, int, str]) -> tuple[int, str]:
    """Draw and write one shard (index, size, seed, path); returns its number of pairs and its sha256."""
    index, size, seed, path = job
    rng = np.random.default_rng([seed, index])
    maker: PairMaker = _WORKER["maker"]
    write_npz(path, stack_pairs([maker.make(rng) for _ in range(size)]), level=PAIR_SHARD_LEVEL,
              stored=PAIR_SHARD_STORED)
    return size, validate.sha256_file(path)


def generate(model: ObjectModel, out: str | Path, spec: DatasetSpec, workers: int = 2,
             progress: bool = True) -> dict:
    """Make (or complete) the data set in ``out``; returns its metadata. Existing sound shards are kept, corrupt
    ones (see the module docstring) are named on stderr and rendered again."""
    out = validate.output_folder(out)
    meta = metadata(model, spec)
    meta_path = out / "metadata.json"
    recorded: dict[str, str] = {}
    if meta_path.exists():
        import json

        try:
            old = json.loads(meta_path.read_text())
        except ValueError:
            raise InputError(f"{meta_path}: not valid JSON; remove the folder or pick another --out") from None
        if not isinstance(old, dict) or _settings(old) != json_round_trip(_settings(meta)):
            # compared as JSON: tuples in the config read back as lists
            raise InputError(f"{out}: holds pairs made with other settings (object, seed, size, config or the "
                             "version of the pair draws differ); use a new --out folder or delete this one")
        recorded = dict(old.get(HASHES) or {})
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(".*.tmp*"):  # temporary files of qgait.io.atomic_write
        stale.unlink()
    hashes = meta[HASHES]
    jobs = []
    for k, (n, name) in enumerate(zip(spec.shard_sizes(), meta["shards"], strict=True)):
        path = out / name
        if path.exists():
            digest = validate.sha256_file(path)
            if name in recorded:
                why = None if digest == recorded[name] else f"its sha256 differs from the one in {meta_path.name}"
            else:
                why = shard_problem(path, n)
            if why is None:
                hashes[name] = digest
                continue
            print(f"{path}: corrupt or truncated ({why}); rendering it again", file=sys.stderr)
            path.unlink()
        jobs.append((k, n, spec.seed, str(path)))
    write_json(meta_path, meta)
    done = spec.n_pairs - sum(j[1] for j in jobs)
    bar = progress_bar(total=spec.n_pairs, initial=done, unit="pair", desc=f"pairs {model.name}",
                       every=spec.shard_size, enabled=progress)  # a terminal's bar, else a line per shard

    def finished(job: tuple[int, int, int, str], result: tuple[int, str]) -> None:
        hashes[Path(job[3]).name] = result[1]
        write_json(meta_path, meta)
        bar.update(result[0])

    if workers <= 1 or len(jobs) <= 1:
        _init_worker(model, spec.cfg, spec.seed)
        for job in jobs:
            finished(job, _make_shard(job))
    else:
        ctx = mp.get_context("spawn")
        by_index = {j[0]: j for j in jobs}
        with ctx.Pool(workers, initializer=_init_worker, initargs=(model, spec.cfg, spec.seed, True)) as pool:
            for index, result in pool.imap_unordered(_indexed_shard, jobs):
                finished(by_index[index], result)
    bar.close()
    return meta


def _indexed_shard(job: tuple[int, int, int, str]) -> tuple[int, tuple[int, str]]:
    """``_make_shard`` with the shard's index, for a pool that answers out of order."""
    return job[0], _make_shard(job)


def read_meta(folder: str | Path) -> dict:
    """A data set's metadata.json (InputError when missing or not a pair data set's)."""
    import json

    folder = Path(folder)
    meta_path = folder / "metadata.json"
    if not meta_path.is_file():
        raise InputError(f"{folder}: no metadata.json; make pairs with synth_data/render.py --pairs N --out DIR")
    try:
        meta = json.loads(meta_path.read_text())
    except ValueError:
        raise InputError(f"{meta_path}: not valid JSON; render the data set again into a new folder") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("shards"), list) or "object" not in meta:
        raise InputError(f"{meta_path}: not the metadata of a pair data set (no shards or object); render the data "
                         "set again into a new folder")
    return meta


def read_shard(folder: str | Path, name: str, meta: dict) -> dict[str, np.ndarray]:
    """One shard's arrays (depth still uint16), its bytes checked against the sha256 metadata.json records;
    InputError naming the shard when it is missing, unrecorded, differs or cannot be read."""
    path = Path(folder) / name
    if not path.is_file():
        raise InputError(f"{path}: shard missing; run the same render command again to finish the data set")
    hashes = meta.get(HASHES)
    if hashes is not None and name not in hashes:
        raise InputError(f"{path}: no sha256 recorded for this shard (its render was interrupted); {RENDER_AGAIN}")
    if hashes is not None:
        validate.check_sha256(path, hashes[name], Path(folder) / "metadata.json", RENDER_AGAIN)
    try:
        return read_npz(path)
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError, KeyError) as exc:
        raise InputError(f"{path}: cannot read the shard ({type(exc).__name__}); {RENDER_AGAIN}") from None


def iter_pairs(folder: str | Path) -> Iterator[dict[str, np.ndarray]]:
    """Yield each shard of a data set as arrays, depth converted back to float32 metres (each shard checked as
    ``read_shard`` says)."""
    meta = read_meta(folder)
    for name in meta["shards"]:
        arrays = read_shard(folder, name, meta)
        for k in ("obs_depth", "ren_depth"):
            arrays[k] = unstack_depth(arrays[k])
        yield arrays
