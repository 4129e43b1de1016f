"""Train a tracker for one object on synthetic pairs (CPU, or a CUDA GPU with --device).

    python -m tracking.train --mesh bunny.obj        # into models/bunny, from data/bunny when it exists
    python -m tracking.train --mesh cube --out models/cube
    python -m tracking.train --mesh ../shared/meshes/lm_duck/duck.ply --units mm --out models/lm_duck
    python -m tracking.train --data data/bunny_pairs --mesh bunny.obj --out models/bunny
    python -m tracking.train --mesh cube --out models/cube --resume
    torchrun --nproc-per-node 2 -m tracking.train --data data/bunny_pairs --mesh bunny.obj --out models/bunny

On-the-fly mode renders fresh pairs in ``--workers`` background processes while the network trains,
each chunk of pairs seeded from (seed, chunk index) so a run is reproducible and resumable; ``--data``
trains from shards made by synth_data/render.py. Adam with a cosine learning-rate schedule, a held-out
validation set drawn from a separate seed stream, a checkpoint every epoch, a log of train and
validation loss (train_log.csv), the configuration used (train_config.json), the model card, and the mesh the
tracker renders (render_mesh.ply, so the folder works copied anywhere).
Under torchrun the ranks train one model with DistributedDataParallel, ``--batch`` being the global batch
(see tracking.distributed); rank 0 writes the outputs, and a checkpoint resumes under any number of ranks.

Defaults: ``--out models/<mesh stem>``; ``--data data/<mesh stem>`` when that folder holds a data set (what
``python synth_data/render.py --mesh MESH`` makes), else pairs on the fly; ``--device cpu`` (``auto``: CUDA when
torch sees one; the device changes where the arithmetic runs, not the run's configuration, so a run may resume
on another device; under torchrun ``cpu`` runs the ranks on gloo, ``auto`` or ``cuda`` on nccl, one GPU a rank).
The arguments are parsed before torch, numpy or the renderer are imported.

Checksums: every checkpoint is recorded in checkpoint.json with its sha256 (and the one before it, written
before the new checkpoint takes its name, so a stop between the two writes leaves a checkpoint that still
matches); ``--resume`` and ``--export`` refuse a checkpoint whose bytes match neither, or that torch cannot
read, naming it. Under torchrun rank 0 writes both and, on ``--resume``, checks and reads the checkpoint and
hands it to the other ranks, whatever the world size that wrote it. The weights' sha256 is recorded in the model
card (model_card.tie_weights). Ctrl-C or SIGTERM keeps the last checkpoint and says how to continue
(``--resume``) or export it.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import multiprocessing as mp
import os
import signal
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from qgait.errors import InputError, Interrupted, run_cli
from synth_data.render import add_mesh_arguments, mesh_stem, model_from_args, require_mesh
from tracking.runtime.resolve import CARD_NAME, WEIGHTS_NAME

if TYPE_CHECKING:  # the heavy modules are imported where they are used, after the arguments are parsed
    import numpy as np
    import torch

    from synth_data.objects.model import ObjectModel
    from synth_data.training.pairs import PairConfig
    from tracking.distributed import Dist
    from tracking.runtime.network import NetConfig, TrackNet

VAL_STREAM = 1_000_000
"""Chunk indices from here on are the validation stream (never used for training)."""
CHECKPOINT_NAME = "checkpoint.pt"
CHECKPOINT_RECORD = "checkpoint.json"
"""The checkpoint's record: its sha256, the previous checkpoint's, and the epoch it holds."""


@dataclass(frozen=True)
class TrainConfig:
    """Training schedule and data flow."""

    epochs: int = 14
    steps_per_epoch: int = 300
    batch: int = 64
    lr: float = 2e-3
    lr_min: float = 3e-5
    weight_decay: float = 1e-5
    chunk_pairs: int = 256  # pairs per generated chunk (on-the-fly)
    buffer_chunks: int = 24  # the replay buffer keeps this many recent chunks
    val_pairs: int = 512
    workers: int = 1  # pair-rendering processes
    threads: int = 1  # torch threads for the optimizer
    seed: int = 0
    budget_min: float = 45.0  # wall-clock budget in minutes (0: none): epochs are planned to fit, at most ``epochs``


MEASURE_STEPS = 20
"""The step rate is measured over this many steps (after WARM_STEPS) before the epochs are planned."""
WARM_STEPS = 2
"""Steps left out of the rate measurement (the first batches wait for the renderers and warm the kernels)."""


def plan_epochs(budget_s: float, elapsed_s: float, done: int, epoch_s: float, most: int) -> int:
    """How many epochs a run can finish in its budget: the ``done`` ones plus as many more of ``epoch_s`` seconds as
    fit in what is left of ``budget_s`` after ``elapsed_s``, at least ``done`` + 1 when none is done (a model is
    always made) and at most ``most``."""
    if not math.isfinite(budget_s) or epoch_s <= 0:
        return most
    more = int(max(budget_s - elapsed_s, 0.0) // epoch_s)
    return int(min(max(done + more, done, 1), most))


# ----------------------------------------------------------------------------------------------- data

_GEN: dict = {}


def _init_generator(model: ObjectModel, pair_cfg: PairConfig, seed: int, pool: bool = False) -> None:
    """Per-process pair maker (render caches live in the process); a pool's worker leaves Ctrl-C to the parent."""
    if pool:
        from qgait.errors import worker_ignores_interrupt

        worker_ignores_interrupt()
    import torch

    from synth_data.training.pairs import PairMaker

    torch.set_num_threads(1)
    _GEN["maker"] = PairMaker(model, pair_cfg, seed)


def _make_chunk(job: tuple[int, int, int]) -> dict[str, np.ndarray]:
    """Pairs of chunk ``index`` (size, seed): stacked arrays, depth as uint16 tenths of a millimetre."""
    import numpy as np

    from synth_data.training.pairs import stack_pairs

    index, size, seed = job
    rng = np.random.default_rng([seed, index])
    return stack_pairs([_GEN["maker"].make(rng) for _ in range(size)])


def prepare_batch(chunk: dict[str, np.ndarray], idx: np.ndarray, model_centre: np.ndarray, diameter: float,
                  net_cfg: NetConfig) -> tuple[torch.Tensor, ...]:
    """Network inputs and normalized targets for pairs ``idx`` of a chunk (resampled to the net's crop)."""
    import cv2
    import numpy as np
    import torch

    from synth_data.training.pairs import unstack_depth
    from tracking.runtime.network import encode_rgbd

    T_A = chunk["T_A"][idx].astype(np.float64)
    depth_centre = np.einsum("nij,j->ni", T_A[:, :3, :3], model_centre)[:, 2] + T_A[:, 2, 3]
    out = []
    for side in ("ren", "obs"):
        rgb, depth = chunk[f"{side}_rgb"][idx], unstack_depth(chunk[f"{side}_depth"][idx])
        if rgb.shape[1] != net_cfg.crop_px:
            s = net_cfg.crop_px
            rgb = np.stack([cv2.resize(x, (s, s), interpolation=cv2.INTER_AREA) for x in rgb])
            depth = np.stack([cv2.resize(x, (s, s), interpolation=cv2.INTER_NEAREST) for x in depth])
        out.append(torch.from_numpy(encode_rgbd(rgb, depth, depth_centre, diameter)))
    t = torch.from_numpy(chunk["d_t"][idx] / np.float32(net_cfg.max_translation_m))
    r = torch.from_numpy(chunk["d_rot"][idx] / np.float32(net_cfg.max_rotation_rad))
    return out[0], out[1], t, r


def load_shards(folder: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """Metadata and all pairs of a shard data set in memory (depth kept as uint16 tenths of a mm), each shard
    checked against the sha256 the metadata records (synth_data.training.dataset.read_shard)."""
    import numpy as np

    from synth_data.training.dataset import read_meta, read_shard

    meta = read_meta(folder)
    chunks = [read_shard(folder, name, meta) for name in meta["shards"]]
    if not chunks:
        raise InputError(f"{folder / 'metadata.json'}: the data set lists no shards; render pairs into it")
    return meta, {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}


def take(arrays: dict[str, np.ndarray], idx: np.ndarray) -> dict[str, np.ndarray]:
    """The pairs ``idx`` of stacked pair arrays."""
    return {k: v[idx] for k, v in arrays.items()}


# ------------------------------------------------------------------------------------------- training

def evaluate_net(net: TrackNet, val: dict[str, np.ndarray], centre: np.ndarray, diameter: float,
                 cfg: NetConfig) -> dict[str, float]:
    """Validation loss and the mean translation (mm) and rotation (deg) error of the predicted correction (on the
    network's device)."""
    import numpy as np
    import torch
    from scipy.spatial.transform import Rotation

    net.eval()
    device = next(net.parameters()).device
    losses, t_err, r_err = [], [], []
    with torch.inference_mode():
        for start in range(0, len(val["d_t"]), 128):
            idx = np.arange(start, min(start + 128, len(val["d_t"])))
            ren, obs, t, r = prepare_batch(val, idx, centre, diameter, cfg)
            pt, pr = (x.cpu() for x in net(ren.to(device), obs.to(device)))
            losses.append(float(((pt - t) ** 2).mean() + ((pr - r) ** 2).mean()) * len(idx))
            t_err.append(torch.linalg.norm((pt - t) * cfg.max_translation_m, dim=1).numpy())
            R_pred = Rotation.from_rotvec((pr * cfg.max_rotation_rad).numpy())
            R_true = Rotation.from_rotvec((r * cfg.max_rotation_rad).numpy())
            r_err.append(np.degrees((R_pred * R_true.inv()).magnitude()))
    net.train()
    n = len(val["d_t"])
    return {"val_loss": sum(losses) / n, "val_trans_mm": float(np.mean(np.concatenate(t_err)) * 1000),
            "val_rot_deg": float(np.mean(np.concatenate(r_err)))}


class PairFeed:
    """Batches for training: from a fixed in-memory set, or from chunks rendered in background processes
    into a replay buffer (the trainer never waits while the buffer holds data). Of several ranks, each renders
    its own chunks (every ``world``-th index from ``first_chunk`` + its rank) and draws ``batch // world`` pairs."""

    def __init__(self, model: ObjectModel, pair_cfg: PairConfig, cfg: TrainConfig, first_chunk: int,
                 fixed: dict[str, np.ndarray] | None = None, dist: Dist | None = None):
        from tracking.distributed import SINGLE

        dist = SINGLE if dist is None else dist
        self.cfg, self.fixed, self.next_chunk = cfg, fixed, first_chunk
        self.batch_size, self.chunks = cfg.batch // dist.world, iter(range(first_chunk + dist.rank, VAL_STREAM,
                                                                          dist.world))
        self.buffer: deque[dict[str, np.ndarray]] = deque(maxlen=cfg.buffer_chunks)
        self.pool = self.results = None
        if fixed is None:
            ctx = mp.get_context("spawn")
            self.pool = ctx.Pool(cfg.workers, initializer=_init_generator, initargs=(model, pair_cfg, cfg.seed,
                                                                                     True))
            jobs = ((k, cfg.chunk_pairs, cfg.seed) for k in range(first_chunk + dist.rank, VAL_STREAM, dist.world))
            self.results = self.pool.imap(_make_chunk, jobs)

    def _pull(self, block: bool) -> None:
        """Move finished chunks into the buffer (waiting for one if ``block``)."""
        while True:
            try:
                chunk = self.results.next(timeout=None if block else 0)
            except mp.TimeoutError:
                return
            self.buffer.append(chunk)
            self.next_chunk = next(self.chunks) + 1  # one past the index of the chunk just taken
            block = False

    def batch(self, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """A random batch of pairs."""
        import numpy as np

        if self.fixed is not None:
            return take(self.fixed, rng.integers(0, len(self.fixed["d_t"]), self.batch_size))
        self._pull(block=not self.buffer)
        sizes = np.array([len(c["d_t"]) for c in self.buffer])
        which = rng.choice(len(sizes), self.batch_size, p=sizes / sizes.sum())
        parts = [take(self.buffer[k], rng.integers(0, sizes[k], int((which == k).sum())))
                 for k in np.unique(which)]
        return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}

    def close(self) -> None:
        """Stop the rendering processes."""
        if self.pool is not None:
            self.pool.terminate()
            self.pool.join()


def portable_source(source: str) -> str:
    """A mesh path as the card stores it: relative to the repository root when it lies beside or inside
    the repository (e.g. ../shared/meshes/...), so a fresh clone finds it; builtin names unchanged."""
    if source.startswith("builtin:"):
        return source
    repo = Path(__file__).resolve().parents[1]
    path = Path(source).resolve()
    if path.is_relative_to(repo.parent):
        return os.path.relpath(path, repo)
    return source


def model_card(model: ObjectModel, mesh_flags: dict, net_cfg: NetConfig, pair_cfg: PairConfig,
               cfg: TrainConfig, figures: dict, n_params: int) -> dict:
    """The model card written next to the weights."""
    from tracking.runtime.model_card import CARD_FORMAT

    return {
        "format": CARD_FORMAT,
        "object": model.name,
        "mesh": {"source": portable_source(model.source), "sha256": model.sha256, "units": model.units,
                 "scale": model.scale,
                 "diameter_m": model.diameter, "extents_m": model.extents.tolist(), "symmetric": model.symmetric,
                 **mesh_flags},
        "network": net_cfg.to_dict(),
        "parameters": n_params,
        "normalizers": {"translation_m": net_cfg.max_translation_m, "rotation_rad": net_cfg.max_rotation_rad,
                        "depth": "(z - z_centre_A) / diameter, clipped to +-1.5, no return = +1.5",
                        "rgb": "value / 255 - 0.5"},
        "pairs": pair_cfg.to_dict(),
        "crop": {"scheme": pair_cfg.crop_scheme, "margin": pair_cfg.crop_margin,
                 "window": "square, margin x diameter at the depth of the object's centre at the previous pose, "
                           "resampled to the network's crop by synth_data.sensor.resample"},
        "sensor_model": pair_cfg.sensor.to_dict(),
        "training": {**asdict(cfg), **figures},
    }


def same_run(a: dict, b: dict) -> bool:
    """Whether two run configurations describe the same training apart from its length (``epochs``,
    ``budget_min``), so that one can resume the other."""

    def strip(c: dict) -> dict:
        return {**c, "train": {k: v for k, v in c["train"].items() if k not in ("epochs", "budget_min")}}

    return strip(a) == strip(b)


def cosine_lr(step: int, total: int, lr: float, lr_min: float) -> float:
    """The learning rate after ``step`` of ``total`` optimizer steps: cosine from ``lr`` down to ``lr_min``."""
    frac = min(max(step, 0), total) / max(total, 1)
    return lr_min + (lr - lr_min) * 0.5 * (1.0 + math.cos(math.pi * frac))


def save_checkpoint(out: Path, state: dict) -> None:
    """Write ``state`` to out/checkpoint.pt atomically, recording its sha256 in out/checkpoint.json first (with
    the previous checkpoint's, which the file under the name still is until the rename). Rank 0 alone calls it."""
    import torch

    from qgait import validate
    from qgait.io import atomic_write, write_json

    ckpt_path, record_path = out / CHECKPOINT_NAME, out / CHECKPOINT_RECORD
    previous = validate.sha256_file(ckpt_path) if ckpt_path.is_file() else None

    def write(tmp: Path) -> None:
        torch.save(state, tmp)
        write_json(record_path, {"file": CHECKPOINT_NAME, "sha256": validate.sha256_file(tmp),
                                 "previous_sha256": previous, "epoch": state["epoch"]})

    atomic_write(ckpt_path, write)


def load_checkpoint(out: Path) -> dict:
    """The folder's checkpoint, its bytes checked against checkpoint.json (InputError naming it when it is
    missing, does not match its record, or cannot be read). A checkpoint of any world size (``world_size``, 1
    when absent) resumes under any other: it holds the single model's state."""
    import torch

    from qgait import validate

    ckpt_path, record_path = out / CHECKPOINT_NAME, out / CHECKPOINT_RECORD
    fix = (f"delete {ckpt_path} and {record_path.name} to train again from the start (without --resume), or "
           "restore the file")
    validate.input_file(ckpt_path, "checkpoint", "run without --resume to train from the start")
    if record_path.is_file():
        try:
            record = json.loads(record_path.read_text())
            hashes = [h for h in (record["sha256"], record.get("previous_sha256")) if isinstance(h, str)]
        except (ValueError, KeyError, TypeError):
            raise InputError(f"{record_path}: not a checkpoint record; {fix}") from None
        validate.check_sha256(ckpt_path, hashes, record_path, fix)
    try:
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    except Exception as exc:  # a truncated zip, a foreign pickle: torch raises many types
        raise InputError(f"{ckpt_path}: cannot read the checkpoint ({type(exc).__name__}; truncated or "
                         f"corrupt); {fix}") from None
    needed = {"net", "opt", "sched", "epoch", "next_chunk", "elapsed", "log", "run_config"}
    if not isinstance(ckpt, dict) or not needed <= set(ckpt):
        raise InputError(f"{ckpt_path}: not a tracking.train checkpoint (entries missing); {fix}")
    return ckpt


def _read_checkpoint(out: Path, run_config: dict, resume: bool) -> dict | str | None:
    """The checkpoint to resume from (None for a fresh run), or the message of the InputError to raise (rank 0
    reads it and hands the result to every rank, which raise alike)."""
    ckpt_path = out / CHECKPOINT_NAME
    if resume:
        if not ckpt_path.is_file():
            return f"{ckpt_path}: no checkpoint to resume from; run without --resume"
        try:
            ckpt = load_checkpoint(out)
        except InputError as exc:
            return str(exc)
        if not same_run(ckpt["run_config"], run_config):
            return (f"{ckpt_path}: the checkpoint was made with another configuration; use the same "
                    f"flags as before (only --epochs may change; see {out / 'train_config.json'}) or a new --out")
        return ckpt
    if ckpt_path.exists():
        return f"{out}: holds a checkpoint of an earlier run; add --resume to continue it, or choose a new --out"
    return None


def train(model: ObjectModel, out: Path, cfg: TrainConfig, net_cfg: NetConfig, pair_cfg: PairConfig,
          mesh_flags: dict, data: Path | None = None, resume: bool = False, progress: bool = True,
          device: str = "cpu", dist: Dist | None = None, clock=time.monotonic) -> dict | None:
    """Train (or resume) a tracker for ``model`` into ``out`` on ``device`` (cpu, cuda, auto); returns the model
    card (None on ranks other than 0 of a run of several, ``dist``: they train and rank 0 writes; each rank then
    trains on its own device, ``dist.device``). Step progress is a bar on a terminal only; every epoch prints one
    flushed line.

    Budget (``cfg.budget_min`` > 0): the step rate is measured over the first MEASURE_STEPS steps, the epochs are
    planned to fit the budget (at most ``cfg.epochs``; the cosine schedule runs over the planned steps) and planned
    again after each epoch from its measured wall time (validation and checkpoint included); a run whose clock
    (``clock``, seconds, monotonic) reaches the budget mid-epoch evaluates and checkpoints that partial epoch and
    stops. The weights written are those of the epoch with the lowest validation loss. A resumed run counts the
    time already spent against the budget."""
    import numpy as np
    import torch

    from qgait.io import write_json
    from qgait.progress import on_terminal
    from qgait.progress import progress as progress_bar
    from tracking import distributed
    from tracking.runtime.network import TrackNet, resolve_device

    dist = distributed.SINGLE if dist is None else dist
    distributed.check_batch(cfg.batch, dist)
    dev = resolve_device(device) if dist.backend is None else dist.device
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    ckpt_path = out / CHECKPOINT_NAME
    run_config = {"train": asdict(cfg), "network": net_cfg.to_dict(), "pairs": pair_cfg.to_dict(),
                  "mesh": {"source": portable_source(model.source), "sha256": model.sha256,
                           "symmetric": model.symmetric, **mesh_flags},
                  "data": str(data) if data else None}
    net = TrackNet(net_cfg).to(dev)
    module = distributed.wrap(net, dist)  # net itself in one process
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    budget_s = cfg.budget_min * 60.0 if cfg.budget_min > 0 else math.inf
    plan = {"budget_min": cfg.budget_min, "planned_epochs": cfg.epochs, "step_s": None, "epoch_s": None,
            "steps_ran": 0, "stopped": None, "plans": []}
    total = [cfg.epochs * cfg.steps_per_epoch]  # the schedule's length, changed when the epochs are planned
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: cosine_lr(step, total[0], cfg.lr, cfg.lr_min) / cfg.lr)
    epoch, next_chunk, elapsed, log_rows, best = 0, 0, 0.0, [], None
    # rank 0 reads the checkpoint and the others get it from rank 0 (their disks need not hold the folder)
    ckpt = distributed.broadcast(dist, _read_checkpoint(out, run_config, resume) if dist.main else None)
    if isinstance(ckpt, str):
        raise InputError(ckpt)
    if ckpt is not None:
        net.load_state_dict(ckpt["net"])
        opt.load_state_dict(ckpt["opt"])
        # the schedule is a function of the step count and the run's length: a run extended by --epochs
        # follows the cosine of its new length from the step it stopped at (the rate rises back onto it)
        sched.last_epoch = ckpt["sched"]["last_epoch"]
        epoch, next_chunk, elapsed, log_rows = ckpt["epoch"], ckpt["next_chunk"], ckpt["elapsed"], ckpt["log"]
        best = ckpt.get("best")
        plan = {**plan, **{k: v for k, v in ckpt.get("plan", {}).items() if k in ("step_s", "epoch_s", "steps_ran",
                                                                                     "plans")}}
        if plan["epoch_s"]:  # planned again from the rate the earlier run measured, against what is left
            plan["planned_epochs"] = plan_epochs(budget_s, elapsed, epoch, plan["epoch_s"], cfg.epochs)
        total[0] = max(plan["planned_epochs"], epoch) * cfg.steps_per_epoch
        for group in opt.param_groups:
            group["lr"] = cosine_lr(sched.last_epoch, total[0], cfg.lr, cfg.lr_min)

    centre, diameter = model.bounding_sphere[0], model.diameter
    fixed = feed = val = None
    if data is not None:
        if dist.world == 1:
            meta, arrays = load_shards(data)
        else:
            from synth_data.training.dataset import read_meta

            meta = read_meta(data)  # each rank reads (and checks) only its own shards
        if meta["object"]["sha256"] != model.sha256:
            raise InputError(f"{data}: the pairs were made from another mesh (sha256 differs from {model.source})")
        n_pairs = meta["n_pairs"] if dist.world > 1 else len(arrays["d_t"])
        n_val = max(1, min(cfg.val_pairs, n_pairs // 10))
        if dist.world == 1:
            val, fixed = take(arrays, np.arange(n_val)), take(arrays, np.arange(n_val, len(arrays["d_t"])))
        else:
            problem = None
            try:  # each rank reads its own shards: the ranks stop together if one of them finds a bad one
                feed = distributed.ShardSplit(data, meta, n_val, cfg.batch, dist)
                val = distributed.load_validation(data, meta, n_val) if dist.main else None
            except InputError as exc:
                problem = str(exc)
            problem = distributed.first_error(dist, problem)
            if problem is not None:
                raise InputError(problem)
    elif dist.main:
        _init_generator(model, pair_cfg, cfg.seed)
        n_chunks = -(-cfg.val_pairs // cfg.chunk_pairs)
        parts = [_make_chunk((VAL_STREAM + k, cfg.chunk_pairs, cfg.seed)) for k in range(n_chunks)]
        val = {k: np.concatenate([p[k] for p in parts])[:cfg.val_pairs] for k in parts[0]}
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)  # only now: a bad --data leaves nothing behind
        write_json(out / "train_config.json", {**run_config, "world_size": dist.world} if dist.world > 1
                   else run_config)
    if feed is None:
        feed = PairFeed(model, pair_cfg, cfg, next_chunk, fixed, dist)
    # the global batch's indices: one stream on every rank for shards (each rank takes its own pairs of it),
    # a stream of its own for each rank's replay buffer
    rank_stream = [dist.rank] if dist.world > 1 and data is None else []
    rng = np.random.default_rng([cfg.seed, 99, epoch, *rank_stream])
    saved_epoch = epoch  # the epoch the checkpoint on disk holds (0: none yet)
    start, start_elapsed = clock(), elapsed
    steps_here, warm_t, epoch_walls, reserve = 0, None, [], 0.0

    def now_elapsed() -> float:
        return start_elapsed + (clock() - start)

    def replan(epoch_s: float) -> None:
        planned = plan_epochs(budget_s, now_elapsed(), epoch, epoch_s, cfg.epochs)
        if planned != plan["planned_epochs"] or not plan["plans"]:
            plan["plans"].append({"after_steps": plan["steps_ran"], "epoch_s": round(epoch_s, 3), "epochs": planned})
        plan["planned_epochs"] = planned
        total[0] = max(planned, epoch + 1) * cfg.steps_per_epoch
        for group in opt.param_groups:
            group["lr"] = cosine_lr(sched.last_epoch, total[0], cfg.lr, cfg.lr_min)

    try:
        while epoch < plan["planned_epochs"]:
            t_epoch = clock()
            module.train()
            running = []
            bar = progress_bar(total=cfg.steps_per_epoch, desc=f"epoch {epoch + 1}/{plan['planned_epochs']}",
                               unit="step", enabled=progress and dist.main and on_terminal(), leave=False)
            out_of_time, t_step = False, t_epoch
            for _ in range(cfg.steps_per_epoch):
                ren, obs, t, r = (x.to(dev) for x in prepare_batch(feed.batch(rng), slice(None), centre, diameter,
                                                                    net_cfg))
                pt, pr = module(ren, obs)
                if dist.world == 1:
                    loss = ((pt - t) ** 2).mean() + ((pr - r) ** 2).mean()
                else:
                    loss = distributed.local_loss(pt, t, pr, r, cfg.batch, dist)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                # the global batch's loss: in one process the loss itself, of several the mean of the ranks' shares
                running.append(loss.item() if dist.world == 1 else
                               distributed.all_reduce(dist, loss.item()) / dist.world)
                bar.set_postfix(loss=f"{np.mean(running[-50:]):.4f}")
                bar.update(1)
                steps_here += 1
                plan["steps_ran"] += 1
                t_before, t_step = t_step, clock()
                if steps_here == WARM_STEPS:
                    warm_t = t_step
                elif warm_t is not None and steps_here == WARM_STEPS + MEASURE_STEPS and plan["epoch_s"] is None:
                    plan["step_s"] = (t_step - warm_t) / MEASURE_STEPS
                    # until an epoch has measured it, validation and the checkpoint are taken to cost a step per
                    # batch of validation pairs (a forward pass is about a third of a step; the write the rest)
                    reserve = reserve or plan["step_s"] * max(1.0, cfg.val_pairs / cfg.batch)
                    replan(plan["step_s"] * cfg.steps_per_epoch + reserve)
                if math.isfinite(budget_s):  # no step is begun that would end past the budget less the reserve
                    late = start_elapsed + (t_step - start) + (t_step - t_before) + reserve >= budget_s
                    # the ranks stop together: the slowest clock decides
                    if distributed.all_reduce(dist, float(late), op="max") > 0:
                        out_of_time = True
                        break
            bar.close()
            epoch += 1
            chunks = int(distributed.all_reduce(dist, feed.next_chunk, op="max"))
            if not dist.main:
                if out_of_time:
                    break
                continue
            t_eval = clock()
            row = {"epoch": epoch, "steps": len(running), "train_loss": float(np.mean(running)),
                   **evaluate_net(net, val, centre, diameter, net_cfg),
                   "lr": sched.get_last_lr()[0], "elapsed_s": now_elapsed(), "chunks_rendered": chunks}
            log_rows.append(row)
            if best is None or row["val_loss"] < best["val_loss"]:
                best = {"epoch": epoch, "val_loss": row["val_loss"],
                        "net": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}}
            elapsed = row["elapsed_s"]
            print(f"epoch {epoch}: train {row['train_loss']:.4f}  val {row['val_loss']:.4f}  "
                  f"({row['val_trans_mm']:.2f} mm, {row['val_rot_deg']:.2f} deg)  {elapsed / 60:.1f} min", flush=True)
            _write_log(out / "train_log.csv", log_rows)
            if out_of_time:
                plan["stopped"] = "budget"
            save_checkpoint(out, {"net": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                                  "epoch": epoch, "next_chunk": chunks, "elapsed": elapsed, "log": log_rows,
                                  "run_config": run_config, "world_size": dist.world, "best": best, "plan": plan})
            saved_epoch = epoch
            t_end = clock()
            reserve = t_end - t_eval  # validation and checkpoint: kept free at the end of the budget
            if not out_of_time and len(running) == cfg.steps_per_epoch:
                epoch_walls.append(t_end - t_epoch)
                plan["epoch_s"] = float(np.mean(epoch_walls))
                replan(plan["epoch_s"])
            if out_of_time:
                break
    except KeyboardInterrupt:
        if not dist.main:  # rank 0 alone writes, and says what it kept
            raise Interrupted(f"rank {dist.rank} of {dist.world} stopped; rank 0 says what was kept in {out}") from None
        if saved_epoch:
            raise Interrupted(f"the checkpoint after epoch {saved_epoch} of {cfg.epochs} is kept in {ckpt_path}; to "
                              "continue, run the same command with --resume (or write weights from it with "
                              f"python -m tracking.train --out {out} --export)") from None
        raise Interrupted(f"no epoch had finished, so there is no checkpoint in {out}; run the same command again "
                          "to start over") from None
    finally:
        feed.close()
    if not dist.main:
        return None
    if plan["stopped"] is None:
        plan["stopped"] = "epochs"
    if best is not None:
        net.load_state_dict(best["net"])
    return _finish(out, net, model, mesh_flags, net_cfg, pair_cfg, cfg, log_rows, log_rows[-1]["chunks_rendered"],
                   data, None if data is None else n_pairs - n_val, dist.world, best, plan)


def _finish(out: Path, net: TrackNet, model: ObjectModel, mesh_flags: dict, net_cfg: NetConfig,
            pair_cfg: PairConfig, cfg: TrainConfig, log_rows: list[dict], chunks: int, data: Path | None,
            n_fixed: int | None, world_size: int = 1, best: dict | None = None, plan: dict | None = None) -> dict:
    """Write the weights (float16; ``net`` as given, the best epoch's when the caller loaded them), the model card
    and the render mesh from a training log; returns the card. ``world_size``: the number of ranks (processes)
    that trained the last epochs; ``best``: the epoch whose weights these are; ``plan``: the budget's record."""
    import torch

    from qgait.io import atomic_write, write_json
    from tracking.runtime.model_card import render_mesh_entry, tie_weights
    from tracking.runtime.network import count_parameters

    last = log_rows[-1]
    chosen = next((r for r in log_rows if best is not None and r["epoch"] == best["epoch"]), last)
    steps_ran = sum(int(r.get("steps", cfg.steps_per_epoch)) for r in log_rows)
    figures = {"training_time_s": last["elapsed_s"], "epochs_completed": last["epoch"],
               "final_train_loss": last["train_loss"], "val_loss": chosen["val_loss"],
               "val_trans_mm": chosen["val_trans_mm"], "val_rot_deg": chosen["val_rot_deg"],
               "weights_epoch": chosen["epoch"],
               "pairs_seen": steps_ran * cfg.batch,
               "pairs_rendered": chunks * cfg.chunk_pairs if data is None else n_fixed,
               "validation": "held-out pairs from a separate seed stream, never trained on",
               "world_size": world_size}
    if plan is not None:
        figures["budget"] = {"budget_min": cfg.budget_min, "planned_epochs": plan["planned_epochs"],
                             "most_epochs": cfg.epochs, "epochs_ran": last["epoch"], "steps_ran": steps_ran,
                             "minutes": last["elapsed_s"] / 60.0, "step_s": plan["step_s"], "epoch_s": plan["epoch_s"],
                             "stopped": plan["stopped"], "plans": plan["plans"]}
    half = {k: v.cpu().half() if v.is_floating_point() else v.cpu() for k, v in net.state_dict().items()}
    atomic_write(out / WEIGHTS_NAME, lambda tmp: torch.save(half, tmp))
    card = model_card(model, mesh_flags, net_cfg, pair_cfg, cfg, figures, count_parameters(net))
    card["render_mesh"] = render_mesh_entry(model, out)
    card = tie_weights(card, out / WEIGHTS_NAME)
    write_json(out / CARD_NAME, card)
    return card


def _write_log(path: Path, rows: list[dict]) -> None:
    """The training log as CSV, atomically."""
    from qgait.io import atomic_write_text

    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def build_parser() -> argparse.ArgumentParser:
    """The training CLI's arguments."""
    p = argparse.ArgumentParser(prog="python -m tracking.train", description=__doc__.split("\n\n")[0])
    add_mesh_arguments(p)
    p.add_argument("--out", type=Path, help="model folder (default models/<mesh stem>)")
    p.add_argument("--data", type=Path, help="train from pair shards in this folder (default data/<mesh stem> when "
                   "it holds a data set, as synth_data/render.py --mesh MESH makes) instead of on the fly")
    p.add_argument("--on-the-fly", action="store_true", help="render pairs while training even if data/<mesh stem> "
                   "exists")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="cpu",
                   help="where the network trains (default cpu; auto: CUDA when torch sees one)")
    p.add_argument("--resume", action="store_true", help="continue from the folder's checkpoint")
    p.add_argument("--export", action="store_true",
                   help="write weights and card from the folder's latest checkpoint (a run stopped early)")
    p.add_argument("--epochs", type=int)
    p.add_argument("--steps", type=int, help="steps per epoch")
    p.add_argument("--batch", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--workers", type=int, help="pair-rendering processes")
    p.add_argument("--threads", type=int, help="torch threads")
    p.add_argument("--crop", type=int, help="network crop in pixels")
    p.add_argument("--budget-min", type=float, default=45.0,
                   help="wall-clock budget in minutes (default 45; 0: none): the epochs are planned from the measured "
                   "step rate to fit it (at most --epochs) and the run stops on time with the best epoch's weights")
    p.add_argument("--crop-scheme", choices=["area", "bilinear"], default="area",
                   help="how crops are resampled to the network (default area: the same input at any focal length; "
                   "bilinear: the scheme of the models trained before it, e.g. models/cube); with --data the data "
                   "set's own")
    p.add_argument("--cameras", choices=["range", "d415"], default="range",
                   help="pairs over the range of real cameras in synth_data/sensor/camera_range.toml (default), or "
                   "the D415 of synth_data/sensor/d415_camera.toml alone at 0.3-0.8 m (the earlier models' pairs); "
                   "with --data the data set's own")
    p.add_argument("--plain-colour", help="plain colour R,G,B (0-1, linear) given to every face, for a mesh that "
                   "carries none, e.g. 0.35,0.38,0.27")
    p.add_argument("--seed", type=int)
    p.add_argument("--quiet", action="store_true", help="no step progress (a bar, on a terminal only)")
    return p


def _exit_on_sigterm(signum: int, frame: object) -> None:
    """SIGTERM ends training like Ctrl-C: the rendering processes are stopped, the checkpoint is kept."""
    raise KeyboardInterrupt


def export_checkpoint(out: Path) -> dict:
    """Write weights.pt and card.json from the folder's latest checkpoint (a run stopped early)."""
    import numpy as np

    from synth_data.training.pairs import pair_config_from_dict
    from tracking.runtime.network import NetConfig, TrackNet

    ckpt_path = out / CHECKPOINT_NAME
    if not ckpt_path.is_file():
        raise InputError(f"{ckpt_path}: no checkpoint to export")
    ckpt = load_checkpoint(out)
    rc = ckpt["run_config"]
    cfg, net_cfg = TrainConfig(**rc["train"]), NetConfig(**rc["network"])
    try:
        pair_cfg = pair_config_from_dict(rc["pairs"])
    except (TypeError, KeyError, ValueError, InputError):
        pair_cfg = None
    if pair_cfg is None or rc["pairs"] != pair_cfg.to_dict():
        raise InputError(f"{ckpt_path}: made with a pair configuration this export cannot rebuild")
    flags = {k: rc["mesh"].get(k) for k in ("units_flag", "scale_flag", "size_flag", "colour_flag")
             if k in rc["mesh"] or k != "colour_flag"}
    from synth_data.objects.mesh import load_model

    spec = rc["mesh"]
    source = spec["source"].split(":", 1)[1] if spec["source"].startswith("builtin:") else spec["source"]
    model = load_model(source, units=flags["units_flag"], scale=flags["scale_flag"], size=flags["size_flag"],
                       symmetric=bool(spec.get("symmetric", source == "sphere")))
    if flags.get("colour_flag") is not None:
        model.face_colour[:] = np.asarray(flags["colour_flag"], np.float32)
    net = TrackNet(net_cfg)
    best = ckpt.get("best")
    net.load_state_dict(best["net"] if best is not None else ckpt["net"])
    plan = ckpt.get("plan")
    if plan is not None and plan.get("stopped") is None:
        plan = {**plan, "stopped": "interrupted"}
    return _finish(out, net, model, flags, net_cfg, pair_cfg, cfg, ckpt["log"], ckpt["next_chunk"], None, None,
                   ckpt.get("world_size", 1), best, plan)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    args = build_parser().parse_args(argv)
    require_mesh(args.mesh)  # a missing mesh is the first thing said
    stem = mesh_stem(args.mesh)
    out_given = args.out is not None
    args.out = args.out if out_given else Path("models") / stem
    if args.export:
        from tracking import distributed

        if not distributed.from_env().main:
            return 0
        card = export_checkpoint(args.out)
        print(f"exported {args.out / WEIGHTS_NAME} after {card['training']['epochs_completed']} epochs")
        return 0
    overrides = {k: v for k, v in {"epochs": args.epochs, "steps_per_epoch": args.steps, "batch": args.batch,
                                   "lr": args.lr, "workers": args.workers, "threads": args.threads,
                                   "seed": args.seed}.items() if v is not None}
    if not (math.isfinite(args.budget_min) and args.budget_min >= 0):
        raise InputError(f"--budget-min {args.budget_min} must be a number of minutes, 0 for no budget")
    colour = None
    if args.plain_colour is not None:
        try:
            colour = [float(x) for x in args.plain_colour.split(",")]
        except ValueError:
            colour = []
        if len(colour) != 3 or not all(0.0 <= c <= 1.0 for c in colour):
            raise InputError(f"--plain-colour {args.plain_colour!r} must be three numbers in 0-1 separated by "
                             "commas, e.g. 0.35,0.38,0.27")
    for key, value in overrides.items():
        if key != "lr" and value < (0 if key == "seed" else 1):
            flag = "steps" if key == "steps_per_epoch" else key
            raise InputError(f"--{flag} {value} is out of range (at least {0 if key == 'seed' else 1})")
    if args.lr is not None and not args.lr > 0:
        raise InputError(f"--lr {args.lr} must be a positive learning rate, e.g. 1e-3")
    from qgait import validate

    validate.output_folder(args.out)
    if args.data is not None and args.on_the_fly:
        raise InputError("--data and --on-the-fly exclude each other; give one")
    if args.data is None and not args.on_the_fly and (Path("data") / stem / "metadata.json").is_file():
        args.data = Path("data") / stem
    if (args.out / CARD_NAME).is_file() and not (args.out / CHECKPOINT_NAME).exists() and not args.resume:
        raise InputError(f"{args.out}: holds a trained model ({CARD_NAME}, no checkpoint); "
                         + ("give --out DIR for the new one" if not out_given else "choose a new --out")
                         + " or delete that folder first")
    import numpy as np

    from synth_data.training.pairs import PairConfig
    from tracking.runtime.network import NetConfig, resolve_device

    dev = resolve_device(args.device)
    cfg = replace(TrainConfig(budget_min=args.budget_min), **overrides)
    net_cfg = NetConfig() if args.crop is None else NetConfig(crop_px=args.crop)
    if net_cfg.crop_px % 16:
        raise InputError(f"--crop {net_cfg.crop_px} must be a multiple of 16")
    if args.data is not None and not args.data.is_dir():
        raise InputError(f"--data {args.data}: folder not found")
    model = model_from_args(args)
    mesh_flags = {"units_flag": args.units, "scale_flag": args.scale, "size_flag": args.size}
    if colour is not None:
        model.face_colour[:] = np.asarray(colour, np.float32)
        mesh_flags["colour_flag"] = colour
    camera_range = None
    if args.cameras == "range":
        from synth_data.sensor.profiles import load_camera_range

        camera_range = load_camera_range()
    pair_cfg = PairConfig(crop_px=net_cfg.crop_px, max_translation_m=net_cfg.max_translation_m,
                          max_rotation_deg=float(np.degrees(net_cfg.max_rotation_rad)), crop_scheme=args.crop_scheme,
                          camera_range=camera_range)
    if args.data is not None:  # the pairs are the data set's: its configuration (and crop scheme) goes on the card
        from synth_data.training.dataset import read_meta
        from synth_data.training.pairs import pair_config_from_dict

        try:
            pair_cfg = pair_config_from_dict(read_meta(args.data)["pair_config"])
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{args.data / 'metadata.json'}: its pair_config is not one this version reads; "
                             "render the data set again") from None
    from tracking import distributed

    dist = distributed.from_env(device=args.device)  # several ranks under torchrun, else one
    if dist.main:
        source = f"{args.data} (pair shards)" if args.data else "pairs rendered on the fly"
        ranks = f" on {dist.world} ranks ({dist.backend})" if dist.world > 1 else f" on {dev.type}"
        print(f"training {args.out} from {source}{ranks}: {cfg.epochs} epochs x {cfg.steps_per_epoch} steps "
              f"of {cfg.batch}" + (" (resuming)" if args.resume else ""), flush=True)
    distributed.init(dist)
    try:
        card = train(model, args.out, cfg, net_cfg, pair_cfg, mesh_flags, data=args.data, resume=args.resume,
                     progress=not args.quiet, device=args.device, dist=dist)
    finally:
        distributed.shutdown(dist)
    if card is None:  # a rank other than 0: it trained, rank 0 wrote
        return 0
    t = card["training"]
    print(f"wrote {args.out / WEIGHTS_NAME}, {args.out / CARD_NAME} and {args.out / card['render_mesh']['file']}: "
          f"{t['training_time_s'] / 60:.1f} min, validation {t['val_trans_mm']:.2f} mm / {t['val_rot_deg']:.2f} deg")
    print(f"next: python -m tracking.run --object {args.out} ...  (or --model {args.out})")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
