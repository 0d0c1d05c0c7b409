"""Inputs, targets and the trained linear readout.

:class:`InputEncoding` turns a pouch's 15 local coordinates (and the heater) into the
reservoir's input; :func:`targets` are the coordinates H frames ahead, one block per
horizon; :class:`RidgeAccumulator` is streaming ridge regression (memory constant in the
frames, every β from one eigendecomposition, β = 0 is the reference's pinv; accumulators
of disjoint data merge); :func:`select_beta` gives each output the β that validates best,
whatever the outputs are; :func:`fit` runs segments → reservoir → features → accumulate →
solve.
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Iterable, Sequence
from typing import Any, NamedTuple

import msgspec
import numpy as np
from tqdm import tqdm

from .reservoir import Reservoir

__all__ = [
    "DEFAULT_BETAS",
    "DEFAULT_HORIZONS",
    "N_COORDS",
    "BetaChoice",
    "InputEncoding",
    "RidgeAccumulator",
    "accumulate",
    "fit",
    "predict",
    "readout_rows",
    "select_beta",
    "targets",
]

log = logging.getLogger(__name__)

N_COORDS = 15
"""5 markers × (x, y, z)."""

DEFAULT_HORIZONS = (1, 30, 60, 120)
"""Prediction horizons in frames (at 120 Hz: 8 ms, 0.25 s, 0.5 s, 1 s)."""

DEFAULT_BETAS = (0.0, *np.logspace(-8, 4, 13).tolist())
"""Ridge parameters tried on validation (β = 0 is the reference's pinv)."""


class InputEncoding(msgspec.Struct, kw_only=True, frozen=True):
    """u = (local − rest) / scale, per coordinate (15 values each), then the heater (0–1).

    A 16th scale divides the heater: its 0/1 steps can then weigh as little in the
    drive as the coordinates' millimetres do (without one, the heater is the level).
    """

    rest: tuple[float, ...]
    scale: tuple[float, ...]
    heater: bool = True

    def __post_init__(self) -> None:
        if len(self.rest) != N_COORDS or len(self.scale) not in (N_COORDS, N_COORDS + self.heater):
            raise ValueError(f"rest needs {N_COORDS} values, scale {N_COORDS} (+ the heater's)")
        if not all(np.isfinite(self.rest)):
            raise ValueError("rest must be finite")
        if not all(np.isfinite(s) and s > 0 for s in self.scale):
            raise ValueError("scale must be finite and > 0")

    @classmethod
    def from_rest(
        cls, rest_frames: np.ndarray, scale_mm: float | Sequence[float] = 1.0, heater: bool = True
    ) -> InputEncoding:
        """Rest pose = mean of local rest frames (..., 5, 3), NaN ignored; one scale or 15."""
        rest = np.nanmean(np.asarray(rest_frames, dtype=np.float64).reshape(-1, N_COORDS), axis=0)
        scale = np.broadcast_to(np.asarray(scale_mm, dtype=np.float64), (N_COORDS,))
        return cls(rest=tuple(map(float, rest)), scale=tuple(map(float, scale)), heater=heater)

    @property
    def n_inputs(self) -> int:
        return N_COORDS + int(self.heater)

    @property
    def heater_scale(self) -> float:
        """What the heater level is divided by (1 without a 16th scale)."""
        return self.scale[N_COORDS] if len(self.scale) > N_COORDS else 1.0

    def encode(self, local: np.ndarray, heater: np.ndarray | float | None = None) -> np.ndarray:
        """Local coordinates (..., 5, 3) or (..., 15), heater (...) → inputs (..., D)."""
        c = np.asarray(local, dtype=np.float64)
        c = c.reshape(*c.shape[:-2], N_COORDS) if c.shape[-2:] == (5, 3) else c
        if c.shape[-1] != N_COORDS:
            raise ValueError(f"coordinates must be (..., 5, 3) or (..., 15), got {c.shape}")
        u = (c - np.asarray(self.rest)) / np.asarray(self.scale[:N_COORDS])
        if not self.heater:
            return u
        if heater is None:
            raise ValueError("this encoding takes the heater state")
        h = np.broadcast_to(np.asarray(heater, dtype=np.float64) / self.heater_scale, c.shape[:-1])
        return np.concatenate([u, h[..., None]], axis=-1)

    def decode(self, y: np.ndarray) -> np.ndarray:
        """Outputs (..., 15·k) in encoded units → local coordinates (..., k, 5, 3)."""
        y = np.asarray(y, dtype=np.float64)
        if y.shape[-1] % N_COORDS:
            raise ValueError(f"outputs must be 15-blocks, got {y.shape}")
        blocks = y.reshape(*y.shape[:-1], -1, N_COORDS)
        return (blocks * np.asarray(self.scale[:N_COORDS]) + np.asarray(self.rest)).reshape(
            *blocks.shape[:-1], 5, 3
        )


def targets(
    z: np.ndarray, horizons: Sequence[int], start: int = 0, stop: int | None = None
) -> np.ndarray:
    """Rows ``start:stop`` of the targets: row t is [z(t + H) for H in horizons] (T', K·n_h).

    ``stop`` defaults to the last frame that has a target for every horizon.
    """
    z = np.asarray(z, dtype=np.float64)
    last = len(z) - max(horizons)
    stop = last if stop is None else stop
    if stop > last or start < 0 or min(horizons) < 0:
        raise ValueError(f"rows {start}:{stop} with horizons {tuple(horizons)} exceed {len(z)}")
    return np.concatenate([z[start + h : stop + h] for h in horizons], axis=1)


def readout_rows(n_units: int, n_inputs: int, direct_input: bool = False) -> int:
    """Rows of W_out: one per feature of ``[x, (u,) 1]``."""
    return n_units + (n_inputs if direct_input else 0) + 1


def predict(states: np.ndarray, w_out: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
    """Readout of states (T, N): ``[x, (u,) 1] · W_out`` (pass u for a direct-input readout)."""
    n = states.shape[-1]
    y = states @ w_out[:n] + w_out[-1]
    if u is not None:
        y += u @ w_out[n:-1]
    elif w_out.shape[0] != n + 1:
        raise ValueError(f"W_out has {w_out.shape[0]} rows: a direct-input readout needs u")
    return y


class RidgeAccumulator:
    """Streaming ridge regression with an unpenalised bias: W_out = [W; b] for y ≈ f·W + b.

    Sums Σ(f − c)(f − c)ᵀ, Σ(f − c)(y − d)ᵀ, Σ(f − c), Σ(y − d) over any number of
    chunks, with (c, d) the means of the first chunk. Centring matters: reservoir
    states share a large common mean, and without it that one direction dominates
    FᵀF and the small eigenvalues that carry the signal drown in rounding (NARMA10
    loses half its accuracy). float64 throughout; memory is constant in the rows.
    """

    def __init__(self, n_features: int, n_outputs: int) -> None:
        self.n_rows = 0
        self.n_segments = 0
        """Segments :func:`accumulate` fed in, with rows or not."""
        self.skipped = 0
        """Segments :func:`accumulate` left out: too short for the washout and the horizons."""
        self.gram = np.zeros((n_features, n_features))
        self.cross = np.zeros((n_features, n_outputs))
        self._sum_f = np.zeros(n_features)
        self._sum_y = np.zeros(n_outputs)
        self._sum_yy = np.zeros(n_outputs)
        self._shift_f = self._shift_y = None
        self._scratch = np.empty((0, n_features + n_outputs + 1))
        self._joint = np.empty((n_features + n_outputs + 1,) * 2)
        self._eig: tuple[np.ndarray, np.ndarray] | None = None

    def add(self, features: np.ndarray, targets: np.ndarray) -> None:
        """Add rows: features (T, F) without the bias column, targets (T, K)."""
        f = np.asarray(features, dtype=np.float64)
        y = np.asarray(targets, dtype=np.float64)
        if f.ndim != 2 or f.shape[1] != len(self.gram) or y.shape != (len(f), self.cross.shape[1]):
            raise ValueError(
                f"expected features (T, {len(self.gram)}) and targets "
                f"(T, {self.cross.shape[1]}), got {f.shape} and {y.shape}"
            )
        if len(f) == 0:
            return
        if self._shift_f is None:
            self._shift_f, self._shift_y = f.mean(axis=0), y.mean(axis=0)
        n_f, n_y = self.cross.shape
        if len(self._scratch) < len(f):
            self._scratch = np.empty((len(f), n_f + n_y + 1))
            self._scratch[:, -1] = 1.0
        # One syrk on [f − c, y − d, 1] gives FᵀF, FᵀY and the column sums at BLAS-3 speed,
        # into a preallocated product (fresh pages cost more than the arithmetic here).
        fy = self._scratch[: len(f)]
        np.subtract(f, self._shift_f, out=fy[:, :n_f])
        np.subtract(y, self._shift_y, out=fy[:, n_f:-1])
        joint = np.dot(fy.T, fy, out=self._joint)
        self.gram += joint[:n_f, :n_f]
        self.cross += joint[:n_f, n_f:-1]
        self._sum_f += joint[-1, :n_f]
        self._sum_y += joint[-1, n_f:-1]
        self._sum_yy += np.diagonal(joint)[n_f:-1]
        self.n_rows += len(f)
        self._eig = None

    def forget(self, factor: float) -> None:
        """Weigh every row added so far by ``factor`` in (0, 1]: exponential forgetting.

        A stream's old rows then count less than its new ones (``n_rows`` becomes the
        rows' total weight); the shift stays, so the sums stay centred on the same point.
        """
        if not 0 < factor <= 1:
            raise ValueError(f"a forgetting factor must be in (0, 1], got {factor}")
        for a in (self.gram, self.cross, self._sum_f, self._sum_y, self._sum_yy):
            a *= factor
        self.n_rows *= factor
        self._eig = None

    def merge(self, other: RidgeAccumulator) -> RidgeAccumulator:
        """Add ``other``'s rows (disjoint data, e.g. validation into training); return self.

        The sums are re-centred on this accumulator's shift, exactly: a refit on
        train + validation needs no third pass over the data.
        """
        if other.gram.shape != self.gram.shape or other.cross.shape != self.cross.shape:
            raise ValueError(
                f"cannot merge a {other.cross.shape} accumulator into a {self.cross.shape} one"
            )
        self.n_segments += other.n_segments
        self.skipped += other.skipped
        if other.n_rows == 0:
            return self
        if self.n_rows == 0:
            for name in ("gram", "cross", "_sum_f", "_sum_y", "_sum_yy", "_shift_f", "_shift_y"):
                setattr(self, name, getattr(other, name).copy())
            self.n_rows, self._eig = other.n_rows, None
            return self
        # Rows of `other` are (f − c') + δ about this shift c, with δ = c' − c (ε for y).
        d, e, n = other._shift_f - self._shift_f, other._shift_y - self._shift_y, other.n_rows
        sf, sy = other._sum_f, other._sum_y
        self.gram += other.gram + np.outer(sf, d) + np.outer(d, sf) + n * np.outer(d, d)
        self.cross += other.cross + np.outer(sf, e) + np.outer(d, sy) + n * np.outer(d, e)
        self._sum_f += sf + n * d
        self._sum_y += sy + n * e
        self._sum_yy += other._sum_yy + 2.0 * e * sy + n * e * e
        self.n_rows += n
        self._eig = None
        return self

    def __add__(self, other: RidgeAccumulator) -> RidgeAccumulator:
        """A new accumulator holding the rows of both (neither is changed)."""
        out = copy.copy(self)
        for name in ("gram", "cross", "_sum_f", "_sum_y", "_sum_yy"):
            setattr(out, name, getattr(self, name).copy())
        out._scratch = np.empty((0, self._scratch.shape[1]))
        out._joint = np.empty_like(self._joint)
        return out.merge(other)

    _STATE = ("gram", "cross", "_sum_f", "_sum_y", "_sum_yy", "_shift_f", "_shift_y")

    def state(self) -> dict[str, np.ndarray]:
        """The sums as plain arrays (no copies), for another process: :meth:`from_state`.

        Work buffers stay behind; a merge of two states is then exactly the merge of the
        two accumulators (training's shards, :mod:`..offline.shards`).
        """
        out = {name.lstrip("_"): getattr(self, name) for name in self._STATE
               if getattr(self, name) is not None}  # fmt: skip
        out["counts"] = np.array([self.n_rows, self.n_segments, self.skipped], dtype=np.int64)
        return out

    @classmethod
    def from_state(cls, state: dict[str, np.ndarray]) -> RidgeAccumulator:
        """An accumulator holding ``state``'s sums (its arrays, not copies)."""
        n_f, n_y = state["cross"].shape
        acc = cls.__new__(cls)
        for name in cls._STATE:
            setattr(acc, name, state.get(name.lstrip("_")))
        acc.n_rows, acc.n_segments, acc.skipped = map(int, state["counts"])
        acc._scratch = np.empty((0, n_f + n_y + 1))
        acc._joint = np.empty((n_f + n_y + 1,) * 2)
        acc._eig = None
        return acc

    def errors(self, w_out: np.ndarray) -> np.ndarray:
        """Sum of squared residuals (K,) of the readout ``w_out`` (F + 1, K) on the rows added.

        From the sums alone, so a validation set scores any number of readouts
        without its features being kept or run again.
        """
        if self.n_rows == 0:
            raise ValueError("no rows accumulated")
        w, b = w_out[:-1], w_out[-1]
        e = b + self._shift_f @ w - self._shift_y  # the offset, in centred coordinates
        sse = (
            self._sum_yy
            + np.einsum("fk,fk->k", w, self.gram @ w)
            + self.n_rows * e * e
            - 2.0 * np.einsum("fk,fk->k", w, self.cross)
            - 2.0 * e * self._sum_y
            + 2.0 * e * (self._sum_f @ w)
        )
        return np.maximum(sse, 0.0)

    @property
    def target_var(self) -> np.ndarray:
        """Variance (K,) of each target over the rows added."""
        mean = self._sum_y / self.n_rows
        return self._sum_yy / self.n_rows - mean * mean

    def moments(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean (F,) and covariance (F, F) of the features over the rows added.

        Wᵀ · covariance · W is then the covariance of a readout's outputs (reduced-rank
        readouts, :mod:`.lowrank`).
        """
        if self.n_rows == 0:
            raise ValueError("no rows accumulated")
        d = self._sum_f / self.n_rows
        return self._shift_f + d, self.gram / self.n_rows - np.outer(d, d)

    def solve(self, beta: float = 0.0, rcond: float | None = None) -> np.ndarray:
        """W_out (F + 1, K), bias last, for ridge β ≥ 0; β = 0 is least squares (pinv)."""
        return self.solve_many([beta], rcond)[0]

    def solve_each(self, betas: Sequence[float], rcond: float | None = None) -> np.ndarray:
        """W_out (F + 1, K) with output k solved for its own ridge ``betas[k]``."""
        betas = np.asarray(betas, dtype=np.float64)
        if betas.shape != (self.cross.shape[1],):
            raise ValueError(f"need one β per output ({self.cross.shape[1]}), got {betas.shape}")
        unique, which = np.unique(betas, return_inverse=True)
        ws = self.solve_many(unique.tolist(), rcond)
        return ws[which, :, np.arange(len(betas))].T

    def solve_many(self, betas: Sequence[float], rcond: float | None = None) -> np.ndarray:
        """W_out for each β, (n_β, F + 1, K), from one eigendecomposition.

        With β = 0, eigen-directions below ``rcond`` · the largest (default: machine
        epsilon, the smallest that a Gram matrix resolves) get no weight, as in a
        pseudo-inverse.
        """
        if self.n_rows == 0:
            raise ValueError("no rows accumulated")
        mean_f, mean_y = self._sum_f / self.n_rows, self._sum_y / self.n_rows
        if self._eig is None:
            gram = self.gram - self.n_rows * np.outer(mean_f, mean_f)
            self._eig = np.linalg.eigh(gram)
        s, v = self._eig
        s = np.maximum(s, 0.0)
        cut = (np.finfo(np.float64).eps if rcond is None else rcond) * s.max()
        vty = v.T @ (self.cross - self.n_rows * np.outer(mean_f, mean_y))
        out = []
        for beta in betas:
            if not beta >= 0:
                raise ValueError(f"ridge β must be ≥ 0, got {beta}")
            d = s + beta
            if beta == 0:
                d[s <= cut] = np.inf
            w = v @ (vty / d[:, None])
            bias = self._shift_y + mean_y - (self._shift_f + mean_f) @ w
            out.append(np.vstack([w, bias]))
        return np.stack(out)


class BetaChoice(NamedTuple):
    """What :func:`select_beta` chose: the readout, each output's β and its validation score."""

    w_out: np.ndarray
    """(F + 1, K), bias last: each column solved with its own β."""
    beta: np.ndarray
    """(K,) the β of each output."""
    nrmse: np.ndarray
    """(K,) each output's validation NRMSE (RMSE over the validation targets' std)."""


def select_beta(
    train: RidgeAccumulator, val: RidgeAccumulator, betas: Sequence[float] = DEFAULT_BETAS
) -> BetaChoice:
    """Each output's readout at the β with the least validation error, for any outputs.

    The outputs of a ridge readout are independent columns, so each keeps its own β;
    every β comes from one eigendecomposition of the training sums, every validation
    error from the validation sums alone (:meth:`RidgeAccumulator.errors`).
    """
    if not len(betas):
        raise ValueError("no β to choose from")
    ws = train.solve_many(betas)
    sse = np.stack([val.errors(w) for w in ws])  # (n_β, K)
    pick = np.argmin(sse, axis=0)
    cols = np.arange(ws.shape[2])
    w_out = ws[pick, :, cols].T
    nrmse = np.sqrt(sse[pick, cols] / val.n_rows / np.maximum(val.target_var, 1e-300))
    return BetaChoice(w_out, np.asarray(betas, dtype=np.float64)[pick], nrmse)


def accumulate(
    reservoir: Reservoir,
    segments: Iterable[tuple[np.ndarray, np.ndarray]],
    horizons: Sequence[int] = DEFAULT_HORIZONS,
    *,
    washout: int = 100,
    direct_input: bool = False,
    chunk_frames: int = 8192,
    progress: bool = True,
    total_frames: int | None = None,
    into: RidgeAccumulator | None = None,
) -> RidgeAccumulator:
    """Stream segments ``(u (T, D), z (T, K))`` through the reservoir into a ridge accumulator.

    Each segment starts from x0; its first ``washout`` frames and its last max(H)
    frames (which have no target) are left out. The target of frame t is
    [z(t + H) for H in horizons]. Segments may come from a generator, so a data set
    of any size streams through in chunks of ``chunk_frames``; ``total_frames`` then
    gives the progress bar its end. ``into`` continues an accumulator (e.g. one per
    data split, fed segment by segment) instead of starting a new one. A segment too
    short to give a row (washout + max(H) frames or fewer) is logged as a warning and
    counted in the accumulator's ``skipped``.
    """
    n, d = reservoir.n_units, reservoir.n_inputs
    width = readout_rows(n, d, direct_input) - 1
    acc = into
    buf = np.empty((chunk_frames, width))
    if isinstance(segments, Sequence):
        total_frames = sum(len(u) for u, _ in segments)
    with tqdm(total=total_frames, unit="frame", unit_scale=True, disable=not progress) as bar:
        for u, z in segments:
            u = np.asarray(u, dtype=np.float64)
            z = np.asarray(z, dtype=np.float64)
            if z.ndim != 2 or len(z) != len(u):
                raise ValueError(f"z must be (T, K) with T = {len(u)}, got {z.shape}")
            if acc is None:
                acc = RidgeAccumulator(width, z.shape[1] * len(horizons))
            acc.n_segments += 1
            states = reservoir.new_states(1)
            stop = len(u) - max(horizons)
            if stop <= washout:
                acc.skipped += 1
                log.warning("segment %d skipped: %d frames, fewer than washout %d + horizon %d "
                            "+ 1", acc.n_segments - 1, len(u), washout, max(horizons))  # fmt: skip
                bar.update(len(u))
                continue
            for a in range(0, max(stop, 0), chunk_frames):
                b = min(a + chunk_frames, stop)
                f = buf[: b - a]
                reservoir.run(u[a:b], states, 0, out=f)
                if direct_input:
                    f[:, n : n + d] = u[a:b]
                lo = max(a, washout)
                if lo < b:
                    acc.add(f[lo - a :], targets(z, horizons, lo, b))
                bar.update(b - a)
            bar.update(len(u) - max(stop, 0))
    if acc is None:
        raise ValueError("no segments")
    return acc


def fit(
    reservoir: Reservoir,
    segments: Iterable[tuple[np.ndarray, np.ndarray]],
    horizons: Sequence[int] = DEFAULT_HORIZONS,
    *,
    beta: float = 0.0,
    **kw: Any,
) -> np.ndarray:
    """W_out (rows, K·n_h), bias last, fitted with ridge β (arguments: :func:`accumulate`)."""
    return accumulate(reservoir, segments, horizons, **kw).solve(beta)
