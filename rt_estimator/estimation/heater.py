"""The heater state of a frame: the command in force shortly before its capture.

A command and a frame travel on different keys (and threads), so a command sent just
before a frame may be handled just after it; looking :data:`HEATER_LAG_NS` back makes
the input the same live, in replay and offline. The pouch answers its heater over
seconds, so the model loses nothing by it. The live estimator and the offline reader
both use :class:`HeaterTrack`.
"""

from __future__ import annotations

from collections import deque

__all__ = ["HEATER_LAG_NS", "HeaterTrack"]

HEATER_LAG_NS = 20_000_000


class HeaterTrack:
    """The latest heater commands per pouch: ``(t_ns, level, cycle)``, oldest first.

    Written by the thread that receives heater commands and read by the estimating
    thread: a bounded deque per pouch is safe to share for that.
    """

    def __init__(self, depth: int = 64) -> None:
        self._depth = depth
        self._by_pouch: dict[str, deque[tuple[int, float, int | None]]] = {}

    def add(self, pouch: str, t_ns: int, level: float, cycle: int | None = None) -> None:
        q = self._by_pouch.get(pouch)
        if q is None:
            q = self._by_pouch.setdefault(pouch, deque(maxlen=self._depth))
        q.append((t_ns, level, cycle))

    def command_at(self, pouch: str, t_ns: int) -> tuple[int, float, int | None] | None:
        """The command in force for a frame captured at ``t_ns`` (None: none known yet)."""
        q = self._by_pouch.get(pouch)
        if q:
            t_ns -= HEATER_LAG_NS
            for cmd in reversed(q):
                if cmd[0] <= t_ns:
                    return cmd
        return None

    def at(self, pouch: str, t_ns: int) -> float:
        """Heater level (0–1) for a frame captured at ``t_ns``: 0 when no command is known."""
        cmd = self.command_at(pouch, t_ns)
        return 0.0 if cmd is None else cmd[1]
