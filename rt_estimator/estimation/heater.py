"""The heater state of a frame: the command in force shortly before its capture.

A command and a frame travel on different keys (and threads), so a command sent just
before a frame may be handled just after it; looking :data:`HEATER_LAG_NS` back makes
the input the same live, in replay and offline. The pouch answers its heater over
seconds, so the model loses nothing by it. The live estimator and the offline reader
both use :class:`HeaterTrack`.
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque

import numpy as np

__all__ = ["HEATER_LAG_NS", "HeaterTrack"]

HEATER_LAG_NS = 20_000_000
_NAN = math.nan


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
        self._turns: dict[str, deque[tuple[int, bool, float]]] = {}
        """Per pouch: (t_ns, on, off before it (s)) of each time it turned on or off."""
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._by_pouch)

    def known(self, pouch: str) -> bool:
        return pouch in self._by_pouch

    def add(self, pouch: str, t_ns: int, level: float, tag: object = None, *,
            heartbeat: bool = False) -> None:  # fmt: skip
        """A command for ``pouch`` (``heartbeat``: it repeats the state in force, so the
        first one heard says nothing of when that state began)."""
        q = self._by_pouch.get(pouch)
        if q is None:
            while len(self._by_pouch) >= self._max:
                old, _ = self._by_pouch.popitem(last=False)
                self._turns.pop(old, None)
                self.evicted += 1
            q = self._by_pouch[pouch] = deque(maxlen=self._depth)
            self._turns[pouch] = deque(maxlen=8)
        else:
            self._by_pouch.move_to_end(pouch)
        q.append((t_ns, level, tag))
        turns, on = self._turns[pouch], level > 0
        if not turns:  # the first command: an actuator that just started finds it cold
            turns.append((t_ns, on, _NAN if heartbeat else math.inf))
        elif on != turns[-1][1] and t_ns >= turns[-1][0]:
            if not on:
                quiet = _NAN
            elif len(turns) == 1 and not math.isnan(turns[0][2]):
                quiet = math.inf  # off since the actuator started: cold, as it found it
            else:
                quiet = (t_ns - turns[-1][0]) / 1e9
            turns.append((t_ns, on, quiet))

    def states(self, pouches: list[str], t_ns: np.ndarray) -> np.ndarray:
        """(3, P): for each frame (``pouches[i]``'s, captured at ``t_ns[i]``) the heater level
        in force, the seconds since it last turned on (heated) or off (not), and, heated, how
        long it had been off before (inf: the first command heard turned it on; NaN: unknown);
        NaN throughout for a pouch without commands. What the sign's watch reads."""
        out = np.full((3, len(pouches)), _NAN)
        by_pouch, turns_of = self._by_pouch, self._turns
        for i, (p, t) in enumerate(zip(pouches, t_ns.tolist(), strict=True)):
            q = by_pouch.get(p)
            if not q:
                continue
            t -= HEATER_LAG_NS
            for cmd in reversed(q):
                if cmd[0] <= t:
                    out[0, i] = cmd[1]
                    break
            for turn in reversed(turns_of[p]):
                if turn[0] <= t:
                    out[1, i] = (t - turn[0]) / 1e9
                    out[2, i] = turn[2]
                    break
        return out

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
