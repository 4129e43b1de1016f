"""Poses in, mode actions out: rotations, SO(3) finger-gait planning, translation planning, ObjectControl."""
