"""The paper's protocol, transcribed (DESIGN §6), and the causal protocol on the same data.

:func:`paper_protocol` reproduces the published offline script step by step on a
paper-shaped array: it measures how well a readout maps one flattened half-series to
the other across experiments, not real-time prediction (see its docstring).
:func:`causal_on_paper_data` runs the project's own protocol on the same experiments.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import msgspec
import numpy as np

from ..core.geometry import heights, volume
from ..core.metrics import DEFAULT_VOLUME_FLOOR_UL, summary, volume_ape
from ..core.readout import N_COORDS
from ..core.reservoir import Reservoir, ReservoirSpec
from ..plant.dataset import PAPER_DROPPED, load_paper_data
from .evaluation import Report, evaluate
from .segments import read_segments
from .training import Candidate, train

__all__ = ["PaperResult", "causal_on_paper_data", "paper_protocol"]


class PaperResult(msgspec.Struct, kw_only=True):
    """The numbers of the published script (DESIGN §6), and what it took."""

    experiments: int
    train: int
    test: int
    frames: int
    inputs: int
    """Columns of the flattened input, the rows of W_in: 15T − T/2."""
    n_units: int
    nrmse: dict[str, float]
    """mean, std, median (and n) over (test experiment, coordinate)."""
    volume_ape: dict[str, float]
    """Eq. 10 over the un-flattened test frames whose true volume is above the floor."""
    seconds: float
    w_in_bytes: int
    """What W_in would take in memory at once (it is drawn in row blocks instead)."""


def paper_protocol(
    data: np.ndarray,
    *,
    n_units: int = 1000,
    alpha: float = 1.0,
    lam: int = 1,
    tau: int = 1,
    x0: float = 0.0,
    seed: int = 42,
    train_ratio: float = 0.7,
    dropped: Sequence[int] | None = None,
    floor_ul: float = DEFAULT_VOLUME_FLOOR_UL,
    block_rows: int = 8192,
) -> PaperResult:
    """tatung/liquidpouch_reservoir's protocol on a paper-shaped array (E, T, 16).

    Step by step as published: drop the mislabelled experiments; NaN → 0;
    ``np.random.seed(42)``; permute the experiments; flatten each to one row in
    Fortran order (coordinate by coordinate, time within each); input =
    row[: −T/2], target = row[T/2 :]; run PhysRes with the *experiment index* as
    its time axis (W_in ~ Uniform(0, 0.5) of shape (15T − T/2) × N, drawn after
    the permutation from the same stream); a pinv readout (no bias) on the first
    70 % of the experiments; un-flatten the test targets and predictions
    (zero-padded to 15T) and take the NRMSE per (experiment, coordinate).

    Memory: at full size W_in is 284 026 × 1000 float64 (2.3 GB). The reservoir
    only needs the drive U · W_in (E × N), so W_in is drawn in blocks of
    ``block_rows`` rows — the legacy MT19937 stream is sequential, so the blocks
    are exactly the rows of one big draw — and U · W_in accumulates block by
    block. The recurrence then runs on the drive through our own kernel (an
    identity input matrix adds it exactly). The readout is applied as
    (X_test · pinv(X_train)) · Y_train instead of X_test · (pinv(X_train) · Y_train),
    which would hold a 1000 × 284 026 W_out: the same product, associated the
    other way.

    What it measures: the target overlaps the input (each row is the same
    experiment shifted by half its flattened length), and each un-flattened
    "coordinate" spans the second half of one coordinate and the first half of the
    next, with the experiment index as the reservoir's time; it says how well a
    readout maps one flattened half-series to the other across experiments, not
    how well anything is predicted in real time.
    """
    start = time.perf_counter()
    e_all, t, width = data.shape
    if width != N_COORDS + 1:
        raise ValueError(f"expected (experiments, frames, 16), got {data.shape}")
    rng = np.random.RandomState(seed)  # the state np.random.seed(42) gives the global one
    order = _paper_order(e_all, dropped, rng)
    n_exp, m = len(order), N_COORDS
    # Y[l] = experiment order[l] flattened in Fortran order: column c·T + t is coordinate c at t.
    y = np.empty((n_exp, m * t), dtype=data.dtype)
    for i, e in enumerate(order):
        y[i] = np.nan_to_num(np.asarray(data[e, :, :m]), nan=0).T.ravel()
    steps = t // 2
    n_in = m * t - steps
    drive = np.zeros((n_exp, n_units))
    for r in range(0, n_in, block_rows):
        rows = min(block_rows, n_in - r)
        drive += y[:, r : r + rows].astype(np.float64) @ rng.uniform(0, 0.5, size=(rows, n_units))
    spec = ReservoirSpec(n_units=n_units, alpha=alpha, lam=lam, tau=tau, x0=x0)
    states = Reservoir(spec, np.eye(n_units)).run(drive)
    split = int(n_exp * train_ratio)
    x_train, x_test = states[:split], states[split:]
    proj = x_test @ np.linalg.pinv(x_train)  # (test, train): X_test · pinv(X_train)
    n_test, points = n_exp - split, m * t
    truth = np.zeros((n_test, points))
    pred = np.zeros((n_test, points))
    for c in range(0, n_in, block_rows):  # the target is y[:, steps:], in column blocks
        cols = slice(c, min(c + block_rows, n_in))
        block = y[:, steps + cols.start : steps + cols.stop].astype(np.float64)
        truth[:, cols] = block[split:]
        pred[:, cols] = proj @ block[:split]
    truth = truth.reshape(n_test, -1, m, order="F")
    pred = pred.reshape(n_test, -1, m, order="F")
    with np.errstate(divide="ignore", invalid="ignore"):
        errors = np.sqrt(np.mean(np.square(truth - pred), axis=1) / np.var(truth, axis=1))
    # Eq. 8 of each un-flattened frame read as 5 markers, its height above the corners' plane
    # (the script computes no volume; the paper says only "for the target and the estimate").
    v_true = volume(heights(truth.reshape(-1, 5, 3)))
    v_pred = volume(heights(pred.reshape(-1, 5, 3)))
    return PaperResult(
        experiments=n_exp,
        train=split,
        test=n_test,
        frames=t,
        inputs=n_in,
        n_units=n_units,
        nrmse=_paper_summary(errors),
        volume_ape=summary(volume_ape(v_true, v_pred, floor_ul)),
        seconds=time.perf_counter() - start,
        w_in_bytes=n_in * n_units * 8,
    )


def _paper_order(n: int, dropped: Sequence[int] | None, rng: np.random.RandomState) -> np.ndarray:
    """The experiments the script keeps, in its permuted order (one draw from ``rng``)."""
    if dropped is None:
        dropped = PAPER_DROPPED if n == len(PAPER_DROPPED) + 399 else ()
    keep = np.delete(np.arange(n), list(dropped))
    return keep[rng.permutation(len(keep))]


def _paper_summary(errors: np.ndarray) -> dict[str, float]:
    """mean, std, median as the script prints them (NaN propagates, as in numpy)."""
    return {
        "mean": float(np.mean(errors)),
        "std": float(np.std(errors)),
        "median": float(np.median(errors)),
        "n": int(errors.size),
    }


def causal_on_paper_data(
    path: str | Path,
    candidate: Candidate,
    *,
    seed: int = 42,
    train_ratio: float = 0.7,
    val_ratio: float = 0.1,
    progress: bool = True,
) -> Report:
    """The causal protocol on a paper-shaped data set, with the paper's own test experiments.

    The model trains on the paper's training experiments but for the last
    ``val_ratio`` of all experiments (in the permuted order), on which β is
    chosen; every experiment is one segment. Horizons are in the data set's
    frames, which are resampled (each experiment to the same length).
    """
    data, dropped, _ = load_paper_data(path)
    order = _paper_order(len(data), dropped, np.random.RandomState(seed))
    split = int(len(order) * train_ratio)
    n_val = max(1, round(len(order) * val_ratio))
    role = {int(e): "train" for e in order[: split - n_val]}
    role |= {int(e): "val" for e in order[split - n_val : split]}
    role |= {int(e): "test" for e in order[split:]}
    result = train([path], [candidate], role=lambda seg: role[seg.index], progress=progress)
    tests = (seg for seg in read_segments(path) if role[seg.index] == "test")
    return evaluate({result.model.spec.variant: result.model}, tests, progress=progress)
