"""What ``rt-estimator train`` tries when it is given no hyper-parameters: a bounded search.

A user has recordings of their rig and no twin of it, so the default cannot be one
model tuned on the twin (PhysRes with the published encoding is no better than
persistence on a plant it was not tuned for, DESIGN §15). It is a short list of
candidates, each within 1–2 % of the best on every plant studied, that
``training.train`` scores on the user's own validation segments under a time budget,
keeping the best (``bench/bench_defaults_study.py`` has the grid they come from,
``bench/bench_defaults.py`` what they reach on every twin variant).

Two variants: the leaky-PhysRes hybrid (PhysRes's step with a leak; a = 1 is PhysRes)
and the leaky ESN. PhysRes itself, with the best encoding found (input scale 300–1000
mm per unit, heater / 10–30), was 5–10 % worse than both on validation on every plant,
and on the issue's recordings too; a third variant would also lengthen the first round,
which runs whatever the budget (below). It stays one flag away: ``--variant physres``.
On the twin variants the ESN won every search (the hybrid within 1–2 % on validation).
Its skill against the measured heights was 0.96–1.04 at 0.25 s and 0.91–0.99 at 1 s; the
shipped recipe's 0.77–0.97 and 0.55–0.88; that of ``train`` with no flags 0.00–0.64 and
0.05–0.55 (``bench/results/defaults.md``).

Ordered for the budget: ``train`` runs the first round (as many candidates as there
are variants in the list: two) in one pass whatever the budget, then as many of the
rest as the time left allows. So the first round is the best bet of each variant, and
the rest alternate between the two, memory time and input scale spreading out from
the best: the scale spans 0.3–100 mm per unit, for plants that move ten times more or
less than the twin, since PhysRes's per-step min-max makes the input's scale matter
(DESIGN §4).

Time constants are in seconds, not frames: a leak a gives each unit a memory of about
1/a frames, so :func:`leak_for` turns a memory time into a leak at the capture's rate
(the leaks tuned so far, 0.02–0.05, were tuned at 120 Hz).
"""

from __future__ import annotations

import math

from ..core.reservoir import ReservoirSpec
from .grid import DEFAULT_BUDGET_S
from .training import Candidate

__all__ = ["DEFAULT_BUDGET_S", "default_candidates", "leak_for"]


def leak_for(memory_s: float, fps: float) -> float:
    """The leak rate whose low-pass memory is ``memory_s`` at ``fps`` frames per second."""
    if not (memory_s > 0 and fps > 0):
        raise ValueError("memory and frame rate must be > 0")
    return float(min(1.0, 1.0 - math.exp(-1.0 / (memory_s * fps))))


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
