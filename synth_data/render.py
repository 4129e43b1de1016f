"""Render synthetic training data from a CAD mesh.

    python synth_data/render.py --mesh bunny.obj --out data/bunny --pairs 20000 --workers 2
    python synth_data/render.py --mesh duck.ply --units mm --out data/duck --preview 8
    python synth_data/render.py --mesh cube --sequence --frames 600 --out data/cube_seq

Pairs go to DIR/shard_NNNNN.npz with DIR/metadata.json (the configuration used); ``--preview N`` writes
DIR/preview.png, a contact sheet of N pairs; ``--sequence`` makes DIR a BOP dataset holding the sequence as
scene DIR/test/000001 (see synth_data.bop.sequence). Exit code 2 on bad input, with one message saying what to fix.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the project importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from qgait import validate  # noqa: E402
from qgait.config import load_section  # noqa: E402
from qgait.errors import InputError, Interrupted, run_cli  # noqa: E402
from synth_data.objects.mesh import load_model  # noqa: E402
from synth_data.training.pairs import PairConfig, PairMaker  # noqa: E402


def add_mesh_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags that choose an object and its units (shared by every CLI that loads a mesh)."""
    parser.add_argument("--mesh", required=True, help="mesh file (OBJ, PLY, STL, glTF/GLB) or builtin: cube, sphere")
    parser.add_argument("--units", choices=["m", "cm", "mm"], help="units of the mesh file")
    parser.add_argument("--scale", type=float, help="metres per mesh unit (a factor), e.g. 0.06")
    parser.add_argument("--size", type=float, help="scale so the largest extent is this many metres")
    parser.add_argument("--symmetric", action="store_true", help="the object is geometrically symmetric")


def model_from_args(args: argparse.Namespace):
    """The ObjectModel the mesh flags describe (raises InputError)."""
    return load_model(args.mesh, units=args.units, scale=args.scale, size=args.size, symmetric=args.symmetric)


def build_parser() -> argparse.ArgumentParser:
    """The render CLI's arguments."""
    p = argparse.ArgumentParser(prog="synth_data/render.py", description=__doc__.split("\n\n")[0])
    add_mesh_arguments(p)
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--pairs", type=int, default=0, help="number of training pairs to make")
    p.add_argument("--preview", type=int, default=0, help="write a contact sheet of this many pairs")
    p.add_argument("--sequence", action="store_true", help="write a tracking sequence instead: --out becomes a BOP "
                   "dataset (scene test/000001)")
    p.add_argument("--frames", type=int, default=600, help="frames of the sequence (60 Hz)")
    p.add_argument("--crop", type=int, help="crop size in pixels (default 128)")
    p.add_argument("--shard-size", type=int, default=2000, help="pairs per shard")
    p.add_argument("--workers", type=int, default=2, help="parallel worker processes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--config", type=Path, help="TOML or YAML file of PairConfig/SequenceConfig values")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def pair_config(args: argparse.Namespace) -> PairConfig:
    """PairConfig from defaults, then the --config file's [pairs] table, then CLI flags."""
    cfg = PairConfig()
    if args.config:
        cfg = load_section(args.config, "pairs", cfg)
    if args.crop:
        cfg = replace(cfg, crop_px=args.crop)
    return cfg


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = build_parser().parse_args(argv)
    for flag in ("pairs", "preview", "frames", "shard_size", "workers"):
        if getattr(args, flag) < 0:
            raise InputError(f"--{flag.replace('_', '-')} {getattr(args, flag)} must not be negative")
    if args.crop is not None and not 16 <= args.crop <= 512:
        raise InputError(f"--crop {args.crop} must be between 16 and 512 pixels")
    validate.output_folder(args.out)
    model = model_from_args(args)
    if args.sequence:
        from synth_data.bop.sequence import sequence_from_args

        try:
            sequence_from_args(model, args)
        except KeyboardInterrupt:
            raise Interrupted(f"the frames already written to {args.out} are kept; run the same command again "
                              "to finish the sequence") from None
        return 0
    if not args.pairs and not args.preview:
        raise InputError("nothing to do: give --pairs N, --preview N or --sequence")
    cfg = pair_config(args)
    if args.preview:
        from qgait.io import write_json
        from synth_data.training.preview import pair_sheet, write_png

        maker = PairMaker(model, cfg, args.seed)
        rng = np.random.default_rng([args.seed, 1_000_003])
        write_png(args.out / "preview.png", pair_sheet([maker.make(rng) for _ in range(args.preview)]))
        write_json(args.out / "preview_config.json",
                   {"mesh": {"source": model.source, "sha256": model.sha256, "units": model.units,
                             "scale": model.scale},
                    "seed": args.seed, "pairs": args.preview, "pair_config": cfg.to_dict()})
        print(f"wrote {args.out / 'preview.png'}")
    if args.pairs:
        from synth_data.training.dataset import DatasetSpec, generate

        if args.shard_size < 1:
            raise InputError("--shard-size must be at least 1")
        spec = DatasetSpec(n_pairs=args.pairs, seed=args.seed, shard_size=args.shard_size, cfg=cfg)
        try:
            generate(model, args.out, spec, workers=args.workers, progress=not args.quiet)
        except KeyboardInterrupt:
            raise Interrupted(f"the finished shards in {args.out} are kept; run the same command again to make "
                              "the rest") from None
        print(f"wrote {args.pairs} pairs to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
