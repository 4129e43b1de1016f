"""Pair data sets rendered as Ray tasks: one task a shard, on a local Ray instance or a running cluster.

    python synth_data/render.py --mesh cube --pairs 20000 --out data/cube --ray --workers 2   (a local instance)
    python synth_data/render.py --mesh cube --pairs 200000 --out s3://bucket/cube --ray auto  (a running cluster)

Shard k is drawn from ``default_rng([seed, k])`` and written by :func:`synth_data.training.dataset.write_shard`,
as the local pool does, so the same seed and shard size give the same bytes, and each task returns the sha256 of
what it wrote. The folder is a local path or any fsspec URL (``file://``, ``s3://``, ``gs://``, a shared
filesystem) that the cluster's workers can reach: each task writes its own shard there. Every file is written
whole or not at all: through qgait.io.atomic_write on a local filesystem, elsewhere uploaded to a temporary name
and then moved onto its own. While the set is incomplete its settings, and the hashes of the shards finished so
far, are kept in metadata.pending.json (rewritten as each shard is finished); metadata.json, with every shard's
hash, is written last, so a reader never takes a half-made set for a whole one. A rerun checks the shards there
as the local pool does (:func:`synth_data.training.dataset.shards_to_render`: kept when their bytes match the
record, else rendered again) and renders only the rest; a task whose worker dies is run again by Ray
(``max_retries``). A local folder is checked as every CLI's ``--out`` is (qgait.validate.output_folder); a URL,
for a filesystem fsspec knows.
Ray is an optional dependency: ``pip install 'qgait[cluster]'``.
"""

from __future__ import annotations

import contextlib
import fnmatch
import logging
import os
import tempfile
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

from qgait import validate
from qgait.errors import InputError
from qgait.io import json_text, write_json
from qgait.progress import progress as progress_bar
from synth_data.objects.model import ObjectModel
from synth_data.training.dataset import (
    HASHES,
    META_NAME,
    PENDING_NAME,
    TEMPORARY,
    DatasetSpec,
    check_settings,
    draw_shard,
    metadata,
    shard_problem,
    shards_to_render,
    write_shard,
)
from synth_data.training.pairs import PairConfig, PairMaker

RAY_MISSING = "--ray needs Ray, an optional dependency: pip install 'qgait[cluster]' (or pip install 'ray>=2.9')"
FAULT_ENV = "QGAIT_RAY_TEST_EXIT_ONCE"
"""Test hook: when set to a path on a filesystem the workers share, the first task to run (the one that creates
that file) ends its worker process at once, as a crashed or killed worker would, before writing anything."""
T = TypeVar("T")


def import_ray():
    """The ray module, or an InputError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise InputError(RAY_MISSING) from None
    return ray


def is_url(out: str | Path) -> bool:
    """Whether ``out`` names a folder by URL (``scheme://...``) rather than as a local path."""
    return "://" in str(out)


class Store:
    """A data set's folder: a local path, a ``file://`` URL, or any fsspec URL (s3://, gs://, memory://, ...)."""

    def __init__(self, url: str | Path):
        try:
            import fsspec
            from fsspec.implementations.local import LocalFileSystem
        except ImportError:
            raise InputError("--ray needs fsspec, an optional dependency: pip install 'qgait[cluster]' "
                             "(or pip install 'fsspec>=2023.1')") from None

        self.url = str(url)
        try:
            self.fs, self.root = fsspec.core.url_to_fs(self.url)
        except (ImportError, ValueError) as exc:  # an unknown protocol, or its package (s3fs, gcsfs) missing
            raise InputError(f"--out {self.url}: no filesystem for this URL ({exc}); install its fsspec package "
                             "(s3fs for s3://, gcsfs for gs://) or give a local folder") from None
        self.root = self.root.rstrip("/")
        self.local = Path(self.root) if isinstance(self.fs, LocalFileSystem) else None

    @property
    def address(self) -> str:
        """The folder as any process of the job names it: an absolute path for a local one (a worker's working
        folder is not the driver's), else the URL."""
        return str(self.local) if self.local is not None else self.url

    def where(self, name: str) -> str:
        """The file ``name`` as a user would write it."""
        return str(self.local / name) if self.local is not None else f"{self.url.rstrip('/')}/{name}"

    def _path(self, name: str) -> str:
        return f"{self.root}/{name}"

    def names(self) -> set[str]:
        """Names of the files in the folder (none when it does not exist yet)."""
        if self.local is not None:
            return {p.name for p in self.local.iterdir()} if self.local.is_dir() else set()
        try:
            return {p.rstrip("/").rsplit("/", 1)[-1] for p in self.fs.ls(self.root, detail=False)}
        except FileNotFoundError:
            return set()

    def read_text(self, name: str) -> str:
        """The text of file ``name``."""
        with self.fs.open(self._path(name), "r", encoding="utf-8") as f:
            return f.read()

    def check(self) -> None:
        """InputError unless the folder can be made and written: a local one as qgait.validate.output_folder
        says, a URL's when it names no file."""
        if self.local is not None:
            validate.output_folder(self.local)
        elif self.fs.isfile(self.root):
            raise InputError(f"--out {self.url} exists and is not a folder; give a folder (new or existing)")

    def makedirs(self) -> None:
        """Create the folder (where folders exist), after :meth:`check`."""
        self.check()
        self.fs.makedirs(self.root, exist_ok=True)

    def write(self, name: str, produce: Callable[[Path], T]) -> T:
        """Write file ``name`` whole or not at all; ``produce(path)`` writes it atomically at a local path (on a
        local filesystem, its final one; elsewhere a scratch file then uploaded and moved onto ``name``). Returns
        what ``produce`` returns."""
        if self.local is not None:
            return produce(self.local / name)
        with tempfile.TemporaryDirectory(prefix="qgait-upload-") as scratch:
            path = Path(scratch) / name
            result = produce(path)
            part = self._path(f".{name}.{uuid.uuid4().hex}.tmp")
            try:
                self.fs.put_file(str(path), part)
                self.fs.mv(part, self._path(name))
            except BaseException:
                if self.fs.exists(part):
                    self.fs.rm(part)
                raise
            return result

    @contextlib.contextmanager
    def local_copy(self, name: str) -> Iterator[Path]:
        """File ``name`` at a local path: its own on a local filesystem, else a downloaded scratch copy."""
        if self.local is not None:
            yield self.local / name
            return
        with tempfile.TemporaryDirectory(prefix="qgait-download-") as scratch:
            path = Path(scratch) / name
            self.fs.get_file(self._path(name), str(path))
            yield path

    def sha256(self, name: str) -> str:
        """The sha256 of file ``name``."""
        with self.local_copy(name) as path:
            return validate.sha256_file(path)

    def problem(self, name: str, n_pairs: int) -> str | None:
        """:func:`synth_data.training.dataset.shard_problem` of file ``name``."""
        with self.local_copy(name) as path:
            return shard_problem(path, n_pairs)

    def remove(self, name: str) -> None:
        """Remove file ``name`` if it is there."""
        if self.fs.exists(self._path(name)):
            self.fs.rm(self._path(name))

    def clean_temporaries(self, names: set[str] | None = None) -> None:
        """Remove temporary files left by writers that were stopped."""
        for name in fnmatch.filter(sorted(self.names() if names is None else names), TEMPORARY):
            self.remove(name)


def begin(store: Store, model: ObjectModel, spec: DatasetSpec) -> tuple[dict, list[tuple[int, int, str]]]:
    """Check what the folder holds (settings, then each shard against the recorded hashes), clear stale
    temporaries and record the settings and kept shards' hashes as pending; returns the set's metadata and the
    shards (index, size, name) still to render. A folder of other settings raises InputError."""
    meta = metadata(model, spec)
    names = store.names()
    recorded: dict[str, str] = {}
    for name in (META_NAME, PENDING_NAME):  # a set the local pool began has metadata.json; the pending one is newer
        if name in names:
            recorded.update(check_settings(store.read_text(name), meta, store.where(name), store.url))
    store.makedirs()
    store.clean_temporaries(names)
    jobs = shards_to_render(spec, meta, recorded, store, names, "the set's metadata")
    record(store, meta)
    return meta, jobs


def record(store: Store, meta: dict, name: str | None = None, digest: str | None = None) -> None:
    """Enter shard ``name``'s sha256 (when given) in ``meta`` and write it as the pending record."""
    if name is not None:
        meta[HASHES][name] = digest
    store.write(PENDING_NAME, lambda path: write_json(path, meta))


def finish(store: Store, meta: dict) -> None:
    """Mark the set whole: metadata.json, with every shard's hash, last; then the pending record and any stray
    temporaries go."""
    missing = sorted(set(meta["shards"]) - set(meta[HASHES]))
    if missing:  # a programming error, not bad input: every shard is rendered (or kept) before this
        raise RuntimeError(f"{store.url}: no sha256 for {', '.join(missing)}; the set is not whole")
    store.write(META_NAME, lambda path: write_json(path, meta))
    store.remove(PENDING_NAME)
    store.clean_temporaries()


_MAKER: dict = {}


def _maker(model: ObjectModel, cfg: PairConfig, seed: int) -> PairMaker:
    """This process's pair maker for a set (made once per process and set). OpenCV runs on one thread, as in the
    local pool's workers: the tasks already keep every core busy."""
    key = (model.sha256, model.scale, json_text(cfg.to_dict()), seed)
    if _MAKER.get("key") != key:
        import cv2

        cv2.setNumThreads(1)
        _MAKER.update(key=key, maker=PairMaker(model, cfg, seed))
    return _MAKER["maker"]


def render_shard(url: str, index: int, size: int, name: str, model: ObjectModel, cfg: PairConfig, seed: int,
                 fault_marker: str | None = None) -> tuple[int, str]:
    """Draw shard ``index`` and write it as ``name`` into the folder ``url`` (the body of a Ray task; runs in
    any process); returns its number of pairs and the sha256 of the bytes written. The pair maker and its render
    caches are kept in the process for the next shard of the set."""
    if fault_marker is not None:
        try:
            os.close(os.open(fault_marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            pass
        else:
            os._exit(1)
    arrays = draw_shard(_maker(model, cfg, seed), seed, index, size)
    return size, Store(url).write(name, lambda path: write_shard(path, arrays))


def init_ray(ray, address: str | None, workers: int) -> None:
    """Start a local Ray instance of ``workers`` CPUs (no ``address``), or connect to a running cluster
    (``auto``, ``HOST:PORT`` of ``ray start --head``, or ``ray://HOST:10001``). The project's code travels with
    the job (runtime_env py_modules), so the cluster needs only its dependencies installed."""
    root = Path(__file__).resolve().parents[2]
    common = {"runtime_env": {"py_modules": [str(root / "qgait"), str(root / "synth_data")]},
              "logging_level": logging.WARNING}
    if not address:
        ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False, **common)
        return
    try:
        ray.init(address=address, **common)
    except ConnectionError as exc:
        raise InputError(f"--ray {address}: no Ray cluster reachable there ({exc}); start one with ray start "
                         "--head, or give --ray without an address for a local instance") from None


def generate_ray(model: ObjectModel, out: str | Path, spec: DatasetSpec, address: str | None = None,
                 workers: int = 2, progress: bool = True, max_retries: int = 3) -> dict:
    """Make (or complete) the data set in the folder or URL ``out`` with Ray tasks; returns its metadata.

    Uses the Ray instance this process is already connected to, if any; otherwise starts one (``address``
    None: a local instance of ``workers`` CPUs) or connects to ``address``, and shuts it down at the end."""
    ray = import_ray()
    store = Store(out)
    meta, jobs = begin(store, model, spec)
    done = spec.n_pairs - sum(size for _, size, _ in jobs)
    bar = progress_bar(total=spec.n_pairs, initial=done, unit="pair", desc=f"pairs {model.name}",
                       every=spec.shard_size, enabled=progress)  # a terminal's bar, else a line per shard
    if jobs:
        started = not ray.is_initialized()
        if started:
            init_ray(ray, address, workers)
        try:
            task = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=[OSError])(render_shard)
            model_ref, fault = ray.put(model), os.environ.get(FAULT_ENV)
            window = max(2, 2 * int(ray.cluster_resources().get("CPU", workers)))
            pending, queue, names = [], list(jobs), {}
            while queue or pending:
                while queue and len(pending) < window:
                    index, size, name = queue.pop(0)
                    ref = task.remote(store.address, index, size, name, model_ref, spec.cfg, spec.seed, fault)
                    pending.append(ref)
                    names[ref] = name
                ready, pending = ray.wait(pending, num_returns=1)
                size, digest = ray.get(ready[0])
                record(store, meta, names.pop(ready[0]), digest)
                bar.update(size)
        finally:
            if started:
                ray.shutdown()
    bar.close()
    finish(store, meta)
    return meta
