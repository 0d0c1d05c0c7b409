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
from typing import NamedTuple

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
from ..bus.rigframe import rig_rows
from ..core.geometry import volume_per_mm
from ..core.model import Model
from ..core.streaming import StreamingModel
from .calibration import RigCalibration
from .config import EstimatorConfig, kernel_threads
from .heater import HeaterTrack
from .intake import GAP, RELABELLED, RESET, UNSETTLED, Batch, Intake, Rejected

__all__ = ["MAX_BATCH", "Estimator", "PouchState", "Stepped", "intake_for"]

MAX_BATCH = 1024
"""Frames the model steps in one call at most (its scratch is sized for it)."""


def intake_for(config: EstimatorConfig, fps: float,
               calibration: RigCalibration | None = None) -> Intake:  # fmt: skip
    """The intake an estimator with ``config`` judges frames with (the offline reader's too);
    ``calibration``: what a calibration file knows of the pouches."""
    return Intake(config.intake_options(fps, calibration))


@dataclass(slots=True)
class Stepped:
    """The accepted frames of a batch, estimated: row j answers ``batch`` row ``rows[j]``."""

    batch: Batch
    rows: np.ndarray
    measured: np.ndarray
    """(3, k): each frame's measured centre height above its pouch's rest height, its
    volume (µL) and its pouch's µL per mm."""
    markers: np.ndarray
    """(k, n_h, 5, 3) predicted markers, capture coordinates."""
    heights: np.ndarray
    """(k, n_h) predicted centre heights above the rest height."""
    frames: np.ndarray
    """(7, k) int64: each frame's seq, t_ns, flags, filled markers (bits), warming up (0/1),
    orientation pending (0/1: the pouch's height sign still rests on a prior), rest pending
    (0/1: it sank below its rest, which is taken again once it cools). Where either is
    pending, the measured and predicted heights and volumes are NaN (null on the wire)."""

    def __len__(self) -> int:
        return len(self.rows)

    height_mm = property(lambda self: self.measured[0])
    volume_ul = property(lambda self: self.measured[1])
    dv_dh = property(lambda self: self.measured[2])
    warming_up = property(lambda self: self.frames[4] != 0)
    orientation_pending = property(lambda self: self.frames[5] != 0)
    rest_pending = property(lambda self: self.frames[6] != 0)


_WARM_POUCH = ((10.0, 10.0, 0.0), (10.0, -10.0, 0.0), (0.0, 0.0, 1.0), (-10.0, 10.0, 0.0),
               (-10.0, -10.0, 0.0))  # fmt: skip
"""A 20 mm pouch at rest, 1 mm high: the synthetic frames of :meth:`Estimator.warm`."""


class PouchState(NamedTuple):
    """One pouch's reservoir state and pose, copied (:meth:`Estimator.pouch_state`)."""

    ring: np.ndarray
    """(τ, N) the reservoir's delay line."""
    t: int
    """Frames since its reset."""
    pose: np.ndarray
    """(4, 3): the local axes (rows), then the origin, in capture coordinates."""
    rest_local: np.ndarray
    """(15,) rest markers in the local frame."""
    rest_height_mm: float
    dv_dh: float
    """µL per mm of centre height."""


class Estimator:
    """Frames in, estimates out; one reservoir slot per pouch (the intake's slot)."""

    adapt = None
    """A :class:`.adapt.Tap` that sees every estimated frame (None: no learning while serving)."""

    def __init__(self, model: Model, config: EstimatorConfig | None = None,
                 calibration: RigCalibration | None = None) -> None:  # fmt: skip
        self.config = config or EstimatorConfig()
        self.intake = intake_for(self.config, model.fps, calibration)
        self.heater = self.intake.heater = HeaterTrack(self.config.max_pouches)
        n = self.config.max_pouches
        self._since_reset = np.zeros(n, dtype=np.int64)
        self._dv_dh = np.zeros(n)
        self._no_heat: dict[int, np.ndarray] = {}
        self.use(model)

    @property
    def pouches(self) -> list[str]:
        return self.intake.pouches

    def prepare(self, model: Model) -> StreamingModel:
        """Per-pouch state for ``model``, its kernels compiled and run once (slow only here)."""
        threads = kernel_threads(self.config.threads)
        if self.config.threads == "auto":  # NUMBA_NUM_THREADS may allow fewer
            threads = min(threads, nb.config.NUMBA_NUM_THREADS)
        stream = StreamingModel(model, self.config.max_pouches, max_batch=MAX_BATCH,
                                threads=threads)  # fmt: skip
        stream.warm()
        return stream

    def use(self, model: Model, stream: StreamingModel | None = None) -> None:
        """Serve ``model`` from the next frame on; every pouch starts again with a washout."""
        self.model, self._stream = model, stream or self.prepare(model)
        self._horizons = list(model.horizons)
        self._horizons_s = [h / model.fps for h in model.horizons]
        self._heated = model.encoding.heater
        self.intake.forget()
        if self.adapt is not None:
            self.adapt.forget()

    def prepare_readout(self, model: Model) -> tuple[np.ndarray, np.ndarray]:
        """``model``'s readout as the served stream takes it, for :meth:`use_readout`
        (slow only here: call it off the frame path)."""
        return self._stream.prepare_readout(model)

    def use_readout(self, model: Model, prepared: tuple[np.ndarray, np.ndarray] | None) -> None:
        """Serve ``model``, a readout of the served reservoir (learning while serving,
        :mod:`.adapt`), from the next frame on, every pouch's state kept: no washout."""
        self._stream.use_readout(model, prepared)
        self.model = model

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
        rig_rows(encode(rig), 0)  # the scanner a live newcomer rig's ticks are read with

    def pouch_state(self, pouch: str) -> PouchState | None:
        """A copy of one pouch's reservoir state and pose (None: not seen, or reset since its
        last frame): what a model-predictive controller rolls forward under its plans."""
        slot, st = self.intake.slot(pouch), self._stream
        if slot is None or st.t[slot] == 0:
            return None
        return PouchState(st.ring_of(slot), int(st.t[slot]),
                          st.poses[slot].copy(), st.rest_locals[slot].copy(),
                          float(st.rest_heights[slot]), float(self._dv_dh[slot]))  # fmt: skip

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

    def process_frames(self, frames: list[MarkerFrame], now_ns: int = 0) -> list[Stepped]:
        """Per-pouch frames that arrived together (decoded, keys checked), in as few batches
        as they allow: a pouch's second frame starts the next batch, since its calibration
        and a reset take effect frame by frame (so each estimate is the one it gets alone)."""
        judge, step = self.intake.judge_many, self.step
        if len(frames) == 1:
            return [step(judge(frames, now_ns))]
        out, start, seen = [], 0, set()
        for i, f in enumerate(frames):
            if f.pouch in seen:
                out.append(step(judge(frames[start:i], now_ns)))
                start, seen = i, set()
            seen.add(f.pouch)
        out.append(step(judge(frames[start:], now_ns)))
        return out

    def step(self, batch: Batch) -> Stepped:
        """Step the reservoir of every accepted frame of ``batch`` and read out its horizons.

        A batch with nothing to reset or refuse (``batch.events`` 0, the common case: a
        rig's tick, or one pouch's frame) costs a fixed number of array operations,
        whatever its size: the per-pouch work is in the kernels.
        """
        rows, ints = batch.accepted, batch.ints
        if not len(rows):  # an empty tick, or every pouch refused: the model is not called
            n_h = len(self.model.horizons)
            return Stepped(batch, rows, np.empty((3, 0)), np.empty((0, n_h, 5, 3)),
                           np.empty((0, n_h)), np.empty((7, 0), dtype=np.int64))  # fmt: skip
        every = not batch.events or len(rows) == len(batch.pouches)
        slots = ints[0] if every else ints[0][rows]
        stream = self._stream
        if batch.events:  # a new pouch, calibration, gap
            for j in batch.has(RESET)[rows].nonzero()[0].tolist():
                s, pouch = int(slots[j]), batch.pouches[rows[j]]
                cal = self.intake.calibration(s)
                stream.reset(s, cal.rot, cal.origin, cal.rest_height_mm, cal.rest_local)
                self._since_reset[s] = 0
                self._dv_dh[s] = volume_per_mm(self.config.geometry_of(pouch))
        frames, heater = batch.markers if every else batch.markers[rows], self._heater(batch, rows)
        markers, heights = self._update(slots, frames, heater)
        st = Stepped(batch, rows, *_settle(self._since_reset, self.model.washout, rows,
                                           stream.rest_heights, self._dv_dh,
                                           self.intake.orientation_pending,
                                           self.intake.rest_pending, ints,
                                           batch.height_mm, markers, heights))  # fmt: skip
        if self.adapt is not None:
            self.adapt.observe(stream, slots, frames, heater, st.frames)
        return st

    def _heater(self, batch: Batch, rows: np.ndarray) -> np.ndarray:
        """Each accepted frame's heater level (0 for every frame until a command is heard)."""
        if not self._heated or batch.heater is None or not len(self.heater):
            n = len(rows)
            zeros = self._no_heat.get(n)
            if zeros is None:
                zeros = self._no_heat[n] = np.zeros(n)
                zeros.flags.writeable = False
            return zeros
        return np.nan_to_num(batch.heater[rows], nan=0.0)

    def _update(self, slots, markers, heater) -> tuple[np.ndarray, np.ndarray]:
        """The model's predictions for the batch, in chunks of :data:`MAX_BATCH` (up to that,
        views of the model's buffers, which are its next call's: :func:`_settle` copies)."""
        n = len(slots)
        if n <= MAX_BATCH:
            _, m, h = self._stream.update_many(slots, markers, heater)
            return m, h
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
        b, out = st.batch, []
        model_id, horizons, horizons_s = self.model.model_id, self.model.horizons, self._horizons_s
        # One tolist() per block: indexing and float() per value cost more than the readout.
        heights, markers = st.heights.tolist(), st.markers.tolist()
        h_now, v_now, dv_dh = st.measured.tolist()
        seq, t_ns, flags, filled, warming, pending, rest = st.frames.tolist()
        every = not b.events or len(st.rows) == len(b.pouches)
        pouches = b.pouches if every else [b.pouches[r] for r in st.rows.tolist()]
        for j, pouch in enumerate(pouches):
            k, f, bits = dv_dh[j], flags[j], filled[j]
            unknown = pending[j] == 1 or rest[j] == 1  # no height a subscriber could take
            preds = [
                Prediction(horizon_frames=h, horizon_s=hs, markers=m,
                           height_mm=None if unknown else z,
                           volume_ul=None if unknown else z * k)
                for h, hs, m, z in zip(horizons, horizons_s, markers[j], heights[j], strict=True)
            ]  # fmt: skip
            out.append(Estimate(
                pouch=pouch, seq=seq[j], t_ns=t_ns[j], publish_ns=0, model_id=model_id,
                height_mm=None if unknown else h_now[j], volume_ul=None if unknown else v_now[j],
                predictions=preds,
                flags=Flags(warming_up=warming[j] == 1, gap=bool(f & GAP),
                            filled=[i for i in range(5) if bits >> i & 1] if bits else [],
                            relabelled=bool(f & RELABELLED),
                            orientation_pending=pending[j] == 1, rest_pending=rest[j] == 1),
            ))  # fmt: skip
        return out

    def rig_estimate(self, rig: str, st: Stepped, *, markers: bool) -> RigEstimate:
        """The one message of a rig frame: columns per pouch (``markers``: predicted markers).

        Built from the arrays: one ``tolist()`` per column, the index lists from
        ``nonzero``, the pouch list the tick's own when every pouch was estimated. NaN (an
        unknown height: docs/intake.md) is encoded as JSON null.
        """
        b, rows = st.batch, st.rows
        every = not b.events or len(rows) == len(b.pouches)
        seq, t_ns = b.tick if b.tick is not None else (
            (int(b.seq[0]), int(b.t_ns[0])) if len(b.seq) else (0, 0))  # fmt: skip
        flags = st.frames[2]
        return RigEstimate(
            rig=rig, seq=seq, t_ns=t_ns, publish_ns=0, model_id=self.model.model_id,
            horizons_frames=self._horizons, horizons_s=self._horizons_s,
            pouches=b.pouches if every else [b.pouches[r] for r in rows.tolist()],
            height_mm=st.height_mm.tolist(), volume_ul=st.volume_ul.tolist(),
            predicted_height_mm=st.heights.tolist(),
            predicted_volume_ul=(st.heights * st.dv_dh[:, None]).tolist(),
            predicted_markers=st.markers.tolist() if markers else None,
            warming_up=np.flatnonzero(st.frames[4]).tolist(),
            gap=np.flatnonzero(flags & GAP).tolist() if b.events else [],
            filled=np.flatnonzero(st.frames[3]).tolist(),
            relabelled=np.flatnonzero(flags & RELABELLED).tolist(),
            orientation_pending=np.flatnonzero(st.frames[5]).tolist(),
            rest_pending=np.flatnonzero(st.frames[6]).tolist(),
            refused=b.refused(),
        )  # fmt: skip


@nb.njit(cache=True)
def _settle(since_reset, washout, rows, rest_heights, dv_dh, pending, rest_pending, ints,
            height_mm, markers, heights):  # fmt: skip
    """What a batch's estimates need but the model, in one pass over its k estimated frames
    (rows of :attr:`Batch.ints`): (measured (3, k), markers and heights copied out of the
    model's buffers, frames (7, k)); each frame counted since its slot's reset, in order
    (a slot may come twice in one batch). A pouch whose sign or rest is pending gets NaN
    heights and volumes, measured and predicted: unknown is not a number."""
    k = rows.shape[0]
    measured, frames = np.empty((3, k)), np.empty((7, k), dtype=np.int64)
    out_h = heights[:k].copy()
    for j in range(k):
        r = rows[j]
        s = ints[0, r]
        since_reset[s] += 1
        h = height_mm[r] - rest_heights[s]
        frames[0, j], frames[1, j] = ints[1, r], ints[2, r]  # seq, t_ns
        frames[2, j], frames[3, j] = ints[4, r], ints[5, r]  # flags, filled
        frames[4, j] = since_reset[s] <= washout or (ints[4, r] & UNSETTLED) != 0
        frames[5, j], frames[6, j] = pending[s], rest_pending[s]
        if pending[s] or rest_pending[s]:
            h = np.nan
            out_h[j, :] = np.nan
        measured[0, j], measured[1, j], measured[2, j] = h, h * dv_dh[s], dv_dh[s]
    return measured, markers[:k].copy(), out_h, frames
