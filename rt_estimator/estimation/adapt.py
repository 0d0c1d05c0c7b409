"""Learning while serving: the readout adapts to the rig it serves (DESIGN §17, docs/adapt.md).

Only a reservoir model's linear readout is trained, so its sufficient statistics can be
built from the live stream: the prediction made at frame t for t + H meets its target H
frames later. Three parts, none doing I/O or starting a thread:

- :class:`Tap`, on the frame path (:attr:`.estimator.Estimator.adapt`): per pouch, a ring of
  its last max(H) + 1 frames — their encoded coordinates, the features the readout saw (every
  ``every``-th frame, read from the served stream's state after its step) and whether each
  is a *measured* frame — and, as frame t + max(H)
  arrives, the (features(t), targets(t + H) for every H, coordinates(t)) pair it completes,
  into a buffer. One Numba call per batch; nothing else.
- :class:`Learner`, in the background: the pairs into three ridge sums with exponential
  forgetting (a time constant in seconds of frames), dealt out by blocks of time per pouch:
  4 of 6 blocks train, 1 chooses each output's β, 1 is held back to judge on. A solve fits
  a candidate readout and judges it on the held-back window against the serving readout and
  persistence (:class:`Judgement`); only a candidate that beats the first (and is worse at
  no horizon) and beats the second at every horizon there is adopted.
- :class:`Adaptation`: both for one :class:`.estimator.Estimator`, the adopted readout as a
  :class:`~..core.model.Model` with its provenance, and :meth:`Adaptation.run_offline`, the
  same code over recorded frames faster than real time (offline = live).

A *measured* frame is one the intake flagged neither warming up, nor after a gap, nor with
its height sign or rest still pending (every flag row of :attr:`.estimator.Stepped.frames`
from the warming-up one on); a target must also have no marker filled in. Targets are the
encoded local coordinates, what the readout was trained on.

Two spaces (``[adapt] space``): ``full`` refits the readout from the reservoir's features
(O(F²) per row, F = N + 1: rows are taken every 16th frame) and reduces it to the served
rank; ``modes`` refits only the map from a reduced-rank readout's r modes to the outputs
(r + 1 features: nearly free, but it cannot leave the modes the base model chose). The
numbers behind the default are in docs/adapt.md.
"""

from __future__ import annotations

import datetime
import math
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numba as nb
import numpy as np

from ..bus.messages import AdaptState
from ..core.lowrank import output_weights, reduce_rank
from ..core.model import Model
from ..core.readout import DEFAULT_BETAS, N_COORDS, RidgeAccumulator, select_beta
from ..core.streaming import StreamingModel
from .config import AdaptConfig
from .intake import GAP, RESET

__all__ = [
    "CENTRE_Z",
    "ROLES",
    "Adaptation",
    "Judgement",
    "Learner",
    "Pairs",
    "Space",
    "Tap",
    "space_of",
]

Space = Literal["full", "modes"]

CENTRE_Z = 3 * 2 + 2
"""Index of the centre marker's local z, the height coordinate, in each 15-block of outputs."""

ROLES = ("train", "train", "train", "train", "validation", "held_back")
"""What each block of a pouch's frames serves, in turn (block k of slot s: ROLES[(k + s) % 6])."""

EVERY = 16
"""Frames between two rows of a pouch by default (7.5 rows/s at 120 Hz): frames a few ms
apart are nearly the same row, and each row reads the pouch's whole state (measured:
bench/results/adapt.md, the cost at N = 1000)."""

MAX_PAIRS = 1 << 14
"""Pairs the frame path buffers for the background at most (then they are dropped, counted)."""


def space_of(config: AdaptConfig, model: Model) -> Space:
    """The space ``config`` asks for on ``model`` ("modes" needs a reduced-rank readout)."""
    if config.space == "modes" and not model.readout_rank:
        raise ValueError("adapt.space = 'modes' needs a model with a reduced-rank readout")
    if config.space == "auto":
        return "modes" if model.readout_rank else "full"
    return config.space


def _every(config: AdaptConfig, space: Space) -> int:
    return config.every or EVERY


# ---- the frame path --------------------------------------------------------------------------


@dataclass
class Pairs:
    """Completed (features, targets) pairs: row i of each array is one pair."""

    features: np.ndarray
    """(n, F') the readout's features at t, without the constant."""
    targets: np.ndarray
    """(n, 15 · n_h + 15): the encoded coordinates at t + H for each H, then at t."""
    slots: np.ndarray
    t_ns: np.ndarray
    """Capture time of frame t."""

    def __len__(self) -> int:
        return len(self.slots)


class Tap:
    """The frame path's part: rings of each pouch's recent frames, and the pairs they complete.

    :meth:`observe` (after each batch) is what :class:`.estimator.Estimator` calls, under
    the lock that serialises its frames; it reads each pouch's features from the served
    stream's state (x(t) after the frame, the encoded inputs with a direct-input readout;
    through the left factor in the mode space). :meth:`drain` is the background's, under
    this tap's own lock. :meth:`forget` (a model reload) stops it until the adaptation is
    built again for the new model.
    """

    def __init__(self, model: Model, capacity: int, space: Space, every: int,
                 max_pairs: int = MAX_PAIRS) -> None:  # fmt: skip
        self.space, self.every = space, every
        self.horizons = np.asarray(model.horizons, dtype=np.int64)
        h_max = int(self.horizons.max())
        ring, f_ring = h_max + 1, h_max // every + 1
        n_full = len(model.w_out) - 1
        self.n_features = model.readout_rank if space == "modes" else n_full
        k = N_COORDS * (len(self.horizons) + 1)
        enc = model.encoding
        self._scale = np.asarray([*enc.scale[:N_COORDS], enc.heater_scale], dtype=np.float64)
        self._direct = n_full - model.spec.n_units  # encoded inputs in the features (0: none)
        # The left factor transposed: each mode a contiguous row, a dot product the SIMD
        # lanes share (3.4x the row-by-row sums it replaced).
        self._left = (np.ascontiguousarray(model.readout_factors[0].T) if space == "modes"
                      else np.zeros((0, 0)))  # fmt: skip
        # Per slot (np.zeros: pages of slots never used are never touched).
        self._seq = np.full((capacity, ring), -1, dtype=np.int64)
        self._t = np.zeros((capacity, ring), dtype=np.int64)
        self._epoch_at = np.zeros((capacity, ring), dtype=np.int64)
        self._good = np.zeros((capacity, ring), dtype=np.bool_)
        self._z = np.zeros((capacity, ring, N_COORDS))
        self._fseq = np.full((capacity, f_ring), -1, dtype=np.int64)
        self._fepoch = np.zeros((capacity, f_ring), dtype=np.int64)
        self._f = np.zeros((capacity, f_ring, self.n_features))
        self._epoch = np.zeros(capacity, dtype=np.int64)
        self._last = np.full(capacity, -1, dtype=np.int64)
        self._work = np.zeros(n_full)
        # The pairs waiting for the background, and the counts: [waiting, dropped, total].
        self._out_f = np.zeros((max_pairs, self.n_features))
        self._out_y = np.zeros((max_pairs, k))
        self._out_m = np.zeros((2, max_pairs), dtype=np.int64)
        self._n = np.zeros(3, dtype=np.int64)
        self.lock = threading.Lock()
        self.stale = False
        """Set by :meth:`forget`: the model changed, this tap no longer fits it."""

    @property
    def pairs(self) -> int:
        """Pairs completed since start."""
        return int(self._n[2])

    @property
    def dropped(self) -> int:
        return int(self._n[1])

    def forget(self) -> None:
        self.stale = True

    def observe(self, stream: StreamingModel, slots: np.ndarray, markers: np.ndarray,
                heater: np.ndarray, frames: np.ndarray) -> None:  # fmt: skip
        """A batch's estimated frames (:attr:`.estimator.Stepped.frames`) into the rings,
        after the stream stepped them (each slot at most once a batch for its features)."""
        if self.stale:
            return
        self._observe(
            slots, frames, markers, heater, stream.ring, stream.t, stream.poses, stream.rest_locals
        )

    def _observe(self, slots, frames, markers, heater, ring, t, poses, rest_locals) -> None:
        # One type per argument (a read-only or strided array would compile anew).
        slots, frames = np.require(slots, np.int64, "CW"), np.require(frames, np.int64, "CW")
        markers, heater = (
            np.require(markers, np.float64, "CW"),
            np.require(heater, np.float64, "CW"),
        )
        with self.lock:
            _observe(slots, frames, markers, heater, ring, t, poses,
                     rest_locals, self._left, self._direct, self._scale, self.horizons,
                     self.every, self._seq, self._t, self._epoch_at, self._good, self._z,
                     self._fseq, self._fepoch, self._f, self._epoch, self._last, self._work,
                     self._out_f, self._out_y, self._out_m, self._n)  # fmt: skip

    def warm(self, stream: StreamingModel) -> None:
        """Compile (or load) the frame path's kernel for both arithmetics a stream may hold
        (a precision check can fall back to float64): not on the first frame. Changes nothing."""
        empty = np.zeros(0, dtype=np.int64)
        for dtype in (np.float32, np.float64):
            self._observe(empty, np.zeros((7, 0), dtype=np.int64), np.zeros((0, 5, 3)),
                          np.zeros(0), stream.ring[:0].astype(dtype), stream.t, stream.poses,
                          stream.rest_locals)  # fmt: skip

    def drain(self) -> Pairs:
        """The pairs completed since the last drain (copies), and the buffer emptied."""
        with self.lock:
            n = int(self._n[0])
            out = Pairs(self._out_f[:n].copy(), self._out_y[:n].copy(),
                        self._out_m[0, :n].copy(), self._out_m[1, :n].copy())  # fmt: skip
            self._n[0] = 0
        return out


@nb.njit(cache=True, fastmath=True)
def _features(ring, t, slot, u, left_t, direct, work, out):
    """Slot ``slot``'s readout features after its frame: [x(t), (u)] into ``work``; into
    ``out`` as they are (full space), or through the left factor's modes (``left_t``, one
    a row, the bias last). Reassociated sums (fastmath): features, not served outputs."""
    tau, n_units, lanes = ring.shape[1], ring.shape[2], ring.shape[3]
    tile, lane, r = slot // lanes, slot % lanes, (max(t[slot], 1) - 1) % tau
    for c in range(n_units):
        work[c] = ring[tile, r, c, lane]
    for d in range(direct):
        work[n_units + d] = u[d]
    if left_t.shape[0] == 0:
        for c in range(out.shape[0]):
            out[c] = work[c]
        return
    n_f = work.shape[0]
    for k in range(out.shape[0]):
        acc = left_t[k, n_f]  # the bias
        for c in range(n_f):
            acc += work[c] * left_t[k, c]
        out[k] = acc


@nb.njit(cache=True)
def _observe(slots, frames, markers, heater, ring, t, poses, rest_l, left_t, direct, scale,
             horizons, every, seq_r, t_r, epoch_r, good_r, z_r, fseq_r, fepoch_r, f_r, epoch,
             last, work, out_f, out_y, out_m, n):  # fmt: skip
    """Each estimated frame j (slot ``slots[j]``, ``frames[:, j]``: seq, t_ns, flags, filled,
    then flags that each make it unmeasured) into its slot's rings; then the pair whose last
    target it is, if every frame of it is there, of this slot's current run, and measured."""
    ring_n, f_ring, n_f = seq_r.shape[1], f_r.shape[1], f_r.shape[2]
    h_max = 0
    for h in horizons:
        h_max = max(h_max, h)
    for j in range(slots.shape[0]):
        last[slots[j]] = j
    u = np.empty(scale.shape[0])
    for j in range(slots.shape[0]):
        s, seq, flags = slots[j], frames[0, j], frames[2, j]
        finite = np.isfinite(heater[j])
        for k in range(5):
            for a in range(3):
                finite = finite and np.isfinite(markers[j, k, a])
        if not finite:  # refused by the model: its slot did not step
            continue
        if flags & RESET:
            epoch[s] += 1  # a new run of the reservoir: nothing before pairs with what follows
        measured = (flags & GAP) == 0
        for r in range(4, frames.shape[0]):
            measured = measured and frames[r, j] == 0
        i = seq % ring_n
        seq_r[s, i], t_r[s, i], epoch_r[s, i] = seq, frames[1, j], epoch[s]
        good_r[s, i] = measured and frames[3, j] == 0  # a target must be seen, not filled
        rot, org = poses[s, :3], poses[s, 3]
        for k in range(5):
            for a in range(3):
                v = 0.0
                for c in range(3):
                    v += (markers[j, k, c] - org[c]) * rot[a, c]
                z_r[s, i, 3 * k + a] = u[3 * k + a] = (v - rest_l[s, 3 * k + a]) / scale[3 * k + a]
        if scale.shape[0] > N_COORDS:
            u[N_COORDS] = heater[j] / scale[N_COORDS]
        # Features every ``every`` frames, each slot at its own phase (seq + s): a tick of a
        # large rig takes a 1/every of its pouches' features, not all of them every 16th.
        if measured and (seq + s) % every == 0 and last[s] == j:
            fi = ((seq + s) // every) % f_ring
            fseq_r[s, fi], fepoch_r[s, fi] = seq, epoch[s]
            _features(ring, t, s, u, left_t, direct, work, f_r[s, fi])
        o = seq - h_max
        if o < 0 or (o + s) % every != 0:
            continue
        fi, io, e = ((o + s) // every) % f_ring, o % ring_n, epoch[s]
        if fseq_r[s, fi] != o or fepoch_r[s, fi] != e:
            continue
        complete = seq_r[s, io] == o and epoch_r[s, io] == e and good_r[s, io]
        for h in horizons:
            ih = (o + h) % ring_n
            complete = complete and seq_r[s, ih] == o + h and epoch_r[s, ih] == e and good_r[s, ih]
        if not complete:
            continue
        n[2] += 1
        p = n[0]
        if p == out_f.shape[0]:
            n[1] += 1
            continue
        for c in range(n_f):
            out_f[p, c] = f_r[s, fi, c]
        for k in range(horizons.shape[0]):
            ih = (o + horizons[k]) % ring_n
            for c in range(N_COORDS):
                out_y[p, N_COORDS * k + c] = z_r[s, ih, c]
        for c in range(N_COORDS):
            out_y[p, N_COORDS * horizons.shape[0] + c] = z_r[s, io, c]
        out_m[0, p], out_m[1, p] = s, t_r[s, io]
        n[0] = p + 1
    for j in range(slots.shape[0]):
        last[slots[j]] = -1


# ---- the background --------------------------------------------------------------------------


@dataclass
class Judgement:
    """A solve's outcome: the candidate readout, its scores on the held-back window, the verdict.

    NRMSE per horizon of the centre height coordinate; RMSE of every coordinate in mm.
    """

    adopt: bool
    reason: str
    readout: np.ndarray | None = None
    """Full space: W_out (F, K) as it would be served; modes: the right factor (r + 1, K)."""
    beta: np.ndarray | None = None
    nrmse_serving: list[float] = field(default_factory=list)
    nrmse_candidate: list[float] = field(default_factory=list)
    nrmse_persistence: list[float] = field(default_factory=list)
    rmse_mm: dict[str, float] = field(default_factory=dict)
    """Every coordinate and horizon pooled: ``serving``, ``candidate``, ``persistence``."""
    gain: float = 0.0
    """1 − the candidate's RMSE of the centre height coordinate (mean square over the
    horizons) over the serving readout's."""
    rows: dict[str, float] = field(default_factory=dict)


class Learner:
    """Ridge sums of the pairs with forgetting, dealt into train / validation / held back.

    Time is the frames' capture time, not the clock: the same frames give the same
    readouts live and offline, however fast they are fed.
    """

    def __init__(self, n_features: int, horizons: Sequence[int], scale: Sequence[float],
                 fps: float, config: AdaptConfig, every: int) -> None:  # fmt: skip
        self.config, self.fps, self.every = config, fps, every
        self.n_h = len(horizons)
        k = N_COORDS * self.n_h
        self.train = RidgeAccumulator(n_features, k)
        self.validation = RidgeAccumulator(n_features, k)
        self.held_back = RidgeAccumulator(n_features, k)
        self._persistence = np.zeros(k)
        """Σ weight · (z(t + H) − z(t))² over the held-back rows: persistence's error."""
        self.weights = output_weights(scale, self.n_h)
        """Encoded units → mm, per output."""
        self.t_ns: int | None = None
        """Capture time of the newest pair added."""
        self.first_t_ns: int | None = None
        self.pairs = 0

    def add(self, pairs: Pairs) -> None:
        """Age the sums to the newest pair's time, then add the pairs to their roles' sums."""
        if not len(pairs):
            return
        newest = int(pairs.t_ns.max())
        if self.t_ns is None:
            self.first_t_ns = int(pairs.t_ns.min())
        elif newest > self.t_ns:
            dt = (newest - self.t_ns) / 1e9
            self.train.forget(math.exp(-dt / self.config.forget_s))
            window = math.exp(-dt / self.config.window_s)
            self.validation.forget(window)
            self.held_back.forget(window)
            self._persistence *= window
        self.t_ns = newest if self.t_ns is None else max(self.t_ns, newest)
        block = pairs.t_ns // int(self.config.block_s * 1e9)
        role = (block + pairs.slots) % len(ROLES)
        k = self.train.cross.shape[1]
        y, now = pairs.targets[:, :k], pairs.targets[:, k:]
        for acc, mask in ((self.train, role < 4), (self.validation, role == 4),
                          (self.held_back, role == 5)):  # fmt: skip
            if mask.any():
                acc.add(pairs.features[mask], y[mask])
        held = role == 5
        if held.any():
            d = y[held] - np.tile(now[held], (1, self.n_h))
            self._persistence += np.einsum("ij,ij->j", d, d)
        self.pairs += len(pairs)

    def held_seconds(self) -> float:
        """The held-back window's weight in seconds of frames (of every pouch together)."""
        return self.held_back.n_rows * self.every / self.fps

    def ready(self) -> str | None:
        """None when there is enough to solve and judge, else what is missing."""
        need = self.config.min_held_s
        if self.held_seconds() < need:
            return f"held-back window {self.held_seconds():.0f} s of frames, needs {need:.0f} s"
        n_f = len(self.train.gram)
        if self.train.n_rows < n_f + 1 or self.validation.n_rows < 1:
            return f"{self.train.n_rows:.0f} training rows for {n_f} features"
        return None

    def solve(self, serving: np.ndarray, rank: int = 0) -> Judgement:
        """Fit a candidate and judge it against ``serving`` (the served readout in this
        space, (F' + 1, K)) on the held-back window; ``rank`` > 0 reduces a full candidate
        to it, as it will be served."""
        missing = self.ready()
        if missing is not None:
            return Judgement(False, f"kept: too little yet ({missing})")
        choice = select_beta(self.train, self.validation, DEFAULT_BETAS)
        both = self.train + self.validation
        w = both.solve_each(choice.beta)
        if rank:
            mean, cov = both.moments()
            w = reduce_rank(w, mean, cov, rank, self.weights)
        return self.judge(w, serving, choice.beta)

    def judge(self, candidate: np.ndarray, serving: np.ndarray,
              beta: np.ndarray | None = None) -> Judgement:  # fmt: skip
        """``candidate`` against ``serving`` and persistence on the held-back window."""
        hb = self.held_back
        n = hb.n_rows
        var = np.maximum(hb.target_var, 1e-300)
        sse = {"serving": hb.errors(serving), "candidate": hb.errors(candidate),
               "persistence": self._persistence.copy()}  # fmt: skip
        centre = np.arange(self.n_h) * N_COORDS + CENTRE_Z
        nrmse = {k: np.sqrt(v[centre] / n / var[centre]) for k, v in sse.items()}
        mse_h = {k: v[centre] / n * self.weights[centre] ** 2 for k, v in sse.items()}
        rmse = {k: float(np.sqrt(np.mean(v / n * self.weights**2))) for k, v in sse.items()}
        gain = 1.0 - math.sqrt(mse_h["candidate"].mean() / max(mse_h["serving"].mean(), 1e-300))
        out = Judgement(False, "", candidate, beta, nrmse["serving"].tolist(),
                        nrmse["candidate"].tolist(), nrmse["persistence"].tolist(), rmse, gain,
                        {"train": float(self.train.n_rows), "held_back": float(n),
                         "validation": float(self.validation.n_rows)})  # fmt: skip
        worse = np.flatnonzero(mse_h["candidate"] >= mse_h["persistence"])
        if len(worse):
            out.reason = (f"kept: the candidate is no better than persistence at horizon "
                          f"{int(worse[0])} on the held-back window")  # fmt: skip
        elif rmse["candidate"] >= rmse["persistence"]:
            out.reason = "kept: the candidate's coordinates are no better than persistence's"
        elif gain < self.config.min_gain:
            out.reason = (f"kept: the candidate is {gain:+.1%} against the serving readout on "
                          f"the held-back window (needs {self.config.min_gain:+.1%})")  # fmt: skip
        elif np.any(mse_h["candidate"] > mse_h["serving"]):
            h = int(np.flatnonzero(mse_h["candidate"] > mse_h["serving"])[0])
            out.reason = (f"kept: the candidate is worse than the serving readout at horizon "
                          f"{h} on the held-back window")  # fmt: skip
        elif rmse["candidate"] > rmse["serving"]:
            out.reason = "kept: the candidate's other coordinates are worse than the serving's"
        else:
            out.adopt = True
            out.reason = (f"adopted: {gain:.1%} better than the serving readout on the "
                          f"held-back window (centre height, every horizon)")  # fmt: skip
        return out


class Adaptation:
    """Learning while serving, for one estimator: its tap, its learner, what was decided.

    ``root`` is the model the adaptation descends from (its id is in every adopted file);
    by default the estimator's model. Not thread-safe by itself: the service calls
    :meth:`pull` and :meth:`solve` from one background thread, and swaps a readout in
    under the estimator's lock (:meth:`adopt`).
    """

    def __init__(self, estimator: Any, config: AdaptConfig, root: Model | None = None) -> None:
        self.estimator, self.config = estimator, config
        served = estimator.model
        self.root_id = (
            root.model_id
            if root is not None
            else str(served.provenance.get("adapted", {}).get("root_model_id", served.model_id))
        )
        self.solves = self.swaps = 0
        self.last_solve_t_ns = self.last_swap_t_ns = 0
        self.last: Judgement | None = None
        self.last_swap: tuple[str, str, str | None] | None = None
        """(reason, model id, file name) of the last adoption."""
        self._pairs_before = self._dropped_before = 0
        self.attach()

    def attach(self, root_from_serving: bool = False) -> None:
        """A tap and a learner for the model the estimator serves now (at start; after a
        reload, with ``root_from_serving``: the reloaded model is the new root)."""
        est = self.estimator
        if root_from_serving:
            self.root_id = est.model.model_id
        old = est.adapt
        if old is not None:
            self._pairs_before += old.pairs
            self._dropped_before += old.dropped
        model = est.model
        self.space = space_of(self.config, model)
        self.every = _every(self.config, self.space)
        tap = Tap(model, est.config.max_pouches, self.space, self.every)
        self.learner = Learner(tap.n_features, model.horizons, model.encoding.scale, model.fps,
                               self.config, self.every)  # fmt: skip
        self.serving = model
        self._next_solve_ns: int | None = None
        tap.warm(est._stream)
        est.adapt = self.tap = tap

    @property
    def stale(self) -> bool:
        """The estimator reloaded a model: :meth:`attach` again (the sums no longer fit)."""
        return self.tap.stale

    def pull(self) -> int:
        """Take the pairs the frame path completed into the sums; returns how many."""
        pairs = self.tap.drain()
        self.learner.add(pairs)
        return len(pairs)

    def due(self) -> bool:
        """A solve is due: ``solve_s`` of frames since the last one (or since the first)."""
        t = self.learner.t_ns
        if t is None:
            return False
        if self._next_solve_ns is None:
            self._next_solve_ns = t + int(self.config.solve_s * 1e9)
        return t >= self._next_solve_ns

    def serving_readout(self) -> np.ndarray:
        """The served readout in the learner's space: W_out (F, K), or the right factor."""
        m = self.serving
        return m.readout_factors[1] if self.space == "modes" else m.w_out

    def solve(self) -> Judgement:
        """Fit and judge a candidate (the background's slow part: an F × F eigensolve)."""
        t = self.learner.t_ns or 0
        self._next_solve_ns = t + int(self.config.solve_s * 1e9)
        rank = self.serving.readout_rank if self.space == "full" else 0
        j = self.learner.solve(self.serving_readout(), rank)
        self.solves += 1
        self.last_solve_t_ns, self.last = t, j
        return j

    def candidate(self, j: Judgement) -> Model:
        """The adopted readout of ``j`` as a model, its provenance saying where it came from."""
        base, ln = self.serving, self.learner
        adapted = {
            "from_model_id": base.model_id,
            "root_model_id": self.root_id,
            "generation": int(base.provenance.get("adapted", {}).get("generation", 0)) + 1,
            "space": self.space,
            "every": self.every,
            "pairs": ln.pairs,
            "rows": j.rows,
            "window": {
                "forget_s": self.config.forget_s,
                "window_s": self.config.window_s,
                "block_s": self.config.block_s,
                "first_t_ns": ln.first_t_ns,
                "last_t_ns": ln.t_ns,
            },
            "score": {
                "nrmse_candidate": j.nrmse_candidate,
                "nrmse_serving": j.nrmse_serving,
                "nrmse_persistence": j.nrmse_persistence,
                "rmse_mm": j.rmse_mm,
                "gain": j.gain,
                "on": "held-back window, centre height coordinate",
            },
            "beta_per_output": [] if j.beta is None else j.beta.tolist(),
            "reason": j.reason,
            "date": _iso(ln.t_ns or 0),
        }
        root = base.provenance.get("root") or {
            "model_id": self.root_id, **{k: base.provenance[k] for k in ("recordings", "date")
                                         if k in base.provenance}}  # fmt: skip
        prov = {"adapted": adapted, "root": root}
        if self.space == "modes":
            left = base.readout_factors[0]
            return base.replace(readout_factors=(left, j.readout), provenance=prov, metrics={})
        return base.replace(w_out=j.readout, readout_rank=base.readout_rank, provenance=prov,
                            metrics={})  # fmt: skip

    def adopt(self, model: Model, prepared: tuple[np.ndarray, np.ndarray] | None = None,
              file: str | None = None) -> None:  # fmt: skip
        """Serve ``model`` (from :meth:`candidate`) from the next frame on, every pouch's state
        kept: call under the lock that serialises the estimator's frames (``prepared``:
        :meth:`.estimator.Estimator.prepare_readout`'s, made before, off the frame path)."""
        self.estimator.use_readout(model, prepared)
        self.serving = model
        self.swaps += 1
        self.last_swap_t_ns = self.learner.t_ns or 0
        reason = self.last.reason if self.last is not None else "adopted"
        self.last_swap = (reason, model.model_id, file)

    def state(self) -> AdaptState:
        """What Health and Status say about it."""
        j, ln, sw = self.last, self.learner, self.last_swap
        return AdaptState(
            space=self.space, root_model_id=self.root_id,
            pairs=self._pairs_before + self.tap.pairs,
            dropped=self._dropped_before + self.tap.dropped,
            train_weight=float(ln.train.n_rows), held_weight=float(ln.held_back.n_rows),
            solves=self.solves, last_solve_t_ns=self.last_solve_t_ns,
            last_outcome=None if j is None else j.reason, swaps=self.swaps,
            last_swap_t_ns=self.last_swap_t_ns,
            last_swap_reason=None if sw is None else sw[0],
            last_swap_model_id=None if sw is None else sw[1],
            last_swap_file=None if sw is None else sw[2],
            nrmse_serving=[] if j is None else j.nrmse_serving,
            nrmse_candidate=[] if j is None else j.nrmse_candidate,
            nrmse_persistence=[] if j is None else j.nrmse_persistence,
        )  # fmt: skip

    def run_offline(
        self,
        feed: Iterable[Callable[[], object]],
        on_adopt: Callable[[Model], str | None] | None = None,
        pull_every: int = 64,
    ) -> list[Judgement]:
        """The same adaptation over frames fed in order (offline = live): each item of
        ``feed`` estimates one batch (e.g. ``lambda: est.step(batch)``); the pairs are
        pulled every ``pull_every`` items, a solve runs when due (by the frames' time), and
        an adopted readout is swapped in at once. ``on_adopt`` may keep it (returns its file
        name). Returns every judgement, in order."""
        out = []
        for i, work in enumerate(feed):
            work()
            if i % pull_every:
                continue
            self.pull()
            if self.due():
                j = self.solve()
                out.append(j)
                if j.adopt:
                    model = self.candidate(j)
                    name = on_adopt(model) if on_adopt is not None else None
                    self.adopt(model, self.estimator.prepare_readout(model), name)
        self.pull()
        return out


def _iso(t_ns: int) -> str:
    return datetime.datetime.fromtimestamp(t_ns / 1e9, datetime.UTC).isoformat(timespec="seconds")
