"""The user-facing error of synth_data and the CLI wrapper that turns it into one message and exit code 2."""

from __future__ import annotations

import sys
from collections.abc import Callable


class InputError(ValueError):
    """A bad input from the user (file, flag, value): the message names it and says what to do."""


def run_cli(main: Callable[[list[str] | None], int | None], argv: list[str] | None = None) -> int:
    """Run a CLI ``main``; an InputError prints one line ``error: ...`` to stderr and returns 2."""
    try:
        code = main(argv)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; finished outputs are kept, run the same command again to resume", file=sys.stderr)
        return 130
    return int(code or 0)
