"""The estimator without the bus: marker frames in, Estimates out, for many pouches.

:class:`Estimator` is everything the daemon does to a frame — judge it
(:mod:`.intake`), step that pouch's reservoir and read out every horizon
(:class:`.model.StreamingEstimator`, one Numba call), measure and predict height
and volume (:mod:`.geometry`) — and nothing about threads or Zenoh. The daemon,
the replay tests and offline evaluation all run this same code, so a live
estimate and an offline one of the same frame are the same numbers.

Each pouch gets a *slot* on its first frame, and is calibrated
(:func:`.geometry.calibrate`: local frame, rest pose, rest height) from the mean
of its first ``pose_frames`` frames — a rig starts with its pouches at rest. The
reservoir starts on the first frame and once more when the calibration settles.
After a gap or a source restart only the reservoir restarts; the calibration is
kept unless the corners have moved (someone moved the pouch), in which case it is
taken again. Estimates are flagged ``warming_up`` until the model's washout has
passed.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import msgspec
import numpy as np

from .config import EstimatorConfig
from .geometry import Calibration, calibrate, to_global, volume_per_mm
from .intake import Accepted, Intake, IntakeOptions, Rejected
from .messages import CORNERS, Estimate, Flags, MarkerFrame, Prediction, encode
from .model import Model, StreamingEstimator

__all__ = ["HEATER_LAG_NS", "Estimator", "HeaterTrack", "heater_at"]


HEATER_LAG_NS = 20_000_000
"""The heater state of a frame is the command in force this long before its capture.

A command and a frame travel on different keys and threads, so a command sent just
before a frame may be handled just after it; looking 20 ms back makes the input
the same live, in replay and offline. The pouch answers the heater over seconds,
so the model loses nothing by it.
"""


class HeaterTrack:
    """The latest heater commands per pouch, to look up the heater state of a frame.

    Written by the thread that receives heater commands, read by the estimating
    thread: a bounded deque per pouch is safe to share for that.
    """

    def __init__(self, depth: int = 64) -> None:
        self._depth = depth
        self._by_pouch: dict[str, deque[tuple[int, float]]] = {}

    def add(self, pouch: str, t_ns: int, duty: float) -> None:
        q = self._by_pouch.get(pouch)
        if q is None:
            q = self._by_pouch.setdefault(pouch, deque(maxlen=self._depth))
        q.append((t_ns, duty))

    def at(self, pouch: str, t_ns: int) -> float:
        """Heater duty for a frame captured at ``t_ns`` (0 when no command is known)."""
        q = self._by_pouch.get(pouch)
        if not q:
            return 0.0
        t_ns -= HEATER_LAG_NS
        for t, duty in reversed(q):
            if t <= t_ns:
                return duty
        return 0.0


def heater_at(cmd_t_ns: np.ndarray, cmd_duty: np.ndarray, frame_t_ns: np.ndarray) -> np.ndarray:
    """:meth:`HeaterTrack.at` for whole arrays (commands sorted by time): for offline use."""
    cmd_t_ns = np.asarray(cmd_t_ns, dtype=np.int64)
    i = np.searchsorted(cmd_t_ns, np.asarray(frame_t_ns, dtype=np.int64) - HEATER_LAG_NS, "right")
    duty = np.concatenate([[0.0], np.asarray(cmd_duty, dtype=np.float64)])
    return duty[i]


@dataclass
class _Slot:
    index: int
    since_reset: int = 0
    calibration: Calibration | None = None
    rest_sum: np.ndarray | None = None
    rest_n: int = 0

    @property
    def settled(self) -> bool:
        return self.rest_sum is None


_WARM_POUCH = ((10.0, 10.0, 0.0), (10.0, -10.0, 0.0), (0.0, 0.0, 1.0), (-10.0, 10.0, 0.0),
               (-10.0, -10.0, 0.0))  # fmt: skip
"""A 20 mm pouch at rest, 1 mm high: the synthetic frames of :meth:`Estimator.warm`."""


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
        self._per_pouch: dict[str, float] = {}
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

    def warm(self) -> None:
        """Send synthetic frames down the whole path once, on scratch state.

        ``prepare`` compiles the reservoir's kernels; this also loads (or, on a fresh
        machine, compiles) the intake's, the calibration's and the encoder's, so the
        first real frame is not the slow one. Nothing of this estimator changes.
        """
        scratch = Estimator(
            self.model, msgspec.structs.replace(self.config, pouches=[], max_pouches=1)
        )
        for k in range(self.config.pose_frames + self.model.reservoir.spec.tau + 2):
            markers: list = [list(m) for m in _WARM_POUCH]
            if k == self.config.pose_frames:
                markers[CORNERS[0]] = None  # the occlusion repair, too
            frame = MarkerFrame(pouch="warm-up", seq=k, t_ns=(k + 1) * 8_333_333, markers=markers)
            out = scratch.process("lpm/warm-up/markers", encode(frame))
            if isinstance(out, Rejected):
                raise RuntimeError(f"warm-up frame {k} rejected: {out.reason}: {out.detail}")
            encode(out)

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
            self._start_calibration(slot)
        elif a.restart:
            if self._moved(slot, a.markers):
                self._start_calibration(slot)
            else:
                self._reset(slot, a.pouch)
        if not slot.settled:
            self._calibrate(slot, a.pouch, a.markers)

        heater = self.heater.at(a.pouch, a.frame.t_ns) if self.model.encoding.heater else 0.0
        markers, heights = self._stream.update(slot.index, a.markers, heater)
        slot.since_reset += 1

        rest = float(self._stream.rest_heights[slot.index])
        dv_dh = self._dv_dh(a.pouch)
        # One tolist() each: indexing and float() per horizon cost more than the readout itself.
        per_horizon = zip(self.model.horizons, self._horizons_s, markers.tolist(),
                          heights.tolist(), strict=True)  # fmt: skip
        preds = [
            Prediction(horizon_frames=h, horizon_s=hs, markers=m, height_mm=z, volume_ul=z * dv_dh)
            for h, hs, m, z in per_horizon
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
                warming_up=slot.since_reset <= self.model.washout or not slot.settled,
                gap=a.gap,
                filled=a.filled,
                relabelled=a.relabelled,
            ),
        )

    def _start_calibration(self, slot: _Slot) -> None:
        slot.rest_sum, slot.rest_n = np.zeros((5, 3)), 0

    def _calibrate(self, slot: _Slot, pouch: str, markers: np.ndarray) -> None:
        """Average the first frames into the calibration; restart the reservoir when it settles."""
        slot.rest_sum += markers
        slot.rest_n += 1
        done = slot.rest_n >= self.config.pose_frames
        if slot.rest_n == 1 or done:
            slot.calibration = calibrate(slot.rest_sum / slot.rest_n)
            self._reset(slot, pouch)
        if done:
            slot.rest_sum = None

    def _reset(self, slot: _Slot, pouch: str) -> None:
        cal = slot.calibration
        rest = self.config.rest_height_mm.get(pouch, cal.rest_height_mm)
        self._stream.reset(slot.index, cal.rot, cal.origin, rest, cal.rest_local)
        slot.since_reset = 0

    def _moved(self, slot: _Slot, markers: np.ndarray) -> bool:
        """Have the corners left their calibrated places (by more than the corners' play)?"""
        cal = slot.calibration
        rest = to_global(cal.rest_local, cal.rot, cal.origin)
        corners = list(CORNERS)
        return bool(np.max(np.abs(markers[corners] - rest[corners])) > self.config.moved_mm)

    def _dv_dh(self, pouch: str) -> float:
        dv_dh = self._per_pouch.get(pouch)
        if dv_dh is None:
            dv_dh = self._per_pouch[pouch] = volume_per_mm(self.config.geometry_of(pouch))
        return dv_dh
