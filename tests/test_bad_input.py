"""Bad input and interrupted runs, every CLI: one ``error:`` line naming the file or value, exit code 2, and the
output folder exactly as it was (issue 18).

Each row of ``CASES`` is one careless or unlucky command: the CLI, its arguments (built from the fixtures' small
files), the folder the run must leave untouched, and the words its one line must hold (the file or value, and
what to do). ``test_refused`` runs every row in-process through ``qgait.errors.run_cli`` and checks, besides the
exit code and the one line, that the watched folder's files (names and bytes) are the same after the run as
before it (or that it still does not exist). The cases the table cannot hold (interrupted runs, checksums on
resume, the stream that fails mid-way, file permissions, worker tracebacks) follow it as plain tests. The
numbers in the test ids are the cases of issue 18.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from qgait.errors import run_cli
from qgait.io import write_json

ROOT = Path(__file__).resolve().parents[1]
PROC = Path("/proc/qgait_no_such_dir/out")
"""An output folder no process can create (FileNotFoundError below /proc, even for root)."""


# ------------------------------------------------------------------------------------------------ helpers

def snapshot(folder: Path) -> dict[str, bytes] | None:
    """Every file under ``folder`` by relative path with its bytes (None when the folder does not exist)."""
    if not folder.exists():
        return None
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def error_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.strip()]


def assert_one_error_line(err: str, words: tuple[str, ...]) -> str:
    lines = error_lines(err)
    assert len(lines) == 1, lines
    assert lines[0].startswith("error: "), lines
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def cli(name: str) -> Callable:
    """A CLI's main by short name, imported when the case runs (so collecting the table is cheap)."""
    import importlib

    module = {"render": "synth_data.render", "train": "tracking.train", "run": "tracking.run",
              "evaluate": "tracking.evaluate", "benchmark": "tracking.benchmark", "demo": "control.demo",
              "bench": "control.bench", "plots": "control.plots", "recording": "tracking.recording",
              "modelq": "hand.modelq.__main__", "emulator": "hand.emulator.bus"}[name]
    return importlib.import_module(module).main


def tri_obj(extent: float) -> str:
    """A one-triangle OBJ whose largest extent is ``extent`` in the file's units."""
    return f"v 0 0 0\nv {extent} 0 0\nv 0 {extent / 2} 0\nf 1 2 3\n"


def pose_text(T: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v:.17g}" for v in row) for row in T) + "\n"


# ------------------------------------------------------------------------------------------------ fixtures

@dataclass
class Ctx:
    """The small files the cases point at."""

    root: Path
    scene: Path
    model: Path
    pairs: Path
    out: Path  # a folder that exists and holds a file (so "unchanged" means something)

    def f(self, name: str) -> str:
        return str(self.root / name)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """A 3-frame cube sequence (a BOP dataset, scene test/000001)."""
    from synth_data.bop.sequence import generate_sequence
    from synth_data.objects.mesh import load_model
    from synth_data.scene.motion import SequenceConfig

    out = tmp_path_factory.mktemp("badinput_scene") / "cube"
    generate_sequence(load_model("cube"), out, SequenceConfig(n_frames=3), seed=3, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def pairs(tmp_path_factory) -> Path:
    """A 6-pair cube data set in two shards (32 px crops)."""
    from synth_data.objects.mesh import load_model
    from synth_data.training.dataset import DatasetSpec, generate
    from synth_data.training.pairs import PairConfig

    out = tmp_path_factory.mktemp("badinput_pairs") / "cube"
    generate(load_model("cube"), out, DatasetSpec(n_pairs=6, seed=1, shard_size=3, cfg=PairConfig(crop_px=32)),
             workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def ctx(tmp_path_factory, scene, pairs, model_dir) -> Ctx:
    root = tmp_path_factory.mktemp("badinput_files")
    out = root / "existing_out"
    out.mkdir()
    (out / "keep.txt").write_text("an earlier result\n")
    T = np.eye(4)
    T[2, 3] = 0.4
    mm = T.copy()
    mm[:3, 3] = [12.0, -30.0, 415.0]  # a translation in millimetres: 416 m away if read as metres
    reflection = T.copy()
    reflection[0, 0] = -1.0
    scaled = T.copy()
    scaled[0, 0] = 2.0
    nan = T.copy()
    nan[1, 3] = np.nan
    files = {
        "empty.obj": b"", "junk.obj": bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)),
        "nan.obj": b"v nan 0 0\nv 0.05 0 0\nv 0 0.05 0\nf 1 2 3\n",
        "huge_m.obj": tri_obj(10_000.0).encode(),  # 10 km in metres
        "mm50.obj": tri_obj(50.0).encode(),  # a 50 mm object in a millimetre file
        "cube5cm.obj": tri_obj(0.05).encode(),
        "pose_mm.txt": pose_text(mm).encode(), "pose_reflection.txt": pose_text(reflection).encode(),
        "pose_scaled.txt": pose_text(scaled).encode(), "pose_nan.txt": pose_text(nan).encode(),
        "pose_3.txt": b"1 2 3\n", "pose_junk.txt": b"\x00\xff\xfe junk", "a_file": b"not a folder\n",
        "bad.toml": b"[demo\nseed = 1\n", "weights_junk.pt": bytes(range(256)) * 64,
        "ckpt_junk.pt": b"PK\x03\x04 truncated",
    }
    for name, data in files.items():
        (root / name).write_bytes(data)
    params = (ROOT / "hand" / "modelq_params.toml").read_text()
    (root / "hot_params.toml").write_text(params.replace("temperature_limit_c = 70.0", "temperature_limit_c = 1000.0"))
    (root / "broken_params.toml").write_text(params.replace("temperature_limit_c = 70.0", "temperature_limit_c = "))
    # model folders: the duck's card beside the cube's weights (8); random bytes as weights, with and without a
    # recorded hash (17)
    other_card = root / "model_other_card"
    shutil.copytree(model_dir, other_card)
    shutil.copy(ROOT / "models" / "duck" / "card.json", other_card / "card.json")
    junk_tied = root / "model_junk_weights"
    shutil.copytree(model_dir, junk_tied)
    shutil.copy(root / "weights_junk.pt", junk_tied / "weights.pt")
    junk_legacy = root / "model_junk_weights_no_record"
    shutil.copytree(junk_tied, junk_legacy)
    card = json.loads((junk_legacy / "card.json").read_text())
    card.pop("weights")
    write_json(junk_legacy / "card.json", card)
    # scenes: a depth image of the wrong size (11, 14), a missing colour image (14), another object's scene (8)
    import cv2

    small_depth = root / "scene_small_depth"
    shutil.copytree(scene, small_depth)
    depth = next((small_depth / "test" / "000001" / "depth").glob("000001.*"))
    cv2.imwrite(str(depth), np.zeros((240, 320), np.uint16))
    no_rgb = root / "scene_no_rgb"
    shutil.copytree(scene, no_rgb)
    next((no_rgb / "test" / "000001" / "rgb").glob("000001.*")).unlink()
    other_obj = root / "scene_other_object"
    shutil.copytree(scene, other_obj)
    meta_path = other_obj / "test" / "000001" / "sequence_meta.json"
    meta = json.loads(meta_path.read_text())
    meta["object"]["sha256"] = "0" * 64
    meta["object"]["name"] = "sphere"
    meta_path.write_text(json.dumps(meta))
    # a pair data set with a truncated shard (3, 10)
    truncated = root / "pairs_truncated"
    shutil.copytree(pairs, truncated)
    shard = truncated / "shard_00001.npz"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    # checkpoints: truncated with its record (3), junk without one
    ckpt = root / "ckpt_truncated"
    ckpt.mkdir()
    torch.save({"epoch": 1, "net": {"w": torch.zeros(1000)}}, ckpt / "checkpoint.pt")
    from qgait.validate import sha256_file

    write_json(ckpt / "checkpoint.json", {"file": "checkpoint.pt", "sha256": sha256_file(ckpt / "checkpoint.pt"),
                                          "previous_sha256": None, "epoch": 1})
    data = (ckpt / "checkpoint.pt").read_bytes()
    (ckpt / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    junk_ckpt = root / "ckpt_junk"
    junk_ckpt.mkdir()
    shutil.copy(root / "ckpt_junk.pt", junk_ckpt / "checkpoint.pt")
    (root / "empty_models").mkdir()
    (root / "empty_cache").mkdir()
    return Ctx(root=root, scene=scene, model=model_dir, pairs=pairs, out=out)


# ------------------------------------------------------------------------------------------------ the table

@dataclass(frozen=True)
class Case:
    """One bad command: ``argv(ctx)`` for CLI ``cli``; ``watch(ctx)`` must be unchanged; ``words(ctx)`` in the line."""

    cli: str
    argv: Callable[[Ctx], list[str]]
    words: Callable[[Ctx], tuple[str, ...]]
    watch: Callable[[Ctx], Path] = lambda c: c.out


def sim(c: Ctx, scene: Path | None = None, model: Path | None = None) -> list[str]:
    return ["--camera", "sim", "--scene", str(scene or c.scene), "--model", str(model or c.model), "--quiet"]


RENDER = ["--workers", "1", "--quiet"]
TINY_TRAIN = ["--mesh", "cube", "--epochs", "1", "--steps", "1", "--batch", "4", "--workers", "1", "--quiet"]

CASES: dict[str, Case] = {
    # 1: output folders that cannot be created, or that are files
    "1-render-preview-proc": Case("render", lambda c: ["--mesh", "cube", "--preview", "1", "--out", str(PROC), *RENDER],
                                  lambda c: (str(PROC), "choose a folder"), lambda c: PROC),
    "1-render-pairs-proc": Case("render", lambda c: ["--mesh", "cube", "--pairs", "2", "--out", str(PROC), *RENDER],
                                lambda c: (str(PROC),), lambda c: PROC),
    "1-render-sequence-proc": Case("render", lambda c: ["--mesh", "cube", "--sequence", "--frames", "1", "--out",
                                                        str(PROC), *RENDER], lambda c: (str(PROC),), lambda c: PROC),
    "1-render-out-is-a-file": Case("render", lambda c: ["--mesh", "cube", "--preview", "1", "--out", c.f("a_file"),
                                                        *RENDER], lambda c: ("a_file", "not a folder")),
    "1-run-proc": Case("run", lambda c: [*sim(c), "--out", str(PROC)], lambda c: (str(PROC),), lambda c: PROC),
    "1-evaluate-proc": Case("evaluate", lambda c: ["--scene", str(c.scene), "--model", str(c.model), "--out",
                                                   str(PROC)], lambda c: (str(PROC),), lambda c: PROC),
    "1-train-proc": Case("train", lambda c: [*TINY_TRAIN, "--out", str(PROC)], lambda c: (str(PROC),),
                         lambda c: PROC),
    "1-benchmark-make-proc": Case("benchmark", lambda c: ["make", "--cache", str(PROC), "--objects", "cube",
                                                          "--frames", "1", "--quiet"],
                                  lambda c: ("--cache", str(PROC)), lambda c: PROC),
    "1-benchmark-run-proc": Case("benchmark", lambda c: ["run", "--models", c.f("empty_models"), "--cache",
                                                         c.f("empty_cache"), "--out", str(PROC)],
                                 lambda c: (str(PROC),), lambda c: PROC),
    "1-demo-proc": Case("demo", lambda c: ["--out", str(PROC), "--tracker", "gt", "--quiet"], lambda c: (str(PROC),),
                        lambda c: PROC),
    "1-bench-proc": Case("bench", lambda c: ["--pairs", "1", "--out", str(PROC / "planner.json")],
                         lambda c: (str(PROC),), lambda c: PROC),
    "1-recording-proc": Case("recording", lambda c: ["--scene", str(c.scene / "test" / "000001"), "--out",
                                                     str(PROC / "rec.db3")], lambda c: (str(PROC),), lambda c: PROC),
    "1-plots-proc": Case("plots", lambda c: ["--out", str(PROC / "p.png")], lambda c: (str(PROC),), lambda c: PROC),
    "1-plots-out-is-a-folder": Case("plots", lambda c: ["--out", str(c.out)], lambda c: (str(c.out),)),
    # 2: explicit units are size-checked too
    "2-10km-mesh-with-units-m": Case("render", lambda c: ["--mesh", c.f("huge_m.obj"), "--units", "m", "--preview",
                                                          "1", "--out", str(c.out), *RENDER],
                                     lambda c: ("huge_m.obj", "1e+04 m", "--units m")),
    "2-50mm-file-with-units-m": Case("render", lambda c: ["--mesh", c.f("mm50.obj"), "--units", "m", "--preview", "1",
                                                          "--out", str(c.out), *RENDER],
                                     lambda c: ("mm50.obj", "50 m", "--units mm")),
    "2-size-5-metres": Case("render", lambda c: ["--mesh", "cube", "--size", "5", "--preview", "1", "--out",
                                                 str(c.out), *RENDER], lambda c: ("cube", "5 m")),
    "2-tiny-after-units": Case("render", lambda c: ["--mesh", c.f("cube5cm.obj"), "--units", "mm", "--preview", "1",
                                                    "--out", str(c.out), *RENDER], lambda c: ("cube5cm.obj", "only")),
    # 3: truncated shard and checkpoints
    "3-train-data-truncated-shard": Case("train", lambda c: [*TINY_TRAIN, "--data", c.f("pairs_truncated"), "--out",
                                                             str(c.out / "model")],
                                         lambda c: ("shard_00001.npz", "sha256", "render")),
    "3-train-resume-truncated-checkpoint": Case("train", lambda c: [*TINY_TRAIN, "--out", c.f("ckpt_truncated"),
                                                                    "--resume"],
                                                lambda c: ("checkpoint.pt", "checkpoint.json", "delete"),
                                                lambda c: c.root / "ckpt_truncated"),
    "3-train-export-truncated-checkpoint": Case("train", lambda c: ["--mesh", "cube", "--out", c.f("ckpt_truncated"),
                                                                    "--export"],
                                                lambda c: ("checkpoint.pt", "sha256"),
                                                lambda c: c.root / "ckpt_truncated"),
    "3-train-resume-junk-checkpoint": Case("train", lambda c: [*TINY_TRAIN, "--out", c.f("ckpt_junk"), "--resume"],
                                           lambda c: ("checkpoint.pt", "cannot read the checkpoint"),
                                           lambda c: c.root / "ckpt_junk"),
    # 4, 16: control.demo's configs and flags
    "4-demo-seed-abc": Case("demo", lambda c: ["--out", str(c.out), "--tracker", "gt", "--set", "demo.seed=abc"],
                            lambda c: ("--set", "seed", "'abc'", "integer")),
    "4-demo-seed-negative": Case("demo", lambda c: ["--out", str(c.out), "--tracker", "gt", "--seed", "-1"],
                                 lambda c: ("--seed -1",)),
    "16-demo-goal-nan-blames-the-flag": Case("demo", lambda c: ["--out", str(c.out), "--tracker", "gt",
                                                                "--goal-rpy-deg", "nan", "0", "0"],
                                             lambda c: ("--goal-rpy-deg nan", "finite")),
    "16-demo-max-actions-0-blames-the-flag": Case("demo", lambda c: ["--out", str(c.out), "--tracker", "gt",
                                                                     "--max-actions", "0"],
                                                  lambda c: ("--max-actions 0", "at least 1")),
    "16-demo-slip-prob-abc": Case("demo", lambda c: ["--out", str(c.out), "--tracker", "gt", "--set",
                                                     "sim.slip_prob=abc"],
                                  lambda c: ("slip_prob", "'abc'", "number")),
    "16-demo-malformed-config": Case("demo", lambda c: ["--out", str(c.out), "--tracker", "gt", "--config",
                                                        c.f("bad.toml")], lambda c: ("bad.toml", "cannot parse")),
    # 5: control.bench --out names a folder
    "5-bench-out-existing-folder": Case("bench", lambda c: ["--pairs", "1", "--out", str(c.out)],
                                        lambda c: (str(c.out), "is a folder")),
    # 6, 7, 18: the hand's CLIs (fixed in hand/, checked here)
    "6-emulator-time-scale-nan": Case("emulator", lambda c: ["--time-scale", "nan"], lambda c: ("time",)),
    "7-modelq-gait-rot-z-1e9": Case("modelq", lambda c: ["--port", "/dev/null", "gait", "rot_z", "1e9"],
                                    lambda c: ("rot_z", "too large")),
    "7-modelq-gait-rot-x-minus-1e9": Case("modelq", lambda c: ["--port", "/dev/null", "gait", "rot_x", "-1e9"],
                                          lambda c: ("rot_x", "too large")),
    "18-modelq-params-hot": Case("modelq", lambda c: ["--port", "/dev/null", "--params", c.f("hot_params.toml"),
                                                      "status"], lambda c: ("hot_params.toml", "temperature")),
    "18-modelq-params-malformed": Case("modelq", lambda c: ["--port", "/dev/null", "--params",
                                                            c.f("broken_params.toml"), "status"],
                                       lambda c: ("broken_params.toml",)),
    # 8, 17: model folders: card and weights tied by sha256; the scene's object tied to the card
    "8-duck-card-beside-cube-weights": Case("run", lambda c: [*sim(c, model=c.root / "model_other_card"), "--out",
                                                              str(c.out)],
                                            lambda c: ("weights.pt", "sha256", "card.json", "same training run")),
    "8-scene-of-another-object": Case("run", lambda c: [*sim(c, scene=c.root / "scene_other_object"), "--out",
                                                        str(c.out)], lambda c: ("scene_other_object", "sphere")),
    "8-evaluate-scene-of-another-object": Case("evaluate", lambda c: ["--scene", c.f("scene_other_object"), "--model",
                                                                      str(c.model), "--out", str(c.out)],
                                               lambda c: ("scene_other_object", "sphere")),
    "17-random-bytes-weights-tied": Case("run", lambda c: [*sim(c, model=c.root / "model_junk_weights"), "--out",
                                                           str(c.out)], lambda c: ("weights.pt", "sha256")),
    "17-random-bytes-weights-no-record": Case("run", lambda c: [*sim(c, model=c.root / "model_junk_weights_no_record"),
                                                                "--out", str(c.out)],
                                              lambda c: ("weights.pt", "not a weights file", "retrain")),
    # 9: --units with --size
    "9-units-mm-with-size": Case("render", lambda c: ["--mesh", c.f("mm50.obj"), "--units", "mm", "--size", "0.1",
                                                      "--preview", "1", "--out", str(c.out), *RENDER],
                                 lambda c: ("--units mm", "--size 0.1", "only one")),
    "9-scale-with-size": Case("render", lambda c: ["--mesh", "cube", "--scale", "2", "--size", "0.1", "--preview",
                                                   "1", "--out", str(c.out), *RENDER],
                              lambda c: ("--scale 2", "--size 0.1")),
    # 11, 14: frames of the wrong size, missing images
    "11-evaluate-depth-of-another-size": Case("evaluate", lambda c: ["--scene", c.f("scene_small_depth"), "--model",
                                                                     str(c.model), "--out", str(c.out)],
                                              lambda c: ("depth/000001", "320x240", "rgb/000001", "640x480")),
    "14-run-depth-of-another-size": Case("run", lambda c: [*sim(c, scene=c.root / "scene_small_depth"), "--out",
                                                           str(c.out)],
                                         lambda c: ("depth/000001", "320x240", "rgb/000001", "640x480")),
    "14-run-missing-rgb": Case("run", lambda c: [*sim(c, scene=c.root / "scene_no_rgb"), "--out", str(c.out)],
                               lambda c: ("000001", "not found")),
    "14-run-init-reflection": Case("run", lambda c: [*sim(c), "--init", c.f("pose_reflection.txt"), "--out",
                                                     str(c.out)], lambda c: ("pose_reflection.txt", "reflection")),
    # 12: poses
    "12-init-in-millimetres": Case("run", lambda c: [*sim(c), "--init", c.f("pose_mm.txt"), "--out", str(c.out)],
                                   lambda c: ("pose_mm.txt", "416", "millimetres")),
    "12-init-nan": Case("run", lambda c: [*sim(c), "--init", c.f("pose_nan.txt"), "--out", str(c.out)],
                        lambda c: ("pose_nan.txt", "NaN")),
    "12-init-not-rigid": Case("run", lambda c: [*sim(c), "--init", c.f("pose_scaled.txt"), "--out", str(c.out)],
                              lambda c: ("pose_scaled.txt", "rigid")),
    "12-init-three-numbers": Case("run", lambda c: [*sim(c), "--init", c.f("pose_3.txt"), "--out", str(c.out)],
                                  lambda c: ("pose_3.txt", "16 numbers")),
    "12-init-junk-bytes": Case("run", lambda c: [*sim(c), "--init", c.f("pose_junk.txt"), "--out", str(c.out)],
                               lambda c: ("pose_junk.txt",)),
    # 13: benchmark with every object skipped
    "13-benchmark-everything-skipped": Case("benchmark", lambda c: ["run", "--models", c.f("empty_models"), "--cache",
                                                                    c.f("empty_cache"), "--out", str(c.out),
                                                                    "--objects", "cube", "sphere"],
                                            lambda c: ("every object was skipped", "cube", "sphere", "make")),
    # meshes: missing, empty, junk, NaN
    "mesh-missing": Case("render", lambda c: ["--mesh", c.f("none.obj"), "--preview", "1", "--out", str(c.out),
                                              *RENDER], lambda c: ("none.obj", "not found")),
    "mesh-empty": Case("render", lambda c: ["--mesh", c.f("empty.obj"), "--preview", "1", "--out", str(c.out),
                                            *RENDER], lambda c: ("empty.obj", "empty")),
    "mesh-junk-bytes": Case("render", lambda c: ["--mesh", c.f("junk.obj"), "--preview", "1", "--out", str(c.out),
                                                 *RENDER], lambda c: ("junk.obj",)),
    "mesh-nan": Case("train", lambda c: ["--mesh", c.f("nan.obj"), "--out", str(c.out / "m")],
                     lambda c: ("nan.obj", "NaN")),
    # numbers
    "render-pairs-negative": Case("render", lambda c: ["--mesh", "cube", "--pairs", "-1", "--out", str(c.out)],
                                  lambda c: ("--pairs -1",)),
    "train-lr-nan": Case("train", lambda c: [*TINY_TRAIN, "--lr", "nan", "--out", str(c.out / "m")],
                         lambda c: ("--lr nan",)),
    "bench-pairs-0": Case("bench", lambda c: ["--pairs", "0", "--out", str(c.out / "p.json")],
                          lambda c: ("--pairs",)),
    "run-frames-0": Case("run", lambda c: [*sim(c), "--frames", "0", "--out", str(c.out)], lambda c: ("--frames 0",)),
    "run-missing-model": Case("run", lambda c: [*sim(c, model=c.root / "no_model"), "--out", str(c.out)],
                              lambda c: ("no_model",)),
}


@pytest.mark.timeout(180)
@pytest.mark.parametrize("case_id", list(CASES))
def test_refused(case_id, ctx, capsys):
    case = CASES[case_id]
    watched = case.watch(ctx)
    before = snapshot(watched)
    argv = case.argv(ctx)
    code = run_cli(cli(case.cli), argv)
    err = capsys.readouterr().err
    assert code == 2, err
    line = assert_one_error_line(err, case.words(ctx))
    if os.environ.get("QGAIT_SHOW_ERRORS"):
        print(f"\n{case_id}: {line}")
    assert "Traceback" not in line
    assert snapshot(watched) == before, f"{watched} changed"
    if watched == PROC:
        assert not PROC.exists()


# ------------------------------------------------------------------------------------------------ interrupts

@pytest.mark.timeout(300)
def test_10_render_resume_renders_a_truncated_shard_again_and_reading_refuses_it(ctx, tmp_path, capsys):
    from synth_data.training.dataset import iter_pairs

    data = tmp_path / "pairs"
    shutil.copytree(ctx.pairs, data)
    good = (data / "shard_00001.npz").read_bytes()
    (data / "shard_00001.npz").write_bytes(good[: len(good) // 3])
    from qgait.errors import InputError

    with pytest.raises(InputError, match=r"shard_00001\.npz.*sha256"):
        list(iter_pairs(data))
    argv = ["--mesh", "cube", "--pairs", "6", "--shard-size", "3", "--crop", "32", "--seed", "1", "--out", str(data),
            *RENDER]
    assert run_cli(cli("render"), argv) == 0
    err = capsys.readouterr().err
    assert "shard_00001.npz: corrupt or truncated" in err and "rendering it again" in err
    assert (data / "shard_00001.npz").read_bytes() == good  # the same seed gives the same bytes
    assert [len(s["d_t"]) for s in iter_pairs(data)] == [3, 3]
    meta = json.loads((data / "metadata.json").read_text())
    from qgait.validate import sha256_file

    assert meta["shard_sha256"] == {n: sha256_file(data / n) for n in meta["shards"]}


@pytest.mark.timeout(300)
def test_15_render_interrupted_keeps_finished_shards_and_says_how_to_finish(ctx, tmp_path, capsys, monkeypatch):
    from synth_data.training import dataset

    real, calls = dataset._make_shard, []

    def stop_at_second(job):
        calls.append(job[0])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(job)

    monkeypatch.setattr(dataset, "_make_shard", stop_at_second)
    out = tmp_path / "pairs"
    argv = ["--mesh", "cube", "--pairs", "6", "--shard-size", "3", "--crop", "32", "--seed", "1", "--out", str(out),
            *RENDER]
    assert run_cli(cli("render"), argv) == 130
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and lines[0].startswith("interrupted: ") and "run the same command again" in lines[0]
    assert sorted(p.name for p in out.iterdir()) == ["metadata.json", "shard_00000.npz"]  # nothing half-written
    monkeypatch.setattr(dataset, "_make_shard", real)
    assert run_cli(cli("render"), argv) == 0  # the promise holds: the same command finishes it
    assert snapshot(out) == snapshot(ctx.pairs)


@pytest.mark.timeout(300)
def test_15_train_interrupted_says_resume_and_resume_works_then_a_truncated_checkpoint_is_refused(ctx, tmp_path,
                                                                                                  capsys,
                                                                                                  monkeypatch):
    import tracking.train as train

    real, calls = train._write_log, []

    def stop_at_second(path, rows):
        calls.append(len(rows))
        if len(calls) == 2:
            raise KeyboardInterrupt
        real(path, rows)

    monkeypatch.setattr(train, "_write_log", stop_at_second)
    out = tmp_path / "model"
    argv = ["--mesh", "cube", "--data", str(ctx.pairs), "--epochs", "2", "--steps", "1", "--batch", "4", "--quiet",
            "--out", str(out)]
    assert run_cli(train.main, argv) == 130
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and lines[0].startswith("interrupted: ") and "epoch 1 of 2" in lines[0]
    assert "--resume" in lines[0] and "--export" in lines[0]
    monkeypatch.setattr(train, "_write_log", real)
    assert {"checkpoint.pt", "checkpoint.json"} <= {p.name for p in out.iterdir()}
    assert run_cli(train.main, [*argv, "--resume"]) == 0  # what the message said works
    card = json.loads((out / "card.json").read_text())
    from qgait.validate import sha256_file

    assert card["training"]["epochs_completed"] == 2
    assert card["weights"]["sha256"] == sha256_file(out / "weights.pt")
    record = json.loads((out / "checkpoint.json").read_text())
    assert record["sha256"] == sha256_file(out / "checkpoint.pt") and record["epoch"] == 2
    capsys.readouterr()
    data = (out / "checkpoint.pt").read_bytes()
    (out / "checkpoint.pt").write_bytes(data[:-100])
    before = snapshot(out)
    assert run_cli(train.main, ["--mesh", "cube", "--out", str(out), "--export"]) == 2
    assert_one_error_line(capsys.readouterr().err, ("checkpoint.pt", "sha256"))
    assert snapshot(out) == before


@pytest.mark.timeout(300)
def test_15_run_interrupted_writes_the_stream_summary(ctx, tmp_path, capsys, monkeypatch):
    import tracking.run as run

    real = run._noting_input_errors

    def one_frame_then_ctrl_c(frames, failure):
        for k, frame in enumerate(real(frames, failure)):
            if k == 1:
                raise KeyboardInterrupt
            yield frame

    monkeypatch.setattr(run, "_noting_input_errors", one_frame_then_ctrl_c)
    out = tmp_path / "run"
    assert run_cli(run.main, [*sim(ctx), "--out", str(out)]) == 130
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and lines[0].startswith("interrupted: ") and "stream_summary.json" in lines[0]
    summary = json.loads((out / "stream_summary.json").read_text())
    assert summary["interrupted"] is True and summary["frames"] == 1
    assert len((out / "poses.csv").read_text().splitlines()) == 2  # header and the one frame


@pytest.mark.timeout(300)
def test_14_run_scene_found_bad_mid_stream_exits_2(ctx, tmp_path, capsys, monkeypatch):
    from tracking.cameras.base import CameraError
    from tracking.cameras.scene import SceneCamera

    real = SceneCamera._read

    def bad_second_frame(self, im_id):
        if im_id == 1:
            raise CameraError(f"{self.scene_dir / 'depth' / '000001.png'}: cannot read depth image")
        return real(self, im_id)

    monkeypatch.setattr(SceneCamera, "_read", bad_second_frame)
    out = tmp_path / "run"
    import tracking.run as run

    assert run_cli(run.main, [*sim(ctx), "--out", str(out)]) == 2
    line = assert_one_error_line(capsys.readouterr().err, ("depth/000001.png", "after 1 frames", "poses.csv"))
    assert "Traceback" not in line
    summary = json.loads((out / "stream_summary.json").read_text())
    assert summary["frames"] == 1 and "cannot read depth image" in summary["error"]
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary files left


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_15_ctrl_c_during_render_pairs_with_workers_prints_one_line(tmp_path):
    out = tmp_path / "pairs"
    proc = subprocess.Popen([sys.executable, "synth_data/render.py", "--mesh", "cube", "--pairs", "400",
                             "--shard-size", "2", "--crop", "32", "--workers", "2", "--quiet", "--out", str(out)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 240
    while not list(out.glob("shard_*.npz")) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    lines = error_lines(err)
    assert len(lines) == 1 and lines[0].startswith("interrupted: ") and "Traceback" not in err, lines
    assert not list(out.glob(".*.tmp*"))


# ------------------------------------------------------------------------------------------------ 19: permissions

def umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@pytest.mark.timeout(300)
def test_19_outputs_get_the_same_permissions(ctx, tmp_path, capsys):
    from synth_data.bop.scene import read_scene
    from tracking.offline.poselog import PoseLogWriter

    scene = read_scene(ctx.scene)
    log = tmp_path / "gt_poses.csv"
    with PoseLogWriter(log) as w:
        for im_id in scene.im_ids:
            w.write(im_id, im_id / 60, "tracking", 1.0, scene.gt[im_id][0].T_cam_obj)
    out = tmp_path / "eval"
    assert run_cli(cli("evaluate"), ["--scene", str(ctx.scene), "--poses", str(log), "--out", str(out)]) == 0
    written = [*out.rglob("*.csv"), *out.rglob("*.json"), *out.rglob("*.png")]
    written += [*ctx.scene.rglob("*.json"), *ctx.scene.rglob("*.png"), *ctx.pairs.glob("*")]
    assert {"per_frame.csv", "summary.json", "scene_gt.json", "scene_camera.json", "metadata.json"} <= \
        {p.name for p in written}
    modes = {str(p): p.stat().st_mode & 0o777 for p in written}
    assert set(modes.values()) == {umask_mode()}, {k: oct(v) for k, v in modes.items() if v != umask_mode()}
