"""tracking.train on several ranks: the batch norm over the global batch and DistributedDataParallel give the
gradient of one process (float64, two gloo processes); each rank takes its own shards and together they take the
single process's batch; torchrun with 2 CPU ranks gives the loss of one process for the same seed and global
batch, and each world size resumes the other's checkpoint."""

from __future__ import annotations

import csv
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from qgait.errors import InputError
from synth_data.training.shards import write_npz
from tracking import distributed
from tracking.distributed import Dist, ShardSplit, global_batch_norm, local_loss

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tiny_net() -> nn.Module:
    torch.manual_seed(3)
    return nn.Sequential(nn.Conv2d(2, 3, 3, padding=1), nn.BatchNorm2d(3), nn.ReLU(), nn.Flatten(),
                         nn.Linear(3 * 4 * 4, 6)).double()


def batch() -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(5)
    return torch.randn(6, 2, 4, 4, generator=g, dtype=torch.float64), torch.randn(6, 6, generator=g,
                                                                                  dtype=torch.float64)


def split_loss(out: torch.Tensor, y: torch.Tensor, n: int, dist: Dist) -> torch.Tensor:
    """The trainer's loss on a net with two 3-vector heads: the first and last three outputs."""
    return local_loss(out[:, :3], y[:, :3], out[:, 3:], y[:, 3:], n, dist)


def _rank(rank: int, port: int, shares: list[tuple[int, int]], result: str) -> None:
    """One rank: for each split of the global batch (rank 0's pairs, rank 1's), a DDP step's gradients."""
    import torch.distributed as td

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE="2", RANK=str(rank),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    dist = distributed.from_env()
    distributed.init(dist)
    x, y = batch()
    found = []
    for first in shares:
        mine = slice(0, first[0]) if rank == 0 else slice(first[0], first[0] + first[1])
        module = distributed.wrap(tiny_net(), dist)
        loss = split_loss(module(x[mine]), y[mine], len(x), dist)
        loss.backward()
        net = module.module
        found.append({"loss": distributed.all_reduce(dist, loss.item()) / dist.world,
                      "grads": [p.grad.clone() for p in net.parameters()],
                      "running": [net[1].running_mean.clone(), net[1].running_var.clone()]})
    td.barrier()
    if rank == 0:
        torch.save(found, result)
    distributed.shutdown(dist)


@pytest.mark.timeout(180)
def test_global_batch_norm_and_ddp_give_the_gradient_of_one_process(tmp_path):
    # the reference: one process, plain nn.BatchNorm2d, the mean loss over the whole batch of 6
    x, y = batch()
    net = tiny_net()
    out = net(x)
    loss = ((out[:, :3] - y[:, :3]) ** 2).mean() + ((out[:, 3:] - y[:, 3:]) ** 2).mean()
    loss.backward()
    want = [p.grad for p in net.parameters()]
    shares = [(3, 3), (4, 2), (6, 0)]  # equal shares, unequal ones, and a rank with no pair of the batch
    torch.multiprocessing.spawn(_rank, args=(free_port(), shares, str(tmp_path / "r.pt")), nprocs=2, join=True)
    for found in torch.load(tmp_path / "r.pt"):
        assert found["loss"] == pytest.approx(loss.item(), rel=1e-12)
        for g, w in zip(found["grads"], want, strict=True):
            torch.testing.assert_close(g, w, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(found["running"][0], net[1].running_mean, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(found["running"][1], net[1].running_var, rtol=1e-10, atol=1e-12)


def test_global_batch_norm_keeps_the_state_dict_and_parameter_order():
    plain = tiny_net()
    converted = global_batch_norm(tiny_net())
    assert type(converted[1]).__name__ == "GlobalBatchNorm2d"
    assert list(plain.state_dict()) == list(converted.state_dict())
    for a, b in zip(plain.state_dict().values(), converted.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    converted.eval()  # in eval mode it is a plain batch norm (no process group needed)
    x, _ = batch()
    plain.eval()
    assert torch.equal(plain(x), converted(x))


def test_ranks_hold_their_own_shards_and_together_take_the_one_process_batch(tmp_path):
    # 5 shards of 4 pairs and one of 2: "d_t" holds each pair's global index
    n, size = 22, 4
    names = [f"shard_{k:05d}.npz" for k in range(-(-n // size))]
    for k, name in enumerate(names):
        idx = np.arange(k * size, min((k + 1) * size, n))
        write_npz(tmp_path / name, {"d_t": idx.astype(np.float32)[:, None].repeat(3, 1)})
    meta = {"shard_size": size, "n_pairs": n, "shards": names}
    n_val, global_batch = 3, 16
    one = ShardSplit(tmp_path, meta, n_val, global_batch, Dist())
    want = one.batch(np.random.default_rng([0, 99, 0]))["d_t"][:, 0]
    assert np.array_equal(want, n_val + np.random.default_rng([0, 99, 0]).integers(0, n - n_val, global_batch))
    for world in (2, 3):
        ranks = [ShardSplit(tmp_path, meta, n_val, global_batch, Dist(rank=r, world=world, backend="gloo"))
                 for r in range(world)]
        for r, split in enumerate(ranks):  # a rank's memory holds its own shards only
            held = np.unique(split.arrays["d_t"][:, 0] // size).astype(int)
            assert held.tolist() == list(range(r, len(names), world))
        got = np.concatenate([s.batch(np.random.default_rng([0, 99, 0]))["d_t"][:, 0] for s in ranks])
        assert sorted(got) == sorted(want)


def test_from_env_reads_torchruns_variables_and_one_process_is_the_default():
    assert distributed.from_env({}) == distributed.SINGLE
    assert distributed.from_env({"WORLD_SIZE": "1", "RANK": "0"}).backend is None
    d = distributed.from_env({"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1", "QGAIT_DIST_BACKEND": "gloo"})
    assert (d.rank, d.world, d.local_rank, d.backend, d.main) == (3, 4, 1, "gloo", False)


def test_a_global_batch_that_does_not_divide_among_the_ranks_is_refused():
    with pytest.raises(InputError, match="does not divide among 3 ranks"):
        distributed.check_batch(8, Dist(rank=0, world=3, backend="gloo"))
    distributed.check_batch(9, Dist(rank=0, world=3, backend="gloo"))


# ------------------------------------------------------------------------------------- torchrun, end to end

TRAIN = ["--mesh", "cube", "--steps", "3", "--batch", "8", "--lr", "1e-4", "--threads", "1", "--quiet"]
"""A tiny run. The learning rate is small because Adam's first steps turn rounding-level gradients into steps of
the learning rate's size: with it, two world sizes stay within float32 rounding of each other for several steps."""


def run(args: list[str], ranks: int) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    launcher = [] if ranks == 1 else ["-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
                                      str(ranks)]
    result = subprocess.run([sys.executable, *launcher, "-m", "tracking.train", *TRAIN, *args], cwd=ROOT, env=env,
                            capture_output=True, text=True, timeout=400)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


def log(folder: Path) -> list[dict]:
    with open(folder / "train_log.csv", newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    from synth_data.objects.mesh import load_model
    from synth_data.training.dataset import DatasetSpec, generate
    from synth_data.training.pairs import PairConfig

    out = tmp_path_factory.mktemp("pairs") / "cube"
    generate(load_model("cube"), out, DatasetSpec(n_pairs=12, seed=0, shard_size=2, cfg=PairConfig(crop_px=64)),
             workers=1, progress=False)
    return out


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_torchrun_two_ranks_give_the_loss_of_one_and_resume_across_world_sizes(shards, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    run(["--data", str(shards), "--epochs", "1", "--out", str(one)], ranks=1)
    run(["--data", str(shards), "--epochs", "1", "--out", str(two)], ranks=2)
    a, b = log(one)[0], log(two)[0]
    for key in ("train_loss", "val_loss", "val_trans_mm", "val_rot_deg"):
        assert b[key] == pytest.approx(a[key], rel=1e-4), key
    card = json.loads((two / "card.json").read_text())
    assert card["training"]["world_size"] == 2 and card["training"]["batch"] == 8
    assert json.loads((one / "card.json").read_text())["training"]["world_size"] == 1
    assert json.loads((two / "train_config.json").read_text())["world_size"] == 2
    w1 = torch.load(one / "checkpoint.pt", weights_only=False)["net"]
    w2 = torch.load(two / "checkpoint.pt", weights_only=False)["net"]
    for k in w1:
        torch.testing.assert_close(w2[k].float(), w1[k].float(), rtol=1e-3, atol=1e-5)

    # each world size resumes the other's checkpoint for a second epoch, and they agree again
    one_then_two, two_then_one = tmp_path / "one_then_two", tmp_path / "two_then_one"
    shutil.copytree(one, one_then_two)
    shutil.copytree(two, two_then_one)
    run(["--data", str(shards), "--epochs", "2", "--resume", "--out", str(one_then_two)], ranks=2)
    run(["--data", str(shards), "--epochs", "2", "--resume", "--out", str(two_then_one)], ranks=1)
    x, y = log(one_then_two), log(two_then_one)
    assert [r["epoch"] for r in x] == [r["epoch"] for r in y] == [1, 2]
    assert x[0] == log(one)[0] and y[0] == log(two)[0]  # the first epoch's row is the checkpoint's
    for key in ("train_loss", "val_loss"):
        assert x[1][key] == pytest.approx(y[1][key], rel=1e-4), key
    assert json.loads((one_then_two / "card.json").read_text())["training"]["world_size"] == 2
    assert json.loads((two_then_one / "card.json").read_text())["training"]["world_size"] == 1


def _fly_rank(rank: int, port: int, out: str) -> None:
    """One rank of a tiny on-the-fly run (small chunks and validation set, which the CLI does not expose)."""
    from synth_data.objects.mesh import load_model
    from synth_data.training.pairs import PairConfig
    from tracking.runtime.network import NetConfig
    from tracking.train import TrainConfig, train

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE="2", RANK=str(rank),
                      LOCAL_RANK=str(rank), QGAIT_DIST_BACKEND="gloo")
    dist = distributed.from_env()
    distributed.init(dist)
    net_cfg = NetConfig()
    pair_cfg = PairConfig(crop_px=net_cfg.crop_px, max_translation_m=net_cfg.max_translation_m,
                          max_rotation_deg=float(np.degrees(net_cfg.max_rotation_rad)))
    cfg = TrainConfig(epochs=1, steps_per_epoch=2, batch=4, chunk_pairs=2, buffer_chunks=4, val_pairs=2, workers=1)
    try:
        train(load_model("cube"), Path(out), cfg, net_cfg, pair_cfg,
              {"units_flag": None, "scale_flag": None, "size_flag": None}, progress=False, dist=dist)
    finally:
        distributed.shutdown(dist)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_on_the_fly_each_rank_renders_its_own_chunks(tmp_path):
    out = tmp_path / "fly"
    torch.multiprocessing.spawn(_fly_rank, args=(free_port(), str(out)), nprocs=2, join=True)
    card = json.loads((out / "card.json").read_text())
    assert card["training"]["world_size"] == 2 and card["training"]["batch"] == 4
    # rank 1 renders the chunks 1, 3, 5, ...: after its first, one past the highest index taken is at least 2
    assert torch.load(out / "checkpoint.pt", weights_only=False)["next_chunk"] >= 2
