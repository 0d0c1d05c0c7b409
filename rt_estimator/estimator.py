"""The estimator without the bus: marker frames in, Estimates out, for many pouches.

:class:`Estimator` is everything the daemon does to a frame — judge it
(:mod:`.intake`), step that pouch's reservoir and read out every horizon
(:class:`.model.StreamingEstimator`, one Numba call), measure and predict height
and volume (:mod:`.geometry`) — and nothing about threads or Zenoh. The daemon,
the replay tests and offline evaluation all run this same code, so a live
estimate and an offline one of the same frame are the same numbers.

Each pouch gets a *slot* on its first frame. Whenever its state (re)starts, the
pouch's local frame is fixed from the mean of its first ``pose_frames`` frames,
then the reservoir starts once more from that settled pose; estimates are
flagged ``warming_up`` until the model's washout has passed.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from .config import EstimatorConfig
from .geometry import pouch_frame, volume_per_mm
from .intake import Accepted, Intake, IntakeOptions, Rejected
from .messages import Estimate, Flags, Prediction
from .model import Model, StreamingEstimator

__all__ = ["Estimator", "HeaterTrack"]


class HeaterTrack:
    """The latest heater commands per pouch, to look up the heater state at a frame's time.

    Written by the thread that receives heater commands, read by the estimating
    thread: a bounded deque per pouch is safe to share for that.
    """

    def __init__(self, depth: int = 16) -> None:
        self._depth = depth
        self._by_pouch: dict[str, deque[tuple[int, float]]] = {}

    def add(self, pouch: str, t_ns: int, duty: float) -> None:
        q = self._by_pouch.get(pouch)
        if q is None:
            q = self._by_pouch.setdefault(pouch, deque(maxlen=self._depth))
        q.append((t_ns, duty))

    def at(self, pouch: str, t_ns: int) -> float:
        """Duty of the newest command issued at or before ``t_ns`` (0 when none is known)."""
        q = self._by_pouch.get(pouch)
        if not q:
            return 0.0
        for t, duty in reversed(q):
            if t <= t_ns:
                return duty
        return 0.0


@dataclass
class _Slot:
    index: int
    since_reset: int = 0
    pose_n: int = 0
    pose_sum: np.ndarray | None = None
    posed: bool = False


class Estimator:
    """Frames in, Estimates out; one reservoir state per pouch."""

    def __init__(self, model: Model, config: EstimatorConfig | None = None) -> None:
        self.config = config or EstimatorConfig()
        c = self.config
        self.intake = Intake(
            IntakeOptions(
                gap_frames=c.gap_frames,
                fps=model.fps,
                max_pouches=c.max_pouches,
                allow=frozenset(c.pouches),
            )
        )
        self.heater = HeaterTrack()
        self._slots: dict[str, _Slot] = {}
        self._per_pouch: dict[str, tuple[float, float]] = {}
        self.use(model)

    @property
    def pouches(self) -> list[str]:
        return list(self._slots)

    def prepare(self, model: Model) -> StreamingEstimator:
        """Per-pouch state for ``model``, its kernels compiled and run once (slow only here)."""
        stream = model.streaming(self.config.max_pouches)
        stream.warm()
        return stream

    def use(self, model: Model, stream: StreamingEstimator | None = None) -> None:
        """Serve ``model`` from the next frame on; every pouch starts again with a washout."""
        self.model, self._stream = model, stream or self.prepare(model)
        self._horizons_s = [h / model.fps for h in model.horizons]
        self._slots.clear()
        self._per_pouch.clear()
        self.intake.forget()

    def process(self, key_expr: str, payload: bytes) -> Estimate | Rejected:
        """Judge one frame and, if it is accepted, estimate it."""
        judged = self.intake.judge(key_expr, payload)
        if isinstance(judged, Rejected):
            return judged
        return self._estimate(judged)

    def _estimate(self, a: Accepted) -> Estimate:
        slot = self._slots.get(a.pouch)
        if slot is None:
            slot = self._slots[a.pouch] = _Slot(index=len(self._slots))
        if a.restart:
            slot.pose_n, slot.pose_sum, slot.posed = 0, np.zeros((5, 3)), False
        if not slot.posed:
            self._settle_pose(slot, a.markers)

        heater = self.heater.at(a.pouch, a.frame.t_ns) if self.model.encoding.heater else 0.0
        markers, heights = self._stream.update(slot.index, a.markers, heater)
        slot.since_reset += 1

        rest, dv_dh = self._pouch_constants(a.pouch)
        preds = [
            Prediction(
                horizon_frames=h,
                horizon_s=hs,
                markers=markers[i].tolist(),
                height_mm=float(heights[i]) - rest,
                volume_ul=(float(heights[i]) - rest) * dv_dh,
            )
            for i, (h, hs) in enumerate(zip(self.model.horizons, self._horizons_s, strict=True))
        ]
        h_now = a.height_mm - rest
        return Estimate(
            pouch=a.pouch,
            seq=a.frame.seq,
            t_ns=a.frame.t_ns,
            publish_ns=time.time_ns(),
            model_id=self.model.model_id,
            height_mm=h_now,
            volume_ul=h_now * dv_dh,
            predictions=preds,
            flags=Flags(
                warming_up=slot.since_reset <= self.model.washout or not slot.posed,
                gap=a.gap,
                filled=a.filled,
                relabelled=a.relabelled,
            ),
        )

    def _settle_pose(self, slot: _Slot, markers: np.ndarray) -> None:
        """Average the first frames into the pouch's local frame; restart once it is settled."""
        slot.pose_sum += markers
        slot.pose_n += 1
        slot.posed = slot.pose_n >= self.config.pose_frames
        if slot.pose_n == 1 or slot.posed:
            self._stream.reset(slot.index, *pouch_frame(slot.pose_sum / slot.pose_n))
            slot.since_reset = 0

    def _pouch_constants(self, pouch: str) -> tuple[float, float]:
        consts = self._per_pouch.get(pouch)
        if consts is None:
            rest = self.config.rest_height_mm.get(pouch, self.model.rest_height_mm)
            consts = (rest, volume_per_mm(self.config.geometry_of(pouch)))
            self._per_pouch[pouch] = consts
        return consts
