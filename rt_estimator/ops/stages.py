"""Where a frame's time goes inside the estimator: a clock read at each stage of a tick.

Off unless something turns it on (``bench/bench_latency.py`` does, in the daemon it
starts): then every rig tick keeps its capture time, the wall clock when its thread got
it, and ``perf_counter_ns`` as each stage ends, in a preallocated table (the last
``size`` ticks). Reading the clock costs ≈ 0.1 µs a stage.
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["RIG_STAGES", "NullClock", "StageClock"]

RIG_STAGES = ("received", "judged", "stepped", "built", "encoded", "put")
"""A rig tick: out of the channel, decoded and judged (intake), stepped and read out (the
kernel), messages built, encoded, every put returned."""


class StageClock:
    """One row per tick: seq, capture ``t_ns``, wall ns at ``received``, then each stage's
    ``perf_counter_ns``."""

    def __init__(self, stages: tuple[str, ...] = RIG_STAGES, size: int = 1 << 17) -> None:
        self.stages = stages
        self.rows = np.zeros((size, 3 + len(stages)), dtype=np.int64)
        self.ticks = 0
        self._row = self.rows[0]
        self._col = 3

    def start(self) -> None:
        """A tick begins (its ``received`` stage): the next row, the clocks read."""
        self._row = self.rows[self.ticks % len(self.rows)]
        self._row[2] = time.time_ns()
        self._row[3] = time.perf_counter_ns()
        self._col = 4

    def lap(self) -> None:
        """The current stage ends now."""
        self._row[self._col] = time.perf_counter_ns()
        self._col += 1

    def done(self, seq: int, t_ns: int) -> None:
        """The tick is over: it answered frame ``seq`` captured at ``t_ns``."""
        self.lap()
        self._row[0], self._row[1] = seq, t_ns
        self.ticks += 1

    def table(self) -> np.ndarray:
        """The rows of the ticks kept, oldest first."""
        n = len(self.rows)
        if self.ticks <= n:
            return self.rows[: self.ticks].copy()
        k = self.ticks % n
        return np.concatenate([self.rows[k:], self.rows[:k]])


class NullClock:
    """The clock when nothing listens: every call does nothing (≈ 0.05 µs)."""

    def start(self) -> None:
        pass

    def lap(self) -> None:
        pass

    def done(self, seq: int, t_ns: int) -> None:
        pass
