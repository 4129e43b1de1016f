"""The loop that wires camera, tracker, controller and hand: drivers, run records, plots (used by CLIs, tests)."""
