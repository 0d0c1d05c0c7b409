"""The heater state of a frame: the command in force shortly before its capture.

A command and a frame travel on different keys (and threads), so a command sent just
before a frame may be handled just after it; looking :data:`HEATER_LAG_NS` back makes
the input the same live, in replay and offline. The pouch answers its heater over
seconds, so the model loses nothing by it. The live estimator and the offline reader
both use :class:`HeaterTrack`.
"""

from __future__ import annotations

from collections import OrderedDict, deque

__all__ = ["HEATER_LAG_NS", "HeaterTrack"]

HEATER_LAG_NS = 20_000_000


class HeaterTrack:
    """The latest heater commands per pouch, ``(t_ns, level, tag)`` oldest first, bounded.

    The tag is the caller's (the offline reader's: the schedule's cycle and repeat, where
    it cuts segments); the live estimator needs the level only.

    At most ``max_pouches`` pouches are kept (the one least recently commanded goes first)
    and ``depth`` commands each: a flood of made-up pouch ids cannot grow it. Written by
    the thread that receives heater commands and read by the estimating thread.
    """

    def __init__(self, max_pouches: int = 1024, depth: int = 16) -> None:
        self._max, self._depth = max_pouches, depth
        self._by_pouch: OrderedDict[str, deque[tuple[int, float, object]]] = OrderedDict()
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._by_pouch)

    def add(self, pouch: str, t_ns: int, level: float, tag: object = None) -> None:
        q = self._by_pouch.get(pouch)
        if q is None:
            while len(self._by_pouch) >= self._max:
                self._by_pouch.popitem(last=False)
                self.evicted += 1
            q = self._by_pouch[pouch] = deque(maxlen=self._depth)
        else:
            self._by_pouch.move_to_end(pouch)
        q.append((t_ns, level, tag))

    def command_at(self, pouch: str, t_ns: int) -> tuple[int, float, object] | None:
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
