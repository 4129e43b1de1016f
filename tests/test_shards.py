"""The shard writer (training.shards.write_npz): a plain zip that numpy, zipfile and unzip read, the same bytes
for the same arrays, deflated where asked, and ZIP64 through zipfile when an entry is too large."""

import hashlib
import json
import zipfile

import numpy as np
import pytest

from qgait.errors import InputError
from synth_data.objects import procedural
from synth_data.training import shards
from synth_data.training.dataset import DatasetSpec, generate
from synth_data.training.pairs import DRAWS, PairConfig


def _arrays() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"noisy": rng.integers(0, 256, (20, 16, 16, 3), dtype=np.uint8), "zeros": np.zeros((20, 32, 32), np.uint16),
            "small": rng.random((20, 3)).astype(np.float32), "count": np.int32(7),
            "strided": np.arange(60, dtype=np.float64).reshape(6, 10)[:, ::2]}


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_shard_is_a_valid_zip_that_reads_back_exactly(tmp_path):
    arrays = _arrays()
    path = tmp_path / "s.npz"
    shards.write_npz(path, arrays, level=1, stored=frozenset({"noisy"}))
    with zipfile.ZipFile(path) as zf:
        assert zf.testzip() is None  # every entry's CRC checks out
        info = {i.filename: i for i in zf.infolist()}
    assert sorted(info) == sorted(f"{k}.npy" for k in arrays)
    assert info["noisy.npy"].compress_type == zipfile.ZIP_STORED
    assert info["zeros.npy"].compress_type == zipfile.ZIP_DEFLATED
    assert info["zeros.npy"].compress_size < info["zeros.npy"].file_size / 50
    assert all(i.date_time == (1980, 1, 1, 0, 0, 0) for i in info.values())
    back = shards.read_npz(path)
    for k, v in arrays.items():
        assert back[k].dtype == np.asarray(v).dtype and back[k].shape == np.shape(v) and np.array_equal(back[k], v)
    shards.write_npz(tmp_path / "t.npz", arrays, level=1, stored=frozenset({"noisy"}))
    assert _sha(path) == _sha(tmp_path / "t.npz")
    assert not list(tmp_path.glob("*.partial"))


def test_uncompressed_and_zip64_shards_read_back_the_same_arrays(tmp_path, monkeypatch):
    arrays = _arrays()
    shards.write_npz(tmp_path / "plain.npz", arrays, compress=False)
    with zipfile.ZipFile(tmp_path / "plain.npz") as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_STORED}
    monkeypatch.setattr(shards, "_ZIP32_LIMIT", 1000)  # as if the entries were over 4 GB: zipfile writes ZIP64
    shards.write_npz(tmp_path / "big.npz", arrays, level=1)
    with zipfile.ZipFile(tmp_path / "big.npz") as zf:
        assert zf.testzip() is None
    monkeypatch.undo()
    shards.write_npz(tmp_path / "named.npz", {"d\u00e9p\u00f4t": arrays["small"]})  # a non-ASCII name: zipfile
    assert np.array_equal(shards.read_npz(tmp_path / "named.npz")["d\u00e9p\u00f4t"], arrays["small"])
    for name in ("plain.npz", "big.npz"):
        back = shards.read_npz(tmp_path / name)
        assert all(np.array_equal(back[k], v) for k, v in arrays.items())


@pytest.mark.timeout(60)
def test_a_folder_begun_by_another_version_of_the_draws_is_not_completed(tmp_path):
    cube = procedural.make_cube()
    spec = DatasetSpec(n_pairs=2, seed=1, shard_size=1, cfg=PairConfig(crop_px=16))
    meta = generate(cube, tmp_path, spec, workers=1, progress=False)
    assert meta["draws"] == DRAWS and meta["shard_storage"]["stored"] == ["obs_rgb"]
    assert meta["shard_storage"]["deflate"] == shards.DEFLATE.split()[0]
    old = json.loads((tmp_path / "metadata.json").read_text())
    del old["draws"]  # as a folder of sessions 1-3 has it
    (tmp_path / "metadata.json").write_text(json.dumps(old))
    (tmp_path / "shard_00001.npz").unlink()
    with pytest.raises(InputError, match="version of the pair draws"):
        generate(cube, tmp_path, spec, workers=1, progress=False)
    assert not (tmp_path / "shard_00001.npz").exists()
