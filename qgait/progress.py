"""Progress of long work: a tqdm bar on a terminal, otherwise one plain flushed line every so often.

    bar = progress(total=n_pairs, desc="pairs bunny", unit="pair", initial=done, every=shard_size)
    bar.update(k); bar.set_postfix(loss="0.123"); bar.close()

A log file or a pipe gets plain lines (``pairs bunny: 4000/20000 pair (20%), 1.2 min``), one per ``every``
units (and a last one on close), each flushed, instead of tqdm's carriage-return frames. ``enabled=False``
prints nothing at all (``--quiet``).
"""

from __future__ import annotations

import sys
import time
from typing import IO, Any


def on_terminal(stream: IO[str] | None = None) -> bool:
    """Whether ``stream`` (default stderr) is an interactive terminal."""
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


class PlainProgress:
    """tqdm's update/set_postfix/close, written as one plain line per ``every`` units (see the module)."""

    def __init__(self, total: int | None, desc: str, unit: str, initial: int = 0, every: int = 1,
                 stream: IO[str] | None = None):
        self.total, self.desc, self.unit = total, desc, unit
        self.n, self.every = initial, max(1, int(every))
        self.stream = sys.stderr if stream is None else stream
        self.postfix = ""
        self.t0 = time.monotonic()
        self._last_line = initial
        self._closed = False

    def line(self) -> str:
        """The current progress as one line."""
        minutes = (time.monotonic() - self.t0) / 60
        if self.total:
            done = f"{self.n}/{self.total} {self.unit} ({100 * self.n / self.total:.0f}%)"
        else:
            done = f"{self.n} {self.unit}"
        return f"{self.desc}: {done}, {minutes:.1f} min" + (f", {self.postfix}" if self.postfix else "")

    def _write(self) -> None:
        print(self.line(), file=self.stream, flush=True)
        self._last_line = self.n

    def update(self, n: int = 1) -> None:
        """Count ``n`` more units; writes a line when ``every`` units have passed since the last one."""
        self.n += n
        if self.n - self._last_line >= self.every:
            self._write()

    def set_postfix(self, **values: Any) -> None:
        """Values shown at the end of the next line (e.g. the loss)."""
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def close(self) -> None:
        """A last line for the units not yet reported."""
        if not self._closed and self.n != self._last_line:
            self._write()
        self._closed = True

    def __enter__(self) -> PlainProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Silent:
    """Progress that prints nothing."""

    n = 0

    def update(self, n: int = 1) -> None:
        self.n += n

    def set_postfix(self, **values: Any) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self) -> _Silent:
        return self

    def __exit__(self, *exc: object) -> None:
        pass


def progress(total: int | None = None, desc: str = "", unit: str = "it", initial: int = 0, every: int = 1,
             enabled: bool = True, leave: bool = True, stream: IO[str] | None = None):
    """A progress reporter: tqdm on a terminal, else PlainProgress (one line per ``every`` units), nothing when
    not ``enabled``. ``leave=False`` clears a terminal bar when it closes (a plain line stays)."""
    if not enabled:
        return _Silent()
    if on_terminal(stream):
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit=unit, initial=initial, leave=leave, file=stream)
    return PlainProgress(total, desc, unit, initial=initial, every=every, stream=stream)
