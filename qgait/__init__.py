"""Helpers all qgait packages share: user-facing errors and the CLI wrapper, atomic writes and JSON, config loading."""
