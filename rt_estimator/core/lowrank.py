"""Reduced-rank readouts: a pouch's 15 · n_h predicted coordinates move along a few modes.

A pouch mostly inflates along one shape, so the fitted outputs of a ridge readout are
close to low rank. Projecting them onto their top-r principal directions (reduced-rank
ridge regression) gives W_r = W V_r V_rᵀ, which serves as two thin products: the features
[x, 1] into r modes, the modes into the outputs (1001 · r + r · 60 multiply-adds per
frame instead of 1001 · 60). The model file keeps W_r itself, so every consumer of
``w_out`` reads the reduced readout; :func:`factors` recovers the two products from it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np

from .fma import tile_width
from .readout import N_COORDS, RidgeAccumulator

__all__ = [
    "RANK_TOLERANCE",
    "Rank",
    "choose_rank",
    "factors",
    "fit_rank",
    "output_weights",
    "reduce_rank",
    "serving_cost",
]

RANK_TOLERANCE = 0.005
"""The most a chosen rank may add to the full readout's validation error, relative."""


Rank = int | Literal["auto"]
"""0 (the full readout), a rank, or "auto" (:func:`fit_rank`)."""


def output_weights(scale: Sequence[float], n_horizons: int) -> np.ndarray:
    """Weights (15 · n_h,) that put outputs in encoded units into mm, as every score reads them."""
    return np.tile(np.asarray(scale[:N_COORDS], dtype=np.float64), n_horizons)


def reduce_rank(
    w_out: np.ndarray, mean: np.ndarray, cov: np.ndarray, rank: int, weights: np.ndarray
) -> np.ndarray:
    """W_r (F + 1, K) of rank ``rank``: the fitted outputs projected onto their top directions.

    ``mean`` and ``cov`` are the training features' (:meth:`RidgeAccumulator.moments`),
    ``weights`` the outputs' units (:func:`output_weights`): the projection keeps the
    most variance in those units, so a coordinate counts by its millimetres. The bias
    moves so that the mean output stays the same.
    """
    w, k = w_out[:-1], w_out.shape[1]
    if not 0 < rank <= k:
        raise ValueError(f"rank must be in 1 … {k}, got {rank}")
    ww = w * weights
    _, v = np.linalg.eigh(ww.T @ cov @ ww)
    top = v[:, ::-1][:, :rank]
    w_r = (ww @ top) @ (top.T / weights)
    return np.vstack([w_r, w_out[-1] + mean @ (w - w_r)])


def serving_cost(n_features: int, n_outputs: int, rank: int = 0) -> int:
    """Multiply-adds per frame of a readout as float64 serves it, in register tiles.

    Columns come in tiles (:func:`.fma.tile_width`), so every rank up to one below a
    tile's width (the modes' constant takes a column) costs the same.
    """
    width = tile_width(np.float64)
    outputs = -(-n_outputs // width) * width
    if not rank:
        return n_features * outputs
    modes = -(-(rank + 1) // width) * width
    return n_features * modes + modes * outputs


def fit_rank(
    w_out: np.ndarray,
    train: RidgeAccumulator,
    val: RidgeAccumulator,
    weights: np.ndarray,
    rank: Rank,
) -> tuple[int, np.ndarray]:
    """(rank, W_r) as ``train --rank`` asks: 0 keeps ``w_out``; a number reduces to it;
    "auto" takes the smallest rank within :data:`RANK_TOLERANCE` on validation
    (:func:`choose_rank`), raised to the largest that serves at the same cost, and only
    when that costs less than the full readout."""
    if rank == "auto":
        f, k = w_out.shape
        cheaper = [r for r in range(1, k) if serving_cost(f, k, r) < serving_cost(f, k)]
        rank, _ = choose_rank(w_out, train, val, weights, cheaper)
        if not rank:
            return 0, w_out
        rank = max(r for r in cheaper if serving_cost(f, k, r) == serving_cost(f, k, rank))
    if not rank:
        return 0, w_out
    mean, cov = train.moments()
    return rank, reduce_rank(w_out, mean, cov, rank, weights)


def choose_rank(
    w_out: np.ndarray,
    train: RidgeAccumulator,
    val: RidgeAccumulator,
    weights: np.ndarray,
    candidates: Sequence[int],
    tolerance: float = RANK_TOLERANCE,
) -> tuple[int, np.ndarray]:
    """The smallest rank whose validation error is within ``tolerance`` of the full readout's.

    Error per horizon: the centre height coordinate's (what ``train`` scores) and the
    mean of every coordinate's, in mm; both must hold at every horizon. Returns (rank,
    W_r), or (0, ``w_out``) when no candidate qualifies.
    """
    k = w_out.shape[1]
    mean, cov = train.moments()
    full = _val_errors(w_out, val, weights)
    for rank in sorted(r for r in candidates if 0 < r < k):
        w_r = reduce_rank(w_out, mean, cov, rank, weights)
        if np.all(_val_errors(w_r, val, weights) <= (1 + tolerance) * full):
            return rank, w_r
    return 0, w_out


def _val_errors(w_out: np.ndarray, val: RidgeAccumulator, weights: np.ndarray) -> np.ndarray:
    """RMSE (mm) per horizon: the centre height coordinate's, then the mean coordinate's."""
    rmse = np.sqrt(val.errors(w_out) / val.n_rows) * weights
    blocks = rmse.reshape(-1, N_COORDS)
    return np.concatenate([blocks[:, 3 * 2 + 2], blocks.mean(axis=1)])


def factors(w_out: np.ndarray, rank: int) -> tuple[np.ndarray, np.ndarray]:
    """The two products of a rank-``rank`` readout: ``[x, 1] · left`` then ``[h, 1] · right``.

    left (F + 1, rank + 1) maps the features to the modes and a constant 1 (its last
    column is exactly e_F); right (rank + 1, K) maps [modes, 1] to the outputs, the
    bias last. Raises ValueError if ``w_out`` is not of that rank (to rounding).
    """
    w, bias = w_out[:-1], w_out[-1]
    u, s, vt = np.linalg.svd(w, full_matrices=False)
    if not 0 < rank < len(s):
        raise ValueError(f"readout rank must be in 1 … {len(s) - 1}, got {rank}")
    if s[rank] > 1e-9 * s[0]:
        raise ValueError(
            f"W_out has rank above {rank}: singular value {rank + 1} is "
            f"{s[rank] / s[0]:.3g} of the largest"
        )
    left = np.zeros((len(w_out), rank + 1))
    left[:-1, :rank] = u[:, :rank] * s[:rank]
    left[-1, rank] = 1.0
    right = np.vstack([vt[:rank], bias])
    return left, right
