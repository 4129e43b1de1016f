"""Training-pair data sets on disk: shards of pairs plus a metadata JSON, resumable, deterministic, checksummed.

Shard k holds pairs drawn from ``numpy.random.default_rng([seed, k])``, so the same seed gives the same
bytes whatever the number of workers, and an interrupted run resumes by making only the missing shards.
Each finished shard's sha256 is recorded in the set's metadata (``shard_sha256``, name -> hex digest, written after
the shard itself). A resumed run keeps a shard only when its bytes match that record (a shard with no record,
from a run stopped between the two writes or a data set older than the record, when it reads back whole with
the right number of pairs); any other is named and rendered again. A reader (``read_shard``) refuses a shard
whose bytes differ from the record, naming it and the command that renders it again.

A set is whole when its metadata.json names shards that all exist. The local pool (:func:`generate`) writes
metadata.json first and rewrites it as each shard is finished (its readers refuse a shard without a hash); a set
rendered elsewhere (synth_data.training.ray_render, where a reader may be another machine) keeps its settings and
hashes in metadata.pending.json while it runs and writes metadata.json, with every hash, last. Either kind of run
completes a set the other began, after checking the settings match, with the same checks of the shards it keeps
(:func:`shards_to_render`).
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
META_NAME = "metadata.json"
PENDING_NAME = "metadata.pending.json"
"""The settings of a set still being rendered where metadata.json is written last (removed once it is)."""
TEMPORARY = ".*.tmp*"
"""Names of temporary files (qgait.io.atomic_write's, ray_render's uploads), removed when a run begins."""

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


def draw_shard(maker: PairMaker, seed: int, index: int, size: int) -> dict[str, np.ndarray]:
    """The stacked pairs of shard ``index`` of a set of seed ``seed``."""
    rng = np.random.default_rng([seed, index])
    return stack_pairs([maker.make(rng) for _ in range(size)])


def write_shard(path: str | Path, arrays: dict[str, np.ndarray]) -> str:
    """Write a shard's arrays (atomically) as every writer of pair sets stores them; returns the file's sha256."""
    write_npz(path, arrays, level=PAIR_SHARD_LEVEL, stored=PAIR_SHARD_STORED)
    return validate.sha256_file(path)


def _make_shard(job: tuple[int, int, int, str]) -> tuple[int, str]:
    """Draw and write one shard (index, size, seed, path); returns its number of pairs and its sha256."""
    index, size, seed, path = job
    return size, write_shard(path, draw_shard(_WORKER["maker"], seed, index, size))


def check_settings(text: str, meta: dict, where: str, folder: str) -> dict[str, str]:
    """The shard hashes that ``text`` (the metadata file ``where`` of the set in ``folder``) records; InputError
    unless it records the settings of ``meta``."""
    import json

    try:
        old = json.loads(text)
    except ValueError:
        raise InputError(f"{where}: not valid JSON; remove the folder or pick another --out") from None
    if not isinstance(old, dict) or _settings(old) != json_round_trip(_settings(meta)):
        # compared as JSON: tuples in the config read back as lists
        raise InputError(f"{folder}: holds pairs made with other settings (object, seed, size, "
                         "config or the version of the pair draws differ); use a new --out folder or delete this one")
    hashes = old.get(HASHES) or {}
    return dict(hashes) if isinstance(hashes, dict) else {}


class LocalFolder:
    """A data set's folder on this machine, as :func:`shards_to_render` reads it (ray_render.Store is the other)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def names(self) -> set[str]:
        """Names of the files in the folder (none when it does not exist yet)."""
        return {p.name for p in self.path.iterdir()} if self.path.is_dir() else set()

    def where(self, name: str) -> str:
        """The file ``name`` as a user would write it."""
        return str(self.path / name)

    def sha256(self, name: str) -> str:
        """The sha256 of file ``name``."""
        return validate.sha256_file(self.path / name)

    def problem(self, name: str, n_pairs: int) -> str | None:
        """:func:`shard_problem` of file ``name``."""
        return shard_problem(self.path / name, n_pairs)

    def remove(self, name: str) -> None:
        """Remove file ``name``."""
        (self.path / name).unlink(missing_ok=True)


def shards_to_render(spec: DatasetSpec, meta: dict, recorded: dict[str, str], folder, names: set[str],
                     record: str) -> list[tuple[int, int, str]]:
    """(index, size, file name) of each shard still to render in ``folder`` (a :class:`LocalFolder` or a
    ray_render.Store holding the files ``names``). A shard there is kept, its hash entered in ``meta``, when its
    sha256 is the one in ``recorded`` (the hashes the metadata file ``record`` holds) or, with none recorded, when
    it reads back whole with the right number of pairs; any other is named on stderr, removed and rendered again."""
    hashes = meta[HASHES]
    jobs = []
    for k, (n, name) in enumerate(zip(spec.shard_sizes(), meta["shards"], strict=True)):
        if name in names:
            digest = folder.sha256(name)
            if name in recorded:
                why = None if digest == recorded[name] else f"its sha256 differs from the one in {record}"
            else:
                why = folder.problem(name, n)
            if why is None:
                hashes[name] = digest
                continue
            print(f"{folder.where(name)}: corrupt or truncated ({why}); rendering it again", file=sys.stderr)
            folder.remove(name)
        jobs.append((k, n, name))
    return jobs


def generate(model: ObjectModel, out: str | Path, spec: DatasetSpec, workers: int = 2,
             progress: bool = True) -> dict:
    """Make (or complete) the data set in ``out``; returns its metadata. Existing sound shards are kept, corrupt
    ones (see the module docstring) are named on stderr and rendered again."""
    out = validate.output_folder(out)
    meta = metadata(model, spec)
    meta_path, pending = out / META_NAME, out / PENDING_NAME
    recorded: dict[str, str] = {}
    for path in (meta_path, pending):  # a Ray run's record, newer where both are there, keeps its hashes pending
        if path.exists():
            recorded.update(check_settings(path.read_text(), meta, str(path), str(out)))
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(TEMPORARY):
        stale.unlink()
    folder = LocalFolder(out)
    to_render = shards_to_render(spec, meta, recorded, folder, folder.names(), "the set's metadata")
    jobs = [(k, n, spec.seed, str(out / name)) for k, n, name in to_render]
    hashes = meta[HASHES]
    write_json(meta_path, meta)
    pending.unlink(missing_ok=True)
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


def no_metadata_error(folder: str | Path) -> InputError:
    """The error for a folder without metadata.json: a set still being rendered, or no set at all."""
    if (Path(folder) / PENDING_NAME).exists():
        return InputError(f"{folder}: the pairs are still being rendered (or the run stopped); run the same "
                          "render command again to finish the data set")
    return InputError(f"{folder}: no metadata.json; make pairs with synth_data/render.py --pairs N --out DIR")


def read_meta(folder: str | Path) -> dict:
    """A data set's metadata.json (InputError when missing, still pending, or not a pair data set's)."""
    import json

    folder = Path(folder)
    meta_path = folder / META_NAME
    if not meta_path.is_file():
        raise no_metadata_error(folder)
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
        validate.check_sha256(path, hashes[name], Path(folder) / META_NAME, RENDER_AGAIN)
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
