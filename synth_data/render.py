"""Render synthetic training data from a CAD mesh.

    python synth_data/render.py --mesh bunny.obj          # the standard training set, in data/bunny
    python synth_data/render.py --mesh bunny.obj --out data/bunny --pairs 20000 --workers 2
    python synth_data/render.py --mesh duck.ply --units mm --out data/duck --preview 8
    python synth_data/render.py --mesh cube --sequence --frames 600 --out data/cube_seq
    python synth_data/render.py --mesh bunny.obj --out s3://bucket/bunny --pairs 200000 --ray auto

Pairs go to DIR/shard_NNNNN.npz with DIR/metadata.json (the configuration used); ``--preview N`` writes
DIR/preview.png, a contact sheet of N pairs; ``--sequence`` makes DIR a BOP dataset holding the sequence as
scene DIR/test/000001 (see synth_data.bop.sequence); ``--ray [ADDRESS]`` renders the pairs as Ray tasks on a local
instance or a running cluster, into a folder or an fsspec URL (see synth_data.training.ray_render; Ray is imported
only then). Exit code 2 on bad input, with one message saying what to fix.

With only ``--mesh`` it makes the standard training set, the one ``python -m tracking.train --mesh MESH`` trains
from (it looks for ``data/<mesh stem>``): STANDARD_PAIRS pairs at the network's crop (STANDARD_CROP_PX) in
``data/<mesh stem>``, the preview sheet of PREVIEW_PAIRS pairs first; a rerun finishes an interrupted set (with
``--ray`` too). The environment variable QGAIT_STANDARD_PAIRS overrides the number of pairs (tests, a quick look).
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the project importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# light imports only: the arguments are parsed (and --help answered) before numpy, trimesh or the renderer load
from qgait.errors import InputError, Interrupted, run_cli  # noqa: E402

STANDARD_PAIRS = 40_000
"""Pairs in the standard training set (about 6 passes of tracking.train's default 14 x 300 steps of 64)."""
STANDARD_PAIRS_ENV = "QGAIT_STANDARD_PAIRS"
"""Environment variable that overrides STANDARD_PAIRS."""
STANDARD_CROP_PX = 64
"""Crop of the standard set: the tracker network's input (tracking.runtime.network.NetConfig.crop_px)."""
PREVIEW_PAIRS = 8
"""Pairs on the standard set's preview sheet."""
BUILTIN_NAMES = ("cube", "sphere")
"""The builtin objects (synth_data.objects.procedural.BUILTINS), named here so that parsing loads no mesh code."""


def standard_pairs() -> int:
    """The standard set's number of pairs: STANDARD_PAIRS, or QGAIT_STANDARD_PAIRS when set."""
    value = os.environ.get(STANDARD_PAIRS_ENV)
    if value is None:
        return STANDARD_PAIRS
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise InputError(f"{STANDARD_PAIRS_ENV}={value!r} must be a positive number of pairs")
    return n


def mesh_stem(spec: str) -> str:
    """The name outputs are given after a mesh: a builtin's name, else the file name without extension."""
    return spec if spec in BUILTIN_NAMES else Path(spec).stem


def require_mesh(spec: str) -> None:
    """InputError when ``spec`` is neither a builtin name nor an existing file (checked before anything else)."""
    if spec in BUILTIN_NAMES:
        return
    path = Path(spec)
    if not path.exists():
        raise InputError(f"{path}: mesh file not found; give the path of an OBJ, PLY, STL or glTF file "
                         f"or a builtin object name ({', '.join(BUILTIN_NAMES)})")


def add_mesh_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags that choose an object and its units (shared by every CLI that loads a mesh)."""
    parser.add_argument("--mesh", required=True, help="mesh file (OBJ, PLY, STL, glTF/GLB) or builtin: cube, sphere")
    parser.add_argument("--units", choices=["m", "cm", "mm"], help="units of the mesh file")
    parser.add_argument("--scale", type=float, help="metres per mesh unit (a factor), e.g. 0.06")
    parser.add_argument("--size", type=float, help="scale so the largest extent is this many metres")
    parser.add_argument("--symmetric", action="store_true", help="the object is geometrically symmetric")


def model_from_args(args: argparse.Namespace):
    """The ObjectModel the mesh flags describe (raises InputError)."""
    from synth_data.objects.mesh import load_model

    return load_model(args.mesh, units=args.units, scale=args.scale, size=args.size, symmetric=args.symmetric)


def build_parser() -> argparse.ArgumentParser:
    """The render CLI's arguments."""
    p = argparse.ArgumentParser(prog="synth_data/render.py", description=__doc__.split("\n\n")[0])
    add_mesh_arguments(p)
    p.add_argument("--out", help="output folder (default data/<mesh stem>, for --sequence data/<mesh stem>_sequence; "
                   "with --ray --pairs also an fsspec URL: s3://...)")
    p.add_argument("--pairs", type=int, help="number of training pairs to make (with neither --pairs nor --preview: "
                   f"the standard training set, {STANDARD_PAIRS} pairs at {STANDARD_CROP_PX} px, "
                   f"and a preview of {PREVIEW_PAIRS})")
    p.add_argument("--preview", type=int, help="write a contact sheet of this many pairs (before any pairs)")
    p.add_argument("--sequence", action="store_true", help="write a tracking sequence instead: --out becomes a BOP "
                   "dataset (scene test/000001)")
    p.add_argument("--frames", type=int, default=600, help="frames of the sequence (60 Hz)")
    p.add_argument("--crop", type=int, help="crop size in pixels (default 128)")
    p.add_argument("--shard-size", type=int, default=2000, help="pairs per shard")
    p.add_argument("--workers", type=int, default=2, help="parallel worker processes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--config", type=Path, help="TOML or YAML file of PairConfig/SequenceConfig values")
    p.add_argument("--quiet", action="store_true", help="no progress (a bar on a terminal, else a line per shard)")
    p.add_argument("--ray", nargs="?", const="", metavar="ADDRESS",
                   help="render the pairs as Ray tasks: on a local instance of --workers CPUs, or on the running "
                        "cluster at ADDRESS (auto, HOST:PORT, ray://HOST:10001); needs pip install 'qgait[cluster]'")
    return p


def pair_config(args: argparse.Namespace, crop_px: int | None = None):
    """PairConfig from defaults (``crop_px`` if given), then the --config file's [pairs] table, then CLI flags."""
    from qgait.config import load_section
    from synth_data.training.pairs import PairConfig

    cfg = PairConfig() if crop_px is None else PairConfig(crop_px=crop_px)
    if args.config:
        cfg = load_section(args.config, "pairs", cfg)
    if args.crop:
        cfg = replace(cfg, crop_px=args.crop)
    return cfg


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = build_parser().parse_args(argv)
    require_mesh(args.mesh)  # a missing mesh is the first thing said
    standard = not args.sequence and args.pairs is None and args.preview is None
    if standard:
        args.pairs, args.preview = standard_pairs(), PREVIEW_PAIRS
    args.pairs, args.preview = args.pairs or 0, args.preview or 0
    for flag in ("pairs", "preview", "frames", "shard_size", "workers"):
        if getattr(args, flag) < 0:
            raise InputError(f"--{flag.replace('_', '-')} {getattr(args, flag)} must not be negative")
    if args.crop is not None and not 16 <= args.crop <= 512:
        raise InputError(f"--crop {args.crop} must be between 16 and 512 pixels")
    if args.out is None:
        args.out = str(Path("data") / (mesh_stem(args.mesh) + ("_sequence" if args.sequence else "")))
    out_url, args.out = args.out, Path(args.out)  # a URL is kept as given (a Path would fold its //)
    url = "://" in out_url
    if url and (args.ray is None or args.preview or args.sequence):
        raise InputError(f"--out {out_url}: a URL is for --pairs with --ray (no --preview or --sequence, nor the "
                         "standard set with its preview sheet); give a local folder otherwise")
    if args.ray is not None:
        from synth_data.training.ray_render import Store, import_ray

        import_ray()  # before any work: without Ray installed, one line saying how to install it
        Store(out_url).check()  # a local folder as below; a URL: its filesystem is known and it is not a file
    else:
        from qgait import validate

        validate.output_folder(args.out)
    if not args.sequence and not args.pairs and not args.preview:
        raise InputError("nothing to do: give --pairs N, --preview N or --sequence (or only --mesh for the "
                         "standard training set)")
    model = model_from_args(args)
    if args.sequence:
        from synth_data.bop.sequence import sequence_from_args

        try:
            sequence_from_args(model, args)
        except KeyboardInterrupt:
            raise Interrupted(f"the frames already written to {args.out} are kept; run the same command again "
                              "to finish the sequence") from None
        return 0
    cfg = pair_config(args, STANDARD_CROP_PX if standard else None)
    if args.shard_size < 1 and args.pairs:
        raise InputError("--shard-size must be at least 1")
    if args.preview:
        print(f"preview: {write_preview(model, cfg, args)}", flush=True)
    if args.pairs:
        from synth_data.training.dataset import DatasetSpec, generate

        spec = DatasetSpec(n_pairs=args.pairs, seed=args.seed, shard_size=args.shard_size, cfg=cfg)
        try:
            if args.ray is not None:
                from synth_data.training.ray_render import generate_ray

                meta = generate_ray(model, out_url, spec, address=args.ray or None, workers=max(args.workers, 1),
                                    progress=not args.quiet)
            else:
                meta = generate(model, args.out, spec, workers=args.workers, progress=not args.quiet)
        except KeyboardInterrupt:
            raise Interrupted(f"the finished shards in {out_url} are kept; run the same command again to make "
                              "the rest") from None
        where = out_url.rstrip("/") if url else args.out
        print(f"pairs: {args.pairs} in {where}/ ({len(meta['shards'])} shards shard_NNNNN.npz, "
              f"{where}/metadata.json)")
        if standard:
            print(f"next: python -m tracking.train --mesh {args.mesh}  (trains from {args.out} into "
                  f"models/{mesh_stem(args.mesh)})")
    return 0


def write_preview(model, cfg, args: argparse.Namespace) -> Path:
    """The contact sheet of ``args.preview`` pairs and its configuration, in ``args.out``; kept as it is when a
    rerun asks for the same sheet. Returns the sheet's path."""
    import json

    import numpy as np

    from qgait.io import json_round_trip, write_json
    from synth_data.training.pairs import PairMaker
    from synth_data.training.preview import pair_sheet, write_png

    sheet, config_path = args.out / "preview.png", args.out / "preview_config.json"
    config = {"mesh": {"source": model.source, "sha256": model.sha256, "units": model.units, "scale": model.scale},
              "seed": args.seed, "pairs": args.preview, "pair_config": cfg.to_dict()}
    if sheet.is_file() and config_path.is_file():
        try:
            if json.loads(config_path.read_text()) == json_round_trip(config):
                return sheet
        except ValueError:
            pass
    maker = PairMaker(model, cfg, args.seed)
    rng = np.random.default_rng([args.seed, 1_000_003])
    write_png(sheet, pair_sheet([maker.make(rng) for _ in range(args.preview)]))
    write_json(config_path, config)
    return sheet


if __name__ == "__main__":
    sys.exit(run_cli(main))
