"""The planning core, poses in and mode actions out: rotations, SO(3) and translation planning, ObjectControl."""
