"""Meshes in, pixels out: object models, the CPU ray-casting renderer, sensor noise, training pairs, BOP scenes."""
