"""What ``train`` searches: hyper-parameter values as the command line gives them.

Light on purpose (no NumPy, no Numba), so every command's ``--help`` can show the
defaults; a test keeps them equal to :class:`..core.reservoir.ReservoirSpec`'s.
"""

from __future__ import annotations

import msgspec

__all__ = ["COST_BAND", "DEFAULT_BUDGET_S", "TOLERANCE", "Grid"]

DEFAULT_BUDGET_S = 540.0
"""The built-in search's budget (:mod:`.search`): nine minutes, so that with the pass that
may overrun it and the reading, a paper-scale data set (399 × 19588 frames) trains in about
ten on 2 cores; there it runs the first round only, on an hour of recordings all of it."""


TOLERANCE = 0.01
"""Validation scores within this fraction of the best count as tied (:func:`.training.choose`).

1 %: on the twin's full grid (``bench/results/defaults_study.md``, N = 500) the best
hybrid is 1.0 % behind the best ESN, and in the shipped model's first round 0.6 %, for a
third of the serving cost; an ESN's leak or scale moves its score by as much. More would
cost accuracy that shows: against the measured heights the capture noise compresses
every score towards the noise floor, so 1 % here is more against the truth (the hybrid,
0.6 % behind on validation, was 2.2–2.5 % behind the ESN against the twin's truth on the
held-out pouches, docs/training.md).
"""


COST_BAND = 0.1
"""Serving costs within this fraction of the cheapest tied candidate's count as equal, and
the better validation score decides among them: a rank more or less in the readout is
a few per cent, and not worth a worse score."""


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
