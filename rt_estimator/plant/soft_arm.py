"""A plant that is not a pouch: three chamber pressures in, a soft arm's tip (x, y) out.

For trying the generic model (:mod:`..core.generic`) on plain arrays, at any frame rate:
each chamber's pressure follows its valve with a lag, its elongation follows the pressure
through backlash (hysteresis) and viscoelastic creep, and the tip bends away from the
longest chamber. Time constants are in seconds, so 12 Hz and 120 Hz sample the same arm.
"""

from __future__ import annotations

import numpy as np

__all__ = ["soft_arm"]

VALVE_S, CREEP_S, BACKLASH = 0.1, 0.3, 0.05
"""Valve lag and creep time constants (s), backlash half-width (in pressure, 0–1)."""

LENGTH_MM = 100.0


def soft_arm(
    seconds: float,
    fps: float = 12.0,
    seed: int = 0,
    *,
    hold_s: tuple[float, float] = (0.2, 1.5),
    valve_s: float = VALVE_S,
    creep_s: float = CREEP_S,
    backlash: float = BACKLASH,
) -> tuple[np.ndarray, np.ndarray]:
    """Measured pressures (T, 3), 0–1, and tip positions (T, 2) in mm, T = seconds · fps.

    The valves are commanded to random levels held for ``hold_s`` seconds; the
    pressures are measured with noise 0.01, the tip with 0.2 mm.
    """
    rng = np.random.default_rng(seed)
    n = int(seconds * fps)
    holds = rng.integers(max(1, int(hold_s[0] * fps)), int(hold_s[1] * fps) + 2, n)
    command = np.repeat(rng.uniform(0.0, 1.0, (n, 3)), holds, axis=0)[:n]
    a_valve, a_creep = -np.expm1(-1.0 / (fps * valve_s)), -np.expm1(-1.0 / (fps * creep_s))
    pressure, tip = np.empty((n, 3)), np.empty((n, 2))
    p, play, e = np.zeros(3), np.zeros(3), np.zeros(3)
    for t in range(n):
        p += a_valve * (command[t] - p)
        pressure[t] = p
        play = np.clip(play, p - backlash, p + backlash)
        e += a_creep * (play - e)
        bend = np.array([e[0] - 0.5 * (e[1] + e[2]), 0.866 * (e[1] - e[2])])
        tip[t] = LENGTH_MM * np.sin(bend) * (1.0 + 0.3 * e.mean())
    return pressure + rng.normal(0, 0.01, (n, 3)), tip + rng.normal(0, 0.2, (n, 2))
