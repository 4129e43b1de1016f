"""render.py --ray: shards rendered as Ray tasks are byte for byte the local pool's; a set is resumed (written
shards skipped) and completed when a task's worker dies; on a store that is not a local disk (memory:// standing
in for s3:// and the like) every file arrives whole and metadata.json comes last; without Ray, --ray is one
error line."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from qgait.errors import InputError, run_cli
from qgait.validate import sha256_file
from synth_data.objects.mesh import load_model
from synth_data.render import main
from synth_data.training.dataset import META_NAME, PENDING_NAME, DatasetSpec, generate, iter_pairs
from synth_data.training.pairs import PairConfig
from synth_data.training.ray_render import FAULT_ENV, Store, begin, finish, record, render_shard

ROOT = Path(__file__).resolve().parents[1]
SPEC = DatasetSpec(n_pairs=10, seed=3, shard_size=4, cfg=PairConfig(crop_px=32))
FLAGS = ["--mesh", "cube", "--pairs", "10", "--shard-size", "4", "--crop", "32", "--seed", "3", "--quiet"]


def files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.fixture
def ray():
    """The ray module (the test is skipped without it); listed first, before fixtures that take time."""
    return pytest.importorskip("ray", reason="Ray not installed: pip install 'qgait[cluster]'")


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The set as the local pool of 2 workers makes it."""
    out = tmp_path_factory.mktemp("pool") / "cube"
    generate(load_model("cube"), out, SPEC, workers=2, progress=False)
    assert sorted(p.name for p in out.iterdir()) == [META_NAME, "shard_00000.npz", "shard_00001.npz",
                                                      "shard_00002.npz"]
    return out


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_ray_local_is_byte_identical_to_the_local_pool(ray, reference, tmp_path):
    out = tmp_path / "ray"
    r = subprocess.run([sys.executable, "synth_data/render.py", *FLAGS, "--workers", "2", "--ray", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=500)
    assert r.returncode == 0, r.stderr[-3000:]
    assert files(out) == files(reference)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_task_whose_worker_dies_is_retried_and_a_resumed_set_completes(ray, reference, tmp_path, monkeypatch):
    from synth_data.training.ray_render import generate_ray

    # an interrupted run: one shard written, the settings pending, a temporary file of a stopped writer
    out = tmp_path / "resumed"
    out.mkdir()
    shutil.copy(reference / "shard_00001.npz", out)
    (out / PENDING_NAME).write_bytes((reference / META_NAME).read_bytes())
    (out / ".shard_00002.npz.abc.tmp.npz").write_bytes(b"half")
    kept = (out / "shard_00001.npz").stat().st_ino
    marker = tmp_path / "died"
    monkeypatch.setenv(FAULT_ENV, str(marker))
    generate_ray(load_model("cube"), out.as_uri(), SPEC, workers=2, progress=False)  # a file:// URL
    assert marker.exists()  # the first task's worker process ended without writing; Ray ran the task again
    assert (out / "shard_00001.npz").stat().st_ino == kept  # the written shard was not made again
    assert files(out) == files(reference)


def test_on_a_remote_store_files_arrive_whole_and_metadata_comes_last(tmp_path):
    pytest.importorskip("fsspec")
    cube = load_model("cube")
    spec = DatasetSpec(n_pairs=3, seed=1, shard_size=2, cfg=PairConfig(crop_px=16))
    local = tmp_path / "local"
    generate(cube, local, spec, workers=1, progress=False)
    url = f"memory://qgait-test-{os.getpid()}/cube"
    store = Store(url)
    try:
        meta, jobs = begin(store, cube, spec)
        assert [j[0] for j in jobs] == [0, 1] and store.names() == {PENDING_NAME}
        render_shard(url, *jobs[0], cube, spec.cfg, spec.seed)  # a run stopped before it recorded the hash
        assert store.names() == {PENDING_NAME, "shard_00000.npz"}  # no metadata.json: not a whole set yet
        store.fs.pipe_file(f"{store.root}/.shard_00001.npz.dead.tmp", b"half")  # a stopped upload
        meta, jobs = begin(store, cube, spec)  # a rerun: only the missing shard, the stale temporary gone
        assert [j[0] for j in jobs] == [1] and ".shard_00001.npz.dead.tmp" not in store.names()
        assert meta["shard_sha256"] == {"shard_00000.npz": sha256_file(local / "shard_00000.npz")}  # read whole
        size, digest = render_shard(url, *jobs[0], cube, spec.cfg, spec.seed)
        record(store, meta, jobs[0][2], digest)
        pending = json.loads(store.read_text(PENDING_NAME))  # the pending record holds the hashes so far
        assert pending["shard_sha256"] == {n: sha256_file(local / n) for n in pending["shards"]}
        finish(store, meta)
        assert store.names() == set(files(local))
        for name, data in files(local).items():
            assert store.fs.cat_file(f"{store.root}/{name}") == data, name
        with pytest.raises(InputError, match="other settings"):
            begin(store, cube, DatasetSpec(n_pairs=3, seed=2, shard_size=2, cfg=PairConfig(crop_px=16)))
    finally:
        store.fs.rm(store.root, recursive=True)


def test_a_set_still_being_rendered_is_not_taken_for_a_whole_one(tmp_path):
    cube = load_model("cube")
    spec = DatasetSpec(n_pairs=3, seed=1, shard_size=2, cfg=PairConfig(crop_px=16))
    store = Store(tmp_path / "begun")
    begin(store, cube, spec)
    with pytest.raises(InputError, match="still being rendered"):
        next(iter_pairs(tmp_path / "begun"))
    # the local pool completes it only with the same settings
    with pytest.raises(InputError, match="other settings"):
        generate(cube, tmp_path / "begun", DatasetSpec(n_pairs=4, seed=1, shard_size=2, cfg=spec.cfg),
                 progress=False)
    assert (tmp_path / "begun" / PENDING_NAME).exists() and not (tmp_path / "begun" / META_NAME).exists()


def test_ray_flag_without_ray_installed_is_one_error_line_and_exit_2(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    out = tmp_path / "none"
    assert run_cli(main, [*FLAGS, "--ray", "--out", str(out)]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("error: --ray needs Ray") and "pip install 'qgait[cluster]'" in err[0]
    assert not out.exists()


def test_a_url_without_ray_is_refused(tmp_path, capsys):
    assert run_cli(main, [*FLAGS, "--out", "memory://nowhere/cube"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --out memory://nowhere/cube: a URL is for --pairs with --ray")



def test_a_resumed_ray_set_checks_its_shards_against_the_pending_hashes(tmp_path, capsys):
    pytest.importorskip("fsspec")
    cube = load_model("cube")
    spec = DatasetSpec(n_pairs=3, seed=1, shard_size=2, cfg=PairConfig(crop_px=16))
    store = Store(tmp_path / "begun")
    meta, jobs = begin(store, cube, spec)
    for job in jobs:
        record(store, meta, job[2], render_shard(store.address, *job, cube, spec.cfg, spec.seed)[1])
    good = (tmp_path / "begun" / "shard_00001.npz").read_bytes()
    (tmp_path / "begun" / "shard_00001.npz").write_bytes(good[:-10])  # truncated after its hash was recorded
    meta, jobs = begin(store, cube, spec)
    assert [j[2] for j in jobs] == ["shard_00001.npz"] and "shard_00001.npz: corrupt or truncated" in \
        capsys.readouterr().err
    assert not (tmp_path / "begun" / "shard_00001.npz").exists()
    record(store, meta, jobs[0][2], render_shard(store.address, *jobs[0], cube, spec.cfg, spec.seed)[1])
    finish(store, meta)
    assert (tmp_path / "begun" / "shard_00001.npz").read_bytes() == good
    assert [len(s["d_t"]) for s in iter_pairs(tmp_path / "begun")] == [2, 1]  # read_shard checks the hashes
    assert not (tmp_path / "begun" / PENDING_NAME).exists()


def test_the_standard_set_goes_to_a_local_folder_even_with_ray(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("QGAIT_STANDARD_PAIRS", "4")
    assert run_cli(main, ["--mesh", "cube", "--ray", "--out", "memory://nowhere/cube"]) == 2  # its preview is local
    assert capsys.readouterr().err.startswith("error: --out memory://nowhere/cube: a URL is for --pairs with --ray")
    assert not (tmp_path / "data").exists()
