"""The estimator without the bus: marker frames in, Estimates out, for many pouches.

Everything the daemon does to a frame — judge and calibrate it (:mod:`.intake`), step
that pouch's reservoir and read out every horizon (:mod:`..core.streaming`), measure
and predict height and volume — and nothing about threads or Zenoh. The daemon, replay
and the closed-loop simulation run this same code, so a live estimate and an offline
one of the same frame are the same numbers.
"""

from __future__ import annotations

import msgspec

from ..bus.messages import CORNERS, Estimate, Flags, MarkerFrame, Prediction, encode
from ..core.geometry import volume_per_mm
from ..core.model import Model
from ..core.streaming import StreamingModel
from .config import EstimatorConfig
from .heater import HeaterTrack
from .intake import Accepted, Intake, Rejected

__all__ = ["Estimator", "intake_for"]


def intake_for(config: EstimatorConfig, fps: float) -> Intake:
    """The intake an estimator with ``config`` judges frames with (the offline reader's too)."""
    return Intake(config.intake_options(fps))


_WARM_POUCH = ((10.0, 10.0, 0.0), (10.0, -10.0, 0.0), (0.0, 0.0, 1.0), (-10.0, 10.0, 0.0),
               (-10.0, -10.0, 0.0))  # fmt: skip
"""A 20 mm pouch at rest, 1 mm high: the synthetic frames of :meth:`Estimator.warm`."""


class Estimator:
    """Frames in, Estimates out; one reservoir slot per pouch, given on its first frame."""

    def __init__(self, model: Model, config: EstimatorConfig | None = None) -> None:
        self.config = config or EstimatorConfig()
        self.intake = intake_for(self.config, model.fps)
        self.heater = HeaterTrack()
        self._slots: dict[str, int] = {}
        self._since_reset: list[int] = []
        self._dv_dh: list[float] = []
        self.use(model)

    @property
    def pouches(self) -> list[str]:
        return list(self._slots)

    def prepare(self, model: Model) -> StreamingModel:
        """Per-pouch state for ``model``, its kernels compiled and run once (slow only here)."""
        stream = StreamingModel(model, self.config.max_pouches)
        stream.warm()
        return stream

    def use(self, model: Model, stream: StreamingModel | None = None) -> None:
        """Serve ``model`` from the next frame on; every pouch starts again with a washout."""
        self.model, self._stream = model, stream or self.prepare(model)
        self._horizons_s = [h / model.fps for h in model.horizons]
        self._slots.clear()
        self._since_reset.clear()
        self._dv_dh.clear()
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
        """Judge one frame and, if it is accepted, estimate it (``publish_ns`` left to the
        publisher, who stamps it when it puts)."""
        judged = self.intake.judge(key_expr, payload)
        if isinstance(judged, Rejected):
            return judged
        return self._estimate(judged)

    def _estimate(self, a: Accepted) -> Estimate:
        slot = self._slots.get(a.pouch)
        if slot is None:
            slot = self._slots[a.pouch] = len(self._slots)
            self._since_reset.append(0)
            self._dv_dh.append(volume_per_mm(self.config.geometry_of(a.pouch)))
        cal = a.calibration
        if a.reset:
            self._stream.reset(slot, cal.rot, cal.origin, cal.rest_height_mm, cal.rest_local)
            self._since_reset[slot] = 0
        heater = self.heater.at(a.pouch, a.frame.t_ns) if self.model.encoding.heater else 0.0
        markers, heights = self._stream.update(slot, a.markers, heater)
        self._since_reset[slot] += 1

        dv_dh = self._dv_dh[slot]
        # One tolist() each: indexing and float() per horizon cost more than the readout itself.
        per_horizon = zip(self.model.horizons, self._horizons_s, markers.tolist(),
                          heights.tolist(), strict=True)  # fmt: skip
        preds = [
            Prediction(horizon_frames=h, horizon_s=hs, markers=m, height_mm=z, volume_ul=z * dv_dh)
            for h, hs, m, z in per_horizon
        ]
        h_now = a.height_mm - cal.rest_height_mm
        return Estimate(
            pouch=a.pouch,
            seq=a.frame.seq,
            t_ns=a.frame.t_ns,
            publish_ns=0,
            model_id=self.model.model_id,
            height_mm=h_now,
            volume_ul=h_now * dv_dh,
            predictions=preds,
            flags=Flags(
                warming_up=self._since_reset[slot] <= self.model.washout or not a.settled,
                gap=a.gap,
                filled=a.filled,
                relabelled=a.relabelled,
            ),
        )
