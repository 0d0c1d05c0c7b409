"""A rig's heater wiring, right or wrong: which heater key drives which pouch's heater.

On a rig the heater commanded on ``lpm/A/heater`` is whichever Peltier string the board's
channel for A is wired to; nothing on the bus checks that it is the one under pouch A.
The twin can be wired wrong in the three ways a rig is (``simulate --swap-heaters A,B
--dead-heater C --unplugged-heater D``), so that commissioning is tested on them:

- **swapped** ``(A, B)``: the heater under pouch A follows the commands on B's key, and
  the heater under B those on A's;
- **dead** ``C``: the commands on C's key are heard (the bridge drives its channel), but the
  heater under pouch C gives no heat (a broken string, a tripped thermostat);
- **unplugged** ``D``: nothing on the bus hears ``lpm/D/heater`` (no bridge channel for
  it): whichever heater that key would drive stays cold. To the plant this is a dead
  heater; what a rig shows is the difference: nobody hears the key.

No I/O: the live twin (:mod:`..services.twin_live`) and the offline recordings
(:mod:`..offline.simulate`) apply it.
"""

from __future__ import annotations

import msgspec

__all__ = ["Wiring"]


class Wiring(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """The heater wiring of a rig (the default: every key drives its own pouch's heater)."""

    swapped: tuple[tuple[str, str], ...] = ()
    """Pairs of pouches whose heaters follow each other's keys."""
    dead: tuple[str, ...] = ()
    """Pouches whose heater gives no heat."""
    unplugged: tuple[str, ...] = ()
    """Pouches whose heater key nothing hears."""

    def __post_init__(self) -> None:
        seen: set[str] = set()
        for a, b in self.swapped:
            if a == b:
                raise ValueError(f"cannot swap pouch {a!r}'s heater with itself")
            for p in (a, b):
                if p in seen:
                    raise ValueError(f"pouch {p!r} is in two heater swaps")
                seen.add(p)

    @property
    def faulty(self) -> bool:
        return bool(self.swapped or self.dead or self.unplugged)

    def check(self, pouches: list[str]) -> None:
        """Every pouch the wiring names is one of ``pouches`` (ValueError names the first)."""
        named = [p for pair in self.swapped for p in pair] + [*self.dead, *self.unplugged]
        for p in named:
            if p not in pouches:
                raise ValueError(f"the heater wiring names pouch {p!r}, which is not simulated "
                                 f"(pouches: {', '.join(pouches)})")  # fmt: skip

    def key_of(self, pouch: str) -> str:
        """The pouch whose heater key is wired to the heater under ``pouch``."""
        for a, b in self.swapped:
            if pouch == a:
                return b
            if pouch == b:
                return a
        return pouch

    def driver(self, pouch: str) -> str | None:
        """The heater key (a pouch id) whose commands heat ``pouch``, or None: nothing does."""
        if pouch in self.dead:
            return None
        k = self.key_of(pouch)
        return None if k in self.unplugged else k

    def heard(self, key_pouch: str) -> bool:
        """Whether anything hears the commands on ``lpm/<key_pouch>/heater``."""
        return key_pouch not in self.unplugged
