"""What ``train`` searches: hyper-parameter values as the command line gives them.

Light on purpose (no NumPy, no Numba), so every command's ``--help`` can show the
defaults; a test keeps them equal to :class:`..core.reservoir.ReservoirSpec`'s.
"""

from __future__ import annotations

import msgspec

__all__ = ["DEFAULT_BUDGET_S", "Grid"]

DEFAULT_BUDGET_S = 540.0
"""The built-in search's budget (:mod:`.search`): nine minutes, so that with the pass that
may overrun it and the reading, a paper-scale data set (399 × 19588 frames) trains in about
ten on 2 cores; there it runs the first round only, on an hour of recordings all of it."""


class Grid(msgspec.Struct, kw_only=True, frozen=True):
    """The hyper-parameters ``train`` tries, each a comma list of values.

    A value may differ per variant: ``"esn:1/300"`` is 1 for the ESN and 300 for the
    others. ``variant`` is one variant, a comma list of them, or ``all``.
    """

    variant: str = "physres"
    units: str = "1000"
    scale: str = "1"
    heater: str = "on"
    heater_scale: str = "1"
    direct_input: str = "off"
    alpha: str = "1"
    lam: str = "1"
    tau: str = "1"
    leak: str = "0.02"
    spectral_radius: str = "0.9"
    input_scaling: str = "0.1"
    degree: str = "10"
    bias: str = "0.2"
    seed: int = 0
