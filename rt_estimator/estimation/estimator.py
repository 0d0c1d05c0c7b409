"""The estimator without the bus: marker frames in, estimates out, for many pouches.

Everything the daemon does to frames — judge and calibrate them (:mod:`.intake`), step
each pouch's reservoir and read out every horizon (:mod:`..core.streaming`), measure and
predict height and volume — and nothing about threads or Zenoh. A per-pouch frame is a
batch of one, a rig frame one batch of its pouches, and frames drained together one
batch too: the same kernels either way, so a live estimate, a replayed one and an
offline one of the same frame are the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import msgspec
import numba as nb
import numpy as np

from ..bus.messages import (
    CORNERS,
    Estimate,
    Flags,
    MarkerFrame,
    Prediction,
    RigEstimate,
    RigFrame,
    RigPouch,
    encode,
)
from ..core.geometry import volume_per_mm
from ..core.model import Model
from ..core.streaming import StreamingModel
from .config import EstimatorConfig
from .heater import HeaterTrack
from .intake import GAP, RELABELLED, RESET, Batch, Intake, Rejected

__all__ = ["MAX_BATCH", "Estimator", "Stepped", "intake_for"]

MAX_BATCH = 1024
"""Frames the model steps in one call at most (its scratch is sized for it)."""


def intake_for(config: EstimatorConfig, fps: float) -> Intake:
    """The intake an estimator with ``config`` judges frames with (the offline reader's too)."""
    return Intake(config.intake_options(fps))


@dataclass(slots=True)
class Stepped:
    """The accepted frames of a batch, estimated: row j answers ``batch`` row ``rows[j]``."""

    batch: Batch
    rows: np.ndarray
    height_mm: np.ndarray
    """(k,) measured centre heights above each pouch's rest height."""
    volume_ul: np.ndarray
    markers: np.ndarray
    """(k, n_h, 5, 3) predicted markers, capture coordinates."""
    heights: np.ndarray
    """(k, n_h) predicted centre heights above the rest height."""
    dv_dh: np.ndarray
    """(k,) µL per mm of each pouch."""
    warming_up: np.ndarray
    orientation_pending: np.ndarray
    """(k,) the pouch's height sign still rests on a prior (it has not inflated yet)."""

    def __len__(self) -> int:
        return len(self.rows)


_WARM_POUCH = ((10.0, 10.0, 0.0), (10.0, -10.0, 0.0), (0.0, 0.0, 1.0), (-10.0, 10.0, 0.0),
               (-10.0, -10.0, 0.0))  # fmt: skip
"""A 20 mm pouch at rest, 1 mm high: the synthetic frames of :meth:`Estimator.warm`."""


class Estimator:
    """Frames in, estimates out; one reservoir slot per pouch (the intake's slot)."""

    def __init__(self, model: Model, config: EstimatorConfig | None = None) -> None:
        self.config = config or EstimatorConfig()
        self.intake = intake_for(self.config, model.fps)
        self.heater = HeaterTrack(self.config.max_pouches)
        n = self.config.max_pouches
        self._since_reset = np.zeros(n, dtype=np.int64)
        self._dv_dh = np.zeros(n)
        self.use(model)

    @property
    def pouches(self) -> list[str]:
        return self.intake.pouches

    def prepare(self, model: Model) -> StreamingModel:
        """Per-pouch state for ``model``, its kernels compiled and run once (slow only here)."""
        stream = StreamingModel(model, self.config.max_pouches, max_batch=MAX_BATCH,
                                threads=self.config.threads)  # fmt: skip
        stream.warm()
        return stream

    def use(self, model: Model, stream: StreamingModel | None = None) -> None:
        """Serve ``model`` from the next frame on; every pouch starts again with a washout."""
        self.model, self._stream = model, stream or self.prepare(model)
        self._horizons_s = [h / model.fps for h in model.horizons]
        self.intake.forget()

    def warm(self) -> None:
        """Send synthetic frames down every path once (per-pouch and rig), on scratch state.

        ``prepare`` compiles the reservoir's kernels; this also loads (or, on a fresh
        machine, compiles) the intake's, the calibration's and the encoder's, so the
        first real frame is not the slow one. Nothing of this estimator changes.
        """
        scratch = Estimator(
            self.model, msgspec.structs.replace(self.config, pouches=[], max_pouches=2)
        )
        for k in range(self.config.pose_frames + self.model.reservoir.spec.tau + 2):
            markers: list = [list(m) for m in _WARM_POUCH]
            if k == self.config.pose_frames:
                markers[CORNERS[0]] = None  # the occlusion repair, too
            t_ns = (k + 1) * 8_333_333
            frame = MarkerFrame(pouch="warm-up", seq=k, t_ns=t_ns, markers=markers)
            out = scratch.process("lpm/warm-up/markers", encode(frame))
            if isinstance(out, Rejected):
                raise RuntimeError(f"warm-up frame {k} rejected: {out.reason}: {out.detail}")
            encode(out)
            rig = RigFrame(rig="warm-up", seq=k, t_ns=t_ns,
                           pouches=[RigPouch(pouch="warm-rig", markers=markers)])  # fmt: skip
            stepped = scratch.process_rig("lpm/rig/warm-up/markers", encode(rig))
            if isinstance(stepped, Rejected) or not len(stepped):
                raise RuntimeError(f"warm-up rig frame {k} refused")
            encode(scratch.rig_estimate("warm-up", stepped, markers=True))
            scratch.estimates(stepped)

    # ---- frames in -------------------------------------------------------------------------

    def process(self, key_expr: str, payload: bytes, now_ns: int = 0) -> Estimate | Rejected:
        """Judge one per-pouch frame and, if it is accepted, estimate it.

        ``now_ns``: the receiver's clock, for the timestamp checks (0: none, offline).
        ``publish_ns`` is left to the publisher, who stamps it when it puts.
        """
        batch = self.intake.judge_one(key_expr, payload, now_ns)
        if isinstance(batch, Rejected):
            return batch
        if batch.rejected:
            return batch.rejected[0]
        return self.estimates(self.step(batch))[0]

    def process_rig(self, key_expr: str, payload: bytes, now_ns: int = 0) -> Stepped | Rejected:
        """Judge and estimate one rig frame: all its pouches in one batch."""
        batch = self.intake.judge_rig(key_expr, payload, now_ns)
        return batch if isinstance(batch, Rejected) else self.step(batch)

    def process_frames(self, frames: list[MarkerFrame], now_ns: int = 0) -> Stepped:
        """Per-pouch frames that arrived together (decoded, keys checked), as one batch."""
        batch = self.intake.judge_frames([f.pouch for f in frames], [f.seq for f in frames],
                                         [f.t_ns for f in frames], [f.markers for f in frames],
                                         now_ns)  # fmt: skip
        return self.step(batch)

    def step(self, batch: Batch) -> Stepped:
        """Step the reservoir of every accepted frame of ``batch`` and read out its horizons.

        A rig's tick with nothing to reset or refuse (``batch.events`` 0, the common case)
        costs a fixed number of array operations, whatever its size: the per-pouch work is
        in the kernels.
        """
        rows = batch.accepted
        every = len(rows) == len(batch.pouches)
        slots = batch.slots if every else batch.slots[rows]
        pouches = batch.pouches
        stream, intake = self._stream, self.intake
        if batch.events:  # a new pouch, calibration, gap
            for j in batch.has(RESET)[rows].nonzero()[0].tolist():
                s, pouch = int(slots[j]), pouches[rows[j]]
                cal = intake.calibration(s)
                stream.reset(s, cal.rot, cal.origin, cal.rest_height_mm, cal.rest_local)
                self._since_reset[s] = 0
                self._dv_dh[s] = volume_per_mm(self.config.geometry_of(pouch))
        markers, heights = self._update(
            slots, batch.markers if every else batch.markers[rows], self._heater(batch, rows)
        )
        since = _count_frames(self._since_reset, slots)
        rest = stream.rest_heights[slots]
        dv_dh = self._dv_dh[slots]
        h_now = batch.height_mm[rows] - rest
        warming = (since <= self.model.washout) | intake.unsettled_many(slots)
        pending = intake.orientation_pending_many(slots)
        return Stepped(batch, rows, h_now, h_now * dv_dh, markers, heights, dv_dh, warming,
                       pending)  # fmt: skip

    def _heater(self, batch: Batch, rows: np.ndarray) -> np.ndarray:
        """Each accepted frame's heater level (0 for every frame until a command is heard)."""
        if not (self.model.encoding.heater and len(self.heater)):
            return np.zeros(len(rows))
        at, pouches = self.heater.at, batch.pouches
        return np.array([at(pouches[r], t) for r, t in zip(rows.tolist(),
                                                            batch.t_ns[rows].tolist(),
                                                            strict=True)])  # fmt: skip

    def _update(self, slots, markers, heater) -> tuple[np.ndarray, np.ndarray]:
        """The model's predictions for the batch, in chunks of :data:`MAX_BATCH` (copies: the
        model's buffers are its next call's)."""
        n = len(slots)
        if n <= MAX_BATCH:
            _, m, h = self._stream.update_many(slots, markers, heater)
            return m.copy(), h.copy()
        n_h = len(self.model.horizons)
        out_m, out_h = np.empty((n, n_h, 5, 3)), np.empty((n, n_h))
        for a in range(0, n, MAX_BATCH):
            b = min(n, a + MAX_BATCH)
            _, m, h = self._stream.update_many(slots[a:b], markers[a:b], heater[a:b])
            out_m[a:b], out_h[a:b] = m, h
        return out_m, out_h

    # ---- estimates out ---------------------------------------------------------------------

    def estimates(self, st: Stepped) -> list[Estimate]:
        """One :class:`Estimate` per estimated frame (``publish_ns`` 0: the publisher stamps)."""
        b, rows, out = st.batch, st.rows, []
        model_id, horizons, horizons_s = self.model.model_id, self.model.horizons, self._horizons_s
        # One tolist() per column: indexing and float() per value cost more than the readout.
        heights, markers = st.heights.tolist(), st.markers.tolist()
        h_now, v_now, dv_dh = st.height_mm.tolist(), st.volume_ul.tolist(), st.dv_dh.tolist()
        seq, t_ns, warming = b.seq[rows].tolist(), b.t_ns[rows].tolist(), st.warming_up.tolist()
        pending = st.orientation_pending.tolist()
        flags, filled = b.flags[rows].tolist(), b.filled[rows].tolist()
        for j, r in enumerate(rows.tolist()):
            k, f, bits = dv_dh[j], flags[j], filled[j]
            preds = [
                Prediction(horizon_frames=h, horizon_s=hs, markers=m, height_mm=z, volume_ul=z * k)
                for h, hs, m, z in zip(horizons, horizons_s, markers[j], heights[j], strict=True)
            ]
            out.append(Estimate(
                pouch=b.pouches[r], seq=seq[j], t_ns=t_ns[j], publish_ns=0, model_id=model_id,
                height_mm=h_now[j], volume_ul=v_now[j], predictions=preds,
                flags=Flags(warming_up=warming[j], gap=bool(f & GAP),
                            filled=[i for i in range(5) if bits >> i & 1] if bits else [],
                            relabelled=bool(f & RELABELLED), orientation_pending=pending[j]),
            ))  # fmt: skip
        return out

    def rig_estimate(self, rig: str, st: Stepped, *, markers: bool) -> RigEstimate:
        """The one message of a rig frame: columns per pouch (``markers``: predicted markers)."""
        b = st.batch
        rows = st.rows
        refused: dict[str, list[str]] = {}
        for r in b.rejected:
            if r.pouch is not None:
                refused.setdefault(r.reason, []).append(r.pouch)
        seq = int(b.seq[0]) if len(b.seq) else 0
        t_ns = int(b.t_ns[0]) if len(b.t_ns) else 0
        return RigEstimate(
            rig=rig, seq=seq, t_ns=t_ns, publish_ns=0, model_id=self.model.model_id,
            horizons_frames=list(self.model.horizons), horizons_s=self._horizons_s,
            pouches=[b.pouches[r] for r in rows.tolist()],
            height_mm=st.height_mm.tolist(), volume_ul=st.volume_ul.tolist(),
            predicted_height_mm=st.heights.tolist(),
            predicted_volume_ul=(st.heights * st.dv_dh[:, None]).tolist(),
            predicted_markers=st.markers.tolist() if markers else None,
            warming_up=st.warming_up.nonzero()[0].tolist(),
            gap=b.has(GAP)[rows].nonzero()[0].tolist() if b.events else [],
            filled=b.filled[rows].nonzero()[0].tolist(),
            relabelled=b.has(RELABELLED)[rows].nonzero()[0].tolist(),
            orientation_pending=st.orientation_pending.nonzero()[0].tolist(),
            refused=refused,
        )  # fmt: skip


@nb.njit(cache=True)
def _count_frames(since_reset: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """Count one more frame for each slot, in order (a slot may come twice in drained
    frames); each frame's count since its slot's reset."""
    out = np.empty(slots.shape[0], dtype=np.int64)
    for j in range(slots.shape[0]):
        since_reset[slots[j]] += 1
        out[j] = since_reset[slots[j]]
    return out
