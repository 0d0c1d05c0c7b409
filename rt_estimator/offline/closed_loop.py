"""The closed loop without a bus: twin → estimator → controller → actuator, frame by frame.

The frames and heater commands carry the timestamps a live run would, so this is the
live loop minus the transport, with the same classes, about 100× faster than real time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..bus.keys import key
from ..bus.messages import ControlState, Estimate, encode
from ..core.model import Model
from ..estimation.config import EstimatorConfig
from ..estimation.estimator import Estimator
from ..plant.actuator import Actuator
from ..plant.capture_model import CaptureParams, marker_frame
from ..plant.control import Controller
from ..plant.twin import PouchParams, Twin

__all__ = ["ClosedLoopRun", "simulate_closed_loop"]


@dataclass
class ClosedLoopRun:
    """One pouch under closed-loop control, frame by frame."""

    t_s: np.ndarray
    target_ul: np.ndarray
    """NaN while released."""
    true_ul: np.ndarray
    measured_ul: np.ndarray
    predicted_ul: np.ndarray
    """NaN before the first estimate."""
    duty: np.ndarray
    """Heater duty applied from each frame to the next (after the actuator's safety)."""
    states: list[ControlState] = field(default_factory=list, repr=False)


def simulate_closed_loop(
    model: Model,
    params: PouchParams,
    controller: Controller,
    targets: Sequence[tuple[float, float | None]],
    duration_s: float,
    *,
    capture: CaptureParams | None = None,
    seed: int = 0,
    config: EstimatorConfig | None = None,
    t0_ns: int = 1_000_000_000_000,
    actuator: dict | None = None,
) -> ClosedLoopRun:
    """Twin → estimator → controller → actuator, frame by frame, without a bus.

    ``targets`` are (time s, volume µL or None) in time order. The frames and heater
    commands carry the same timestamps a live run would (capture and command times on
    one clock, the estimator's heater lookup included), so this is the live loop minus
    the transport, and runs ≈ 100× faster than real time.
    """
    pouch = controller.pouch
    twin = Twin(params, capture, seed=seed, pouch=pouch)
    est = Estimator(model, config)
    act = Actuator(pouch, controller, t0_ns=t0_ns, **(actuator or {}))
    rate = twin.capture.rate_hz
    n = round(duration_s * rate)
    frames_key = key(pouch, "markers")
    cols = {k: np.full(n, np.nan) for k in ("target", "true", "measured", "predicted", "duty")}
    states = []
    duty, ti = 0.0, 0
    for i in range(n):
        t = i / rate
        while ti < len(targets) and targets[ti][0] <= t:
            controller.set_target(targets[ti][1])
            ti += 1
        markers = twin.step(duty)
        cols["true"][i], cols["duty"][i] = twin.volume_ul, duty
        t_ns = t0_ns + round(t * 1e9) + twin.jitter_ns
        out = est.process(frames_key, encode(marker_frame(pouch, i, t_ns, markers)))
        if isinstance(out, Estimate):
            s = controller.observe(out, t)
            states.append(s)
            cols["measured"][i], cols["predicted"][i] = s.measured_ul, s.predicted_ul
        if controller.target_ul is not None:
            cols["target"][i] = controller.target_ul
        for cmd in act.poll(t):
            duty = cmd.level
            est.heater.add(pouch, cmd.t_ns, duty, heartbeat=cmd.reason == "heartbeat")
    return ClosedLoopRun(
        np.arange(n) / rate,
        cols["target"],
        cols["true"],
        cols["measured"],
        cols["predicted"],
        cols["duty"],
        states,
    )
