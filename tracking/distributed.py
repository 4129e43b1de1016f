"""Training on several processes (torchrun): the process group, a batch norm over the global batch, and the pairs
each rank holds.

    torchrun --nproc-per-node 2 -m tracking.train --mesh cube --data data/cube --out models/cube
    torchrun --nnodes 2 --node-rank R --master-addr HOST --nproc-per-node 8 -m tracking.train --mesh cube ...

torchrun starts one process a rank and tells each its place through the environment (RANK, WORLD_SIZE,
LOCAL_RANK, MASTER_ADDR, MASTER_PORT); without it (WORLD_SIZE unset or 1) training runs in one process exactly as
before. Ranks talk through gloo on CPUs and nccl on GPUs (one GPU a rank). The model is wrapped in
DistributedDataParallel, which averages the gradients of the ranks; for that average to be the gradient of the
global batch, every rank's loss is its share of the global batch's mean, and the network's batch norms take their
statistics over the global batch (:class:`GlobalBatchNorm2d`: nn.SyncBatchNorm runs only on GPUs). One optimizer
step is then the single-process step on the same pairs, up to floating-point rounding, whatever the number of
ranks, so a checkpoint of one world size resumes under another.

Which pairs each rank takes:
- ``--data``: rank r holds shards r, r + W, r + 2W, ... of the set (W ranks), so a rank's memory holds 1/W of it.
  Every rank draws the global batch's pair indices from the same stream as the single process and trains on those
  that lie in its shards: the global batch is the single process's batch, and a rank's share is batch/W pairs on
  average (binomially spread: a few pairs either way at batch 64).
- on the fly: rank r renders the chunks r, r + W, r + 2W, ... of the chunk stream (each seeded by its index, as
  in one process) and draws exactly batch/W pairs a step from its own replay buffer with its own generator.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from qgait.errors import InputError


@dataclass(frozen=True)
class Dist:
    """This process's place among the ranks of a run (one rank, rank 0, when not run by torchrun)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    backend: str | None = None  # None: no process group (one process)

    @property
    def main(self) -> bool:
        """Whether this rank writes the outputs."""
        return self.rank == 0

    @property
    def device(self) -> torch.device:
        """Where this rank's network and batches live."""
        return torch.device(f"cuda:{self.local_rank}") if self.backend == "nccl" else torch.device("cpu")


SINGLE = Dist()
"""A run of one process."""


def from_env(env: dict[str, str] | None = None, device: str = "auto") -> Dist:
    """The rank and world size torchrun put in the environment (one rank when it did not). Ranks run on nccl, one
    GPU a rank, where CUDA is there and ``device`` (tracking.train's --device) is not ``cpu``, else on gloo; the
    environment variable QGAIT_DIST_BACKEND overrides the choice."""
    env = os.environ if env is None else env
    try:
        world = int(env.get("WORLD_SIZE", "1"))
        rank, local_rank = int(env.get("RANK", "0")), int(env.get("LOCAL_RANK", "0"))
    except ValueError:
        raise InputError("WORLD_SIZE, RANK and LOCAL_RANK must be integers (as torchrun sets them)") from None
    if world <= 1:
        return SINGLE
    backend = env.get("QGAIT_DIST_BACKEND") or ("nccl" if device != "cpu" and torch.cuda.is_available() else "gloo")
    return Dist(rank=rank, world=world, local_rank=local_rank, backend=backend)


def init(dist: Dist) -> None:
    """Join the process group of a run of several ranks (nothing for one)."""
    if dist.backend is None:
        return
    import torch.distributed as td

    if dist.backend == "nccl":
        torch.cuda.set_device(dist.local_rank)
    td.init_process_group(dist.backend)


def shutdown(dist: Dist) -> None:
    """Leave the process group."""
    import torch.distributed as td

    if dist.backend is not None and td.is_initialized():
        td.destroy_process_group()


def broadcast(dist: Dist, value: object) -> object:
    """Rank 0's ``value`` on every rank (any picklable object)."""
    if dist.backend is None:
        return value
    import torch.distributed as td

    box = [value]
    td.broadcast_object_list(box, src=0)
    return box[0]


def first_error(dist: Dist, message: str | None) -> str | None:
    """The first of the ranks' error messages (None where a rank found none), the same on every rank, so that all
    ranks stop together when one of them finds bad input (a corrupt shard it alone reads) instead of the others
    waiting for it."""
    if dist.backend is None:
        return message
    import torch.distributed as td

    found: list[str | None] = [None] * dist.world
    td.all_gather_object(found, message)
    return next((m for m in found if m is not None), None)


def all_reduce(dist: Dist, value: float, op: str = "sum") -> float:
    """``value`` summed (``op`` "sum") or maximized ("max") over the ranks."""
    if dist.backend is None:
        return value
    import torch.distributed as td

    t = torch.tensor([value], dtype=torch.float64, device=dist.device)
    td.all_reduce(t, op=td.ReduceOp.SUM if op == "sum" else td.ReduceOp.MAX)
    return float(t.item())


def check_batch(batch: int, dist: Dist) -> None:
    """Raise InputError unless the global batch divides among the ranks."""
    if batch % dist.world:
        raise InputError(f"--batch {batch} does not divide among {dist.world} ranks; give a multiple of "
                         f"{dist.world} (the batch is the global batch, shared by the ranks)")


# ---------------------------------------------------------------------------------------------- model

class _SumOverRanks(torch.autograd.Function):
    """A tensor summed over the ranks of a group; the gradient of each rank's input is the sum of the ranks'
    gradients of the output (every rank's loss depends on every rank's input)."""

    @staticmethod
    def forward(ctx, tensor: torch.Tensor, group: object) -> torch.Tensor:
        import torch.distributed as td

        ctx.group = group
        total = tensor.clone()
        td.all_reduce(total, group=group)
        return total

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        import torch.distributed as td

        total = grad.clone()
        td.all_reduce(total, group=ctx.group)
        return total, None


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """nn.BatchNorm2d whose training statistics are those of the global batch, over all ranks of ``group``
    (two all-reduces a forward: the sums, then the squared deviations; autograd carries their gradients across
    the ranks). Same parameters, buffers and state-dict keys as nn.BatchNorm2d; in eval mode it is one."""

    group = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalize ``x`` (N, C, H, W) by the global batch's per-channel mean and variance."""
        if not self.training:
            return super().forward(x)
        c = x.shape[1]
        shape = (1, c, 1, 1)
        sums = _SumOverRanks.apply(torch.cat([x.sum((0, 2, 3)), x.new_full((1,), x.numel() / c)]), self.group)
        n = sums[c].detach()
        mean = sums[:c] / n
        dev = x - mean.view(shape)
        var = _SumOverRanks.apply((dev * dev).sum((0, 2, 3)), self.group) / n
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                f = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
                self.running_mean.mul_(1 - f).add_(mean.detach(), alpha=f)
                self.running_var.mul_(1 - f).add_(var.detach() * (n / max(float(n) - 1, 1.0)), alpha=f)
        y = dev * torch.rsqrt(var + self.eps).view(shape)
        return y * self.weight.view(shape) + self.bias.view(shape) if self.affine else y


def global_batch_norm(module: nn.Module, group: object = None) -> nn.Module:
    """``module`` with each nn.BatchNorm2d replaced, in place and in its position, by a GlobalBatchNorm2d holding
    the same values (before an optimizer is made: the parameters are new tensors, in the same order)."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d) and not isinstance(child, GlobalBatchNorm2d):
            like = next(t for t in child.state_dict().values() if t.is_floating_point())
            new = GlobalBatchNorm2d(child.num_features, child.eps, child.momentum, child.affine,
                                    child.track_running_stats, device=like.device, dtype=like.dtype)
            new.load_state_dict(child.state_dict())
            new.group = group
            setattr(module, name, new)
        else:
            global_batch_norm(child, group)
    return module


def wrap(net: nn.Module, dist: Dist) -> nn.Module:
    """The module to train: ``net`` itself in one process; on several ranks ``net`` moved to this rank's device,
    with global batch norms, inside DistributedDataParallel (whose start copies rank 0's weights to all)."""
    if dist.backend is None:
        return net
    import torch.distributed as td
    from torch.nn.parallel import DistributedDataParallel

    global_batch_norm(net, td.new_group())
    net.to(dist.device)
    ids = [dist.local_rank] if dist.device.type == "cuda" else None
    return DistributedDataParallel(net, device_ids=ids)


def local_loss(pt: torch.Tensor, t: torch.Tensor, pr: torch.Tensor, r: torch.Tensor, global_batch: int,
               dist: Dist) -> torch.Tensor:
    """This rank's share of the global batch's loss, scaled so that DistributedDataParallel's average of the
    ranks' gradients is the gradient of the global mean squared error (translation plus rotation)."""
    per_pair = pt.shape[1]
    return (((pt - t) ** 2).sum() + ((pr - r) ** 2).sum()) * (dist.world / (per_pair * global_batch))


# ----------------------------------------------------------------------------------------------- data

def owned_shards(n_shards: int, dist: Dist) -> list[int]:
    """Indices of the shards rank ``dist.rank`` holds: every W-th, starting at its rank."""
    return list(range(dist.rank, n_shards, dist.world))


class ShardSplit:
    """The training pairs of a shard data set as one rank of several sees them: it holds its own shards and takes,
    of each global batch drawn as the single process draws it, the pairs that lie in them."""

    def __init__(self, folder: Path, meta: dict, n_val: int, batch: int, dist: Dist):
        from synth_data.training.dataset import read_shard

        self.dist, self.batch_size, self.n_val = dist, batch, n_val
        self.size, self.n = int(meta["shard_size"]), int(meta["n_pairs"])
        self.next_chunk = 0  # (no chunks are rendered; kept for the trainer's log)
        sizes = [min(self.size, self.n - k * self.size) for k in range(len(meta["shards"]))]
        parts = []
        for k in owned_shards(len(meta["shards"]), dist):
            path = folder / meta["shards"][k]
            part = read_shard(folder, meta["shards"][k], meta)  # checked against the metadata's sha256
            if len(part["d_t"]) != sizes[k]:
                raise InputError(f"{path}: holds {len(part['d_t'])} pairs, the metadata says {sizes[k]}; "
                                 "render the data set again")
            parts.append(part)
        if not parts:
            raise InputError(f"{folder}: {len(meta['shards'])} shards for {dist.world} ranks; every rank needs one: "
                             "render with a smaller --shard-size or run fewer ranks")
        self.arrays = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}

    def batch(self, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """This rank's pairs of the next global batch (drawn from ``rng``, the same stream on every rank)."""
        g = self.n_val + rng.integers(0, self.n - self.n_val, self.batch_size)
        shard = g // self.size
        mine = g[shard % self.dist.world == self.dist.rank]
        local = (mine // self.size // self.dist.world) * self.size + mine % self.size
        return {k: v[local] for k, v in self.arrays.items()}

    def close(self) -> None:
        """Nothing runs in the background."""


def load_validation(folder: Path, meta: dict, n_val: int) -> dict[str, np.ndarray]:
    """The first ``n_val`` pairs of a shard data set (the held-out pairs), reading (and checking, as
    synth_data.training.dataset.read_shard does) only the shards they lie in."""
    from synth_data.training.dataset import read_shard

    size = int(meta["shard_size"])
    parts = [read_shard(folder, name, meta) for name in meta["shards"][:-(-n_val // size)]]
    return {k: np.concatenate([p[k] for p in parts])[:n_val] for k in parts[0]}
