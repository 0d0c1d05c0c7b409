"""What ``rt-estimator train`` tries when it is given no hyper-parameters: a bounded search.

A user has recordings of their rig and no twin of it, so the default cannot be one model
tuned on the twin (DESIGN §15). It is a short list of leaky-PhysRes and leaky-ESN
candidates, each within 1–2 % of the best on every plant studied
(``bench/bench_defaults_study.py``), that :func:`.training.train` scores on the user's
own validation segments under a time budget. The first round (one per variant) runs
whatever the budget; the rest spread memory time and input scale out from it. Memory
times are in seconds (:func:`..core.reservoir.leak_for`), so the list suits any frame
rate. What it reaches on every twin variant: ``bench/results/defaults.md``; why these
two variants and not PhysRes: docs/training.md.
"""

from __future__ import annotations

from ..core.reservoir import ReservoirSpec, leak_for
from .grid import DEFAULT_BUDGET_S
from .training import Candidate

__all__ = ["DEFAULT_BUDGET_S", "default_candidates"]


def default_candidates(
    fps: float = 120.0, *, n_units: int = 1000, seed: int = 0
) -> list[Candidate]:
    """The default search, best bets first (see the module docstring)."""
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")

    def hybrid(memory_s: float, scale: float, heater: float = 10.0) -> Candidate:
        spec = ReservoirSpec(variant="leaky-physres", n_units=n_units, seed=seed,
                             leak=leak_for(memory_s, fps))  # fmt: skip
        return Candidate(spec, scale_mm=scale, heater_scale=heater)

    def esn(memory_s: float, scale: float) -> Candidate:
        spec = ReservoirSpec(variant="esn", n_units=n_units, seed=seed,
                             leak=leak_for(memory_s, fps))  # fmt: skip
        return Candidate(spec, scale_mm=scale)

    return [
        # The first round, tried whatever the budget: the best of each variant on every plant
        # studied, within 1 % of the best candidate on each.
        hybrid(0.16, 10.0),
        esn(0.3, 1.0),
        # Then memory time and input scale around them (0.1–0.8 s; 0.3–100 mm per unit, for
        # plants that move ten times more or less than the twin), the two variants in turn.
        esn(0.15, 1.0),
        hybrid(0.3, 10.0),
        esn(0.1, 3.0),
        hybrid(0.16, 100.0),
        esn(0.8, 0.3),
        hybrid(0.6, 10.0),
        esn(0.3, 3.0),
        hybrid(0.1, 30.0),
    ]
