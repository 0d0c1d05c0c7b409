"""A paper-shaped data set (experiments, frames, 16) from the twin, as the paper's was made.

Each experiment is one (t_on, t_off) pair repeated 5 times plus the 7.5 s pause,
simulated at 120 Hz for its real duration and resampled to a fixed length; a few
experiments get a corner-label swap (the paper's protocol drops its 17 mislabelled ones).
"""

from __future__ import annotations

import math
import zlib
from pathlib import Path

import msgspec
import numba as nb
import numpy as np

from ..core.seeds import derive_rng
from ..ops.progress import Progress
from . import capture_model as cap
from .capture_model import CaptureParams
from .schedule import Schedule
from .twin import AUX_HEIGHT, MAX_SUBSTEP_S, N_AUX, PouchParams, draw_pouch, rest_state, step_frame

__all__ = [
    "COLUMNS",
    "PAPER_DROPPED",
    "DatasetInfo",
    "load_paper_data",
    "make_dataset",
    "mislabelled_experiments",
]

PAPER_DROPPED = (28, 29, 30, 31, 97, 98, 99, 135, 144, 198, 328, 369, 408, 409, 410, 411, 412)
"""Experiments the paper's protocol drops (DESIGN §6): the mislabelled ones in a 416 data set."""


class DatasetInfo(msgspec.Struct, kw_only=True):
    """What is in a data set file; written beside it as ``<name>.json``."""

    shape: tuple[int, int, int]
    dtype: str
    columns: list[str]
    rate_hz: float
    seed: int
    t_on_s: list[float]
    t_off_s: list[float]
    repeats: int
    pause_s: float
    duration_s: list[float]
    """Real duration of each experiment, before resampling to the fixed length."""
    pouch: list[int]
    """Index (into ``pouches``) of the pouch each experiment ran on, back to back."""
    mislabelled: list[int]
    """Experiments with two corner labels swapped from some frame on (the paper drops them)."""
    pouches: list[PouchParams]
    capture: CaptureParams
    truth: str | None = None
    """File with the true centre heights (E, F), float32, if written."""


COLUMNS = [f"m{m}{ax}" for m in range(5) for ax in "xyz"] + ["heater"]


@nb.njit(parallel=True, cache=True)
def _dataset(P, c, chains, heater, offsets, swap_from, swap_a, swap_b, dt, nsub, S, CS, rngs,
             out, hts, r0, r1):  # fmt: skip
    """Experiments ``r0 … r1-1`` of every pouch's chain, one pouch per thread; each pouch's
    state (``S``, ``CS``, ``rngs``) carries on from the previous call."""
    n_frames = out.shape[1]
    for k in nb.prange(P.shape[0]):
        p = P[k]
        s = S[k]
        cs = CS[k]
        rng = rngs[k : k + 1]
        first, last = chains[k] + r0, min(chains[k] + r1, chains[k + 1])
        longest = 1
        for e in range(first, last):
            longest = max(longest, offsets[e + 1] - offsets[e])
        noisy = np.empty((longest, 5, 3))
        hbuf = np.empty(longest)
        true = np.empty((5, 3))
        aux = np.empty(N_AUX)
        for e in range(first, last):
            n = offsets[e + 1] - offsets[e]
            duty = heater[offsets[e] : offsets[e + 1]]
            for i in range(n):
                step_frame(p, c, duty[i], dt, nsub, s, cs, rng, true, noisy[i], aux)
                hbuf[i] = aux[AUX_HEIGHT]
            if swap_from[e] >= 0:
                for i in range(swap_from[e], n):
                    for j in range(3):
                        a, b = noisy[i, swap_a[e], j], noisy[i, swap_b[e], j]
                        noisy[i, swap_a[e], j], noisy[i, swap_b[e], j] = b, a
            # Resample to the fixed length, as the paper did: linear (NaN spreads to its
            # neighbours), the heater by nearest frame so it stays on/off.
            for f in range(n_frames):
                x = f * (n - 1) / (n_frames - 1)
                i0 = min(int(x), n - 1)
                i1 = min(i0 + 1, n - 1)
                w = x - i0
                for m in range(5):
                    for j in range(3):
                        v = noisy[i0, m, j]
                        if w > 0.0:
                            v = (1.0 - w) * v + w * noisy[i1, m, j]
                        out[e, f, 3 * m + j] = v
                out[e, f, 15] = duty[i1 if w >= 0.5 else i0]
                if hts.shape[0] > 0:
                    hts[e, f] = hbuf[i0] if w == 0.0 else (1.0 - w) * hbuf[i0] + w * hbuf[i1]


def mislabelled_experiments(experiments: int, rng: np.random.Generator) -> list[int]:
    """Which experiments get a labelling error: the paper's 17 in a 416 set, else ≈ 4 %."""
    if experiments == len(PAPER_DROPPED) + 399:
        return list(PAPER_DROPPED)
    n = max(1, round(0.04 * experiments))
    return sorted(int(e) for e in rng.choice(experiments, n, replace=False))


def make_dataset(
    path: str | Path,
    *,
    experiments: int = 416,
    frames: int = 19588,
    seed: int = 0,
    pouches: int = 8,
    capture: CaptureParams | None = None,
    truth_path: str | Path | None = None,
    progress: Progress | None = None,
) -> DatasetInfo:
    """Write a paper-shaped data set (experiments, frames, 16) of float32 to ``path`` (.npy).

    Each experiment is one (t_on, t_off) pair of the paper's grid (distinct pairs while
    there are enough), repeated 5 times, then the 7.5 s pause, simulated at 120 Hz for
    its real duration and resampled to ``frames``. Experiments run back to back on
    ``pouches`` pouches (contiguous blocks), so each starts from what the previous one
    left. Columns: the 15 coordinates (marker 0 x, y, z, …, marker 4) then the heater.
    Occluded markers are NaN; the mislabelled experiments are listed in the sidecar.
    """
    path = Path(path)
    capture = capture or CaptureParams()
    if experiments < 1 or frames < 2 or not 1 <= pouches <= experiments:
        raise ValueError("need experiments >= 1, frames >= 2 and 1 <= pouches <= experiments")
    rng = derive_rng(seed, "dataset")
    grid = [(float(a), float(b)) for a in range(1, 41) for b in range(5, 16)]
    picks = (rng.permutation(len(grid))[:experiments] if experiments <= len(grid)
             else rng.integers(0, len(grid), experiments))  # fmt: skip
    pairs = [grid[i] for i in picks]
    schedules = [Schedule(pairs=(pr,), source="schedule") for pr in pairs]
    series = [s.heater(capture.rate_hz) for s in schedules]
    offsets = np.r_[0, np.cumsum([len(h) for h in series])].astype(np.int64)
    chains = np.round(np.linspace(0, experiments, pouches + 1)).astype(np.int64)
    params = [draw_pouch(seed, f"dataset-{k}") for k in range(pouches)]
    bad = mislabelled_experiments(experiments, rng)
    swap_from = np.full(experiments, -1, dtype=np.int64)
    swap_a, swap_b = np.zeros(experiments, np.int64), np.zeros(experiments, np.int64)
    for e in bad:
        swap_from[e] = rng.integers(0, len(series[e]) // 2)
        swap_a[e], swap_b[e] = rng.choice([1, 0, 3, 4], 2, replace=False)
    out = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32,
                                    shape=(experiments, frames, 16))  # fmt: skip
    hts = (np.lib.format.open_memmap(truth_path, mode="w+", dtype=np.float32,
                                     shape=(experiments, frames))
           if truth_path else np.empty((0, frames), np.float32))  # fmt: skip
    rngs = np.concatenate([cap.new_rng(seed, zlib.crc32(b"dataset"), k) for k in range(pouches)])
    P = np.stack([p.vector() for p in params])
    S = np.empty((pouches, 3))
    for k in range(pouches):
        rest_state(P[k], S[k])
    CS = np.zeros((pouches, cap.STATE_SIZE), dtype=np.int64)
    dt, heater = 1.0 / capture.rate_hz, np.concatenate(series)
    rounds = int(np.diff(chains).max())
    step = max(1, math.ceil(rounds / 25))  # a progress line between calls; few barriers
    for r0 in range(0, rounds, step):
        _dataset(P, capture.vector(), chains, heater, offsets, swap_from, swap_a, swap_b, dt,
                 max(1, math.ceil(dt / MAX_SUBSTEP_S)), S, CS, rngs, out, hts, r0,
                 r0 + step)  # fmt: skip
        if progress is not None and progress.due():
            done = int(np.minimum(np.diff(chains), r0 + step).sum())
            progress.show(f"{done} of {experiments} experiments", done / experiments)
    out.flush()
    del out
    if truth_path:
        hts.flush()
    info = DatasetInfo(
        shape=(experiments, frames, 16),
        dtype="float32",
        columns=COLUMNS,
        rate_hz=capture.rate_hz,
        seed=seed,
        t_on_s=[a for a, _ in pairs],
        t_off_s=[b for _, b in pairs],
        repeats=schedules[0].repeats,
        pause_s=schedules[0].pause_s,
        duration_s=[s.duration_s for s in schedules],
        pouch=[int(np.searchsorted(chains, e, side="right") - 1) for e in range(experiments)],
        mislabelled=[int(e) for e in bad],
        pouches=params,
        capture=capture,
        truth=str(truth_path) if truth_path else None,
    )
    path.with_suffix(".json").write_bytes(msgspec.json.format(msgspec.json.encode(info)))
    return info


def load_paper_data(path: str | Path) -> tuple[np.ndarray, list[int], np.ndarray | None]:
    """A paper-shaped data set (E, F, 16) (memory-mapped), the experiments to leave out, and
    the twin's true heights (E, F) if its sidecar names a truth file.

    Left out: the mislabelled experiments of the sidecar (``<name>.json``), or
    without one the published 17 of a 416-experiment set.
    """
    path = Path(path)
    data = np.load(path, mmap_mode="r", allow_pickle=False)
    if data.ndim != 3 or data.shape[2] != len(COLUMNS):
        raise ValueError(f"{path}: expected (experiments, frames, 16), got {data.shape}")
    sidecar = path.with_suffix(".json")
    info = msgspec.json.decode(sidecar.read_bytes(), type=DatasetInfo) if sidecar.exists() else None
    if info is not None:
        dropped = list(info.mislabelled)
    else:
        dropped = list(PAPER_DROPPED) if len(data) == len(PAPER_DROPPED) + 399 else []
    truth = None
    if info is not None and info.truth:
        # As written (relative to where `dataset` ran), else beside the data set.
        found = [p for p in (Path(info.truth), path.parent / Path(info.truth).name) if p.exists()]
        if found:
            truth = np.load(found[0], mmap_mode="r", allow_pickle=False)
    return data, dropped, truth
