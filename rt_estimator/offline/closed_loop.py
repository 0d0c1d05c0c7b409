"""The closed loop without a bus: plant → estimator → controller → actuator, frame by frame.

The frames and heater commands carry the timestamps a live run would, so this is the
live loop minus the transport, with the same classes, about 100× faster than real time.
The plant is the twin or any twin variant (:class:`..plant.variants.VariantTwin`), and
disturbances can be scheduled: an ambient step, a heater that loses power, a heater that
stops working, frames that stop arriving.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple, Protocol

import numpy as np

from ..bus.keys import key
from ..bus.messages import ControlState, Estimate, encode
from ..core.model import Model
from ..estimation.config import EstimatorConfig
from ..estimation.estimator import Estimator
from ..plant.actuator import Actuator
from ..plant.capture_model import CaptureParams, marker_frame
from ..plant.control import MPC, Controller
from ..plant.twin import PouchParams, Twin

__all__ = ["ClosedLoopRun", "Disturbance", "Plant", "simulate_closed_loop"]


class Plant(Protocol):
    """What the loop needs of a pouch: the twin's interface."""

    capture: CaptureParams
    volume_ul: float
    jitter_ns: int

    def step(self, duty: float) -> np.ndarray: ...

    def set_room(self, room_c: float) -> None: ...


class Disturbance(NamedTuple):
    """Something that happens to the loop at ``t_s``.

    ``room``: the ambient temperature steps to ``value`` °C; ``heater``: the heater
    delivers ``value`` of the commanded power from now on (0.8: lost 20 %; 0: it stopped
    working, the pouch no longer responds); ``frames``: no frames reach the estimator for
    ``value`` s (a capture that stopped, or a lost estimate).
    """

    t_s: float
    kind: Literal["room", "heater", "frames"]
    value: float


@dataclass
class ClosedLoopRun:
    """One pouch under closed-loop control, frame by frame."""

    t_s: np.ndarray
    target_ul: np.ndarray
    """NaN while released."""
    true_ul: np.ndarray
    measured_ul: np.ndarray
    predicted_ul: np.ndarray
    """NaN before the first estimate, and while the volume is not known."""
    duty: np.ndarray
    """Heater duty commanded from each frame to the next (after the actuator's safety)."""
    states: list[ControlState] = field(default_factory=list, repr=False)
    frames_in: np.ndarray | None = None
    """(T,) bool: the frame reached the estimator."""


def simulate_closed_loop(
    model: Model,
    params: PouchParams | Plant,
    controller: Controller,
    targets: Sequence[tuple[float, float | None]],
    duration_s: float,
    *,
    capture: CaptureParams | None = None,
    seed: int = 0,
    config: EstimatorConfig | None = None,
    t0_ns: int = 1_000_000_000_000,
    actuator: dict | None = None,
    disturbances: Sequence[Disturbance] = (),
) -> ClosedLoopRun:
    """Plant → estimator → controller → actuator, frame by frame, without a bus.

    ``params``: the twin's pouch (a fresh :class:`Twin` of it), or a plant object
    (:class:`Plant`: a twin or a :class:`..plant.variants.VariantTwin`). ``targets`` are
    (time s, volume µL or None) in time order. The frames and heater commands carry the
    same timestamps a live run would (capture and command times on one clock, the
    estimator's heater lookup included), so this is the live loop minus the transport,
    and runs ≈ 100× faster than real time. An :class:`..plant.control.MPC` is bound to
    the estimator's copy of its pouch's reservoir state (as its process would run it).
    """
    pouch = controller.pouch
    plant = Twin(params, capture, seed=seed, pouch=pouch) if isinstance(params, PouchParams) \
        else params  # fmt: skip
    est = Estimator(model, config)
    if isinstance(controller, MPC):
        planner = controller.planner or MPC.planner_for(model, controller.config)
        controller.bind(lambda: est.pouch_state(pouch), planner)
    act = Actuator(pouch, controller, t0_ns=t0_ns, **(actuator or {}))
    rate = plant.capture.rate_hz
    n = round(duration_s * rate)
    frames_key = key(pouch, "markers")
    cols = {k: np.full(n, np.nan) for k in ("target", "true", "measured", "predicted", "duty")}
    arrived = np.zeros(n, dtype=bool)
    states = []
    events = sorted(disturbances)
    duty, ti, ei, power, blind_until = 0.0, 0, 0, 1.0, -1.0
    for i in range(n):
        t = i / rate
        while ti < len(targets) and targets[ti][0] <= t:
            controller.set_target(targets[ti][1])
            ti += 1
        while ei < len(events) and events[ei].t_s <= t:
            e = events[ei]
            if e.kind == "room":
                plant.set_room(e.value)
            elif e.kind == "heater":
                power = e.value
            else:
                blind_until = t + e.value
            ei += 1
        markers = plant.step(duty * power)
        cols["true"][i], cols["duty"][i] = plant.volume_ul, duty
        t_ns = t0_ns + round(t * 1e9) + plant.jitter_ns
        if t >= blind_until and getattr(plant, "delivered", True):
            arrived[i] = True
            out = est.process(frames_key, encode(marker_frame(pouch, i, t_ns, markers)))
            if isinstance(out, Estimate):
                s = controller.observe(out, t)
                states.append(s)
                for k, v in (("measured", s.measured_ul), ("predicted", s.predicted_ul)):
                    cols[k][i] = np.nan if v is None else v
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
        arrived,
    )
