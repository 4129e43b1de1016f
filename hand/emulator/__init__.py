"""A servo-bus emulator: XM430-W350 servos speaking Protocol 2.0 on a pseudo-terminal."""
