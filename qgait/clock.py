"""The clock port: what time it is (s) and a way to let time pass, on wall-clock or simulated time.

Every component that waits (ObjectControl between polls, ModelQ for a contact to settle, a simulated world for
its actuators, a paced camera) takes a :class:`Clock`, so one loop runs on either:

- :class:`WallClock`: ``time.monotonic`` and ``time.sleep``; a real hand, a live camera;
- :class:`SimClock`: simulated time that moves only through :meth:`SimClock.wait` / :meth:`SimClock.advance_to`,
  as fast as the machine allows and deterministic. Periodic tickers (a camera at its frame rate) are called at
  each of their grid times the clock passes, with the clock standing at that time, so whatever they read of a
  simulated world is its state at that instant.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

#: a grid time k / rate counts as passed when it is within this many periods after the clock's time
GRID_TOLERANCE = 1e-9


@runtime_checkable
class Clock(Protocol):
    """Seconds on one clock, and a wait on it."""

    def now(self) -> float:
        """The time now (s)."""
        ...

    def wait(self, dt: float) -> None:
        """Let ``dt`` seconds pass (block on wall-clock time, advance simulated time); dt <= 0 returns at once."""
        ...


class WallClock:
    """The machine's monotonic clock (s) and ``time.sleep``."""

    def now(self) -> float:
        """``time.monotonic()`` (s)."""
        return time.monotonic()

    def wait(self, dt: float) -> None:
        """Sleep ``dt`` seconds (nothing for dt <= 0)."""
        if dt > 0:
            time.sleep(dt)


class _Ticker:
    """A callback at every grid time k / rate_hz from index ``next_index`` on."""

    def __init__(self, rate_hz: float, callback: Callable[[int], None], next_index: int) -> None:
        self.rate_hz, self.callback, self.next_index = float(rate_hz), callback, int(next_index)

    def due(self, t: float) -> bool:
        """Whether the next grid time is at or before ``t`` (s), within GRID_TOLERANCE periods."""
        return self.next_index <= math.floor(t * self.rate_hz + GRID_TOLERANCE)


class SimClock:
    """Simulated time (s): deterministic, it moves only when told (see the module docstring)."""

    def __init__(self, t0: float = 0.0) -> None:
        self._t = float(t0)
        self._tickers: list[_Ticker] = []
        self._advancing = False

    def now(self) -> float:
        """The simulated time (s)."""
        return self._t

    def wait(self, dt: float) -> None:
        """Advance by ``dt`` seconds (nothing for dt <= 0), calling every ticker due on the way."""
        if dt > 0:
            self.advance_to(self._t + float(dt))

    def advance_to(self, t: float) -> None:
        """Move to time ``t`` (s; not backwards), stopping at each due grid time in order to call its ticker.

        A ticker must not wait on this clock: a tick is an instant.
        """
        t = float(t)
        if t <= self._t:
            return
        if self._advancing:
            raise RuntimeError("SimClock: a ticker waited on the clock; a tick must not let time pass")
        self._advancing = True
        try:
            while True:
                due = [(k.next_index / k.rate_hz, i, k) for i, k in enumerate(self._tickers) if k.due(t)]
                if not due:
                    break
                t_k, _, ticker = min(due, key=lambda d: (d[0], d[1]))
                self._t = max(self._t, min(t_k, t))
                index = ticker.next_index
                ticker.next_index += 1
                ticker.callback(index)
            self._t = t
        finally:
            self._advancing = False

    def every(self, rate_hz: float, callback: Callable[[int], None], first_index: int | None = None) -> None:
        """Call ``callback(k)`` at every grid time k / ``rate_hz`` (s) the clock passes from now on (the first
        grid time after now, or ``first_index``)."""
        if not rate_hz > 0:
            raise ValueError(f"SimClock.every: rate must be positive, got {rate_hz!r} Hz")
        if first_index is None:
            first_index = math.floor(self._t * rate_hz + GRID_TOLERANCE) + 1
        self._tickers.append(_Ticker(rate_hz, callback, first_index))
