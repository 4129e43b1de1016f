"""The user-facing error of the project and the CLI wrapper that turns it into one message and exit code 2.

A CLI raises :class:`InputError` for a user's mistake (its message names the file, flag or value and what to do)
and :class:`Interrupted` when Ctrl-C or SIGTERM stopped it and it knows what was kept and how to go on;
``run_cli`` prints either as one line on stderr (``error: ...`` with exit code 2, ``interrupted: ...`` with 130).
A bare KeyboardInterrupt gets a message that promises nothing the CLI did not say.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable


class InputError(ValueError):
    """A bad input from the user (file, flag, value): the message names it and says what to do."""


class Interrupted(KeyboardInterrupt):  # noqa: N818 -- a KeyboardInterrupt that says what was kept
    """The run was interrupted; the message says what was kept and how to go on (e.g. the flag that resumes)."""


INTERRUPTED_DEFAULT = "interrupted; files already finished are kept, nothing half-written is left"


def one_line(text: object) -> str:
    """``text`` on one line: line breaks and runs of blanks become single spaces."""
    return " ".join(str(text).split())


def run_cli(main: Callable[[list[str] | None], int | None], argv: list[str] | None = None) -> int:
    """Run a CLI ``main``; an InputError prints one line ``error: ...`` to stderr and returns 2, an interrupt one
    line ``interrupted...`` and returns 130."""
    try:
        code = main(argv)
    except InputError as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 2
    except Interrupted as exc:
        print(f"interrupted: {one_line(exc)}" if str(exc) else INTERRUPTED_DEFAULT, file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print(INTERRUPTED_DEFAULT, file=sys.stderr)
        return 130
    return int(code or 0)


def worker_ignores_interrupt() -> None:
    """In a pool's worker process: leave Ctrl-C to the parent, which stops the pool (no traceback per worker)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
