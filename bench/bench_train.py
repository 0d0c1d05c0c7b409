"""Paper-scale training cost: a readout on 399 sequences × 19588 frames at N = 1000.

    python bench/bench_train.py [--small] [--data walk|twin] [--sequences 399] [--frames 19588]

The sequences are made on the fly (random walks of the 15 coordinates plus a heater
square wave, or twin runs), so the data set is never in memory, and stream through
the reservoir into the ridge accumulator (XᵀX and XᵀY, chunk by chunk, float64),
which then solves for several β from one eigendecomposition. Reports wall and CPU
time and the process's peak RSS, beside what the reference approach — pinv of the
full state matrix — needs: the matrix alone is T·(N + 1)·8 bytes. ``--small`` is a
quick check (a few sequences) that also runs the reference on the same data and
compares the two readouts. Writes ``bench/results/train.json`` and ``train.md``
(``train_small.*`` with ``--small``).
"""

from __future__ import annotations

import argparse
import sys
import time
import tracemalloc
from collections.abc import Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import peak_rss_mb, table, write

from rt_estimator.core.readout import DEFAULT_HORIZONS, accumulate, predict, targets
from rt_estimator.core.reservoir import Reservoir, ReservoirSpec, input_weights

FPS = 120
WASHOUT = 100
BETAS = (0.0, 1e-6, 1e-3, 1.0)


def walk_sequence(frames: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Scaled local coordinates as a random walk, and a heater square wave: (u, z)."""
    z = np.cumsum(rng.normal(0, 0.01, size=(frames, 15)), axis=0)
    period = int(rng.uniform(10, 50) * FPS)
    heater = (np.arange(frames) // period % 2).astype(np.float64)
    return np.hstack([z, heater[:, None]]), z


def twin_sequence(frames: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One twin run (a random pouch and schedule), in its local frame, 1 mm per unit."""
    from rt_estimator.core.geometry import pouch_frame, to_local
    from rt_estimator.plant.twin import draw_pouch, simulate_offline

    seed = int(rng.integers(2**31))
    heater = np.zeros(frames)
    t = 0
    while t < frames:
        on, off = int(rng.uniform(1, 40) * FPS), int(rng.uniform(5, 15) * FPS)
        heater[t : t + on] = 1.0
        t += on + off
    run = simulate_offline(draw_pouch(seed, f"train-{seed}"), heater, seed=seed)
    m = run.markers.reshape(frames, 15)
    seen = np.where(np.isnan(m), 0, np.arange(frames)[:, None])  # forward-fill occlusions
    m = m[np.maximum.accumulate(seen, axis=0), np.arange(15)].reshape(frames, 5, 3)
    local = to_local(m, *pouch_frame(m[:FPS])).reshape(frames, 15)
    z = local - local[:FPS].mean(axis=0)
    return np.hstack([z, heater[:, None]]), z


SOURCES = {"walk": walk_sequence, "twin": twin_sequence}


def sequences(source: str, n: int, frames: int, seed: int) -> Iterator[tuple]:
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield SOURCES[source](frames, rng)


def reference_check(res: Reservoir, source: str, seed: int) -> dict:
    """On 6 × 3000 frames: the reference (the full state matrix, then pinv) beside ours."""
    segs = list(sequences(source, 6, 3000, seed))
    out = {}
    for name in ("ours", "reference"):
        tracemalloc.start()
        t0 = time.perf_counter()
        if name == "ours":
            w = accumulate(res, segs, DEFAULT_HORIZONS, washout=WASHOUT, progress=False).solve()
        else:
            xs, ys = [], []
            for u, z in segs:
                stop = len(u) - max(DEFAULT_HORIZONS)
                xs.append(np.hstack([res.run(u)[WASHOUT:stop], np.ones((stop - WASHOUT, 1))]))
                ys.append(targets(z, DEFAULT_HORIZONS, WASHOUT, stop))
            x, y = np.vstack(xs), np.vstack(ys)
            w_ref = np.linalg.pinv(x) @ y
        out[name] = {"s": time.perf_counter() - t0, "traced_peak_mb": _traced_peak_mb()}
    fit_ours, fit_ref = predict(x[:, :-1], w), x @ w_ref
    out["frames"] = 6 * 3000
    out["max_fit_difference"] = float(np.max(np.abs(fit_ours - fit_ref)))
    out["fit_scale"] = float(np.max(np.abs(fit_ref)))
    return out


def _traced_peak_mb() -> float:
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / 2**20


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--small", action="store_true", help="6 × 3000 frames, print, write nothing")
    p.add_argument("--data", choices=tuple(SOURCES), default="walk")
    p.add_argument("--sequences", type=int, default=399)
    p.add_argument("--frames", type=int, default=19588)
    p.add_argument("--units", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.small:
        a.sequences, a.frames = 6, 3000

    spec = ReservoirSpec(n_units=a.units, seed=a.seed)
    res = Reservoir(spec, input_weights(spec, 16))
    res.run(np.zeros((2, 16)))  # compile outside the timing
    total = a.sequences * a.frames

    t0, c0 = time.perf_counter(), time.process_time()
    acc = accumulate(
        res, sequences(a.data, a.sequences, a.frames, a.seed), DEFAULT_HORIZONS,
        washout=WASHOUT, total_frames=total,
    )  # fmt: skip
    t_acc = time.perf_counter() - t0
    acc.solve_many(BETAS)
    t_all, cpu = time.perf_counter() - t0, time.process_time() - c0
    rss = peak_rss_mb()

    result = {
        "config": {
            "sequences": a.sequences,
            "frames": a.frames,
            "units": a.units,
            "data": a.data,
            "horizons": list(DEFAULT_HORIZONS),
            "washout": WASHOUT,
            "betas": list(BETAS),
        },
        "ours": {
            "rows": acc.n_rows,
            "accumulate_s": t_acc,
            "solve_s": t_all - t_acc,
            "total_s": t_all,
            "cpu_s": cpu,
            "frames_per_s": total / t_all,
            "peak_rss_mb": rss,
            "gram_mb": acc.gram.nbytes / 2**20,
        },
        "reference_state_matrix_gb": acc.n_rows * (a.units + 1) * 8 / 1e9,
        "small_check": reference_check(res, a.data, a.seed),
    }
    if not a.small:
        write("train", "Training cost", result, markdown(result))
    print(markdown(result))
    return 0


def markdown(r: dict) -> str:
    c, o, chk = r["config"], r["ours"], r["small_check"]
    rows = [
        ["streaming ridge (ours)", chk["ours"]["s"], chk["ours"]["traced_peak_mb"]],
        ["pinv of the state matrix", chk["reference"]["s"], chk["reference"]["traced_peak_mb"]],
    ]
    return f"""
{c["sequences"]} sequences × {c["frames"]} frames ({c["data"]} data), N = {c["units"]}, D = 16,
horizons {c["horizons"]} → 60 outputs, washout {c["washout"]}; solved for β ∈ {c["betas"]}.

**{o["total_s"]:.1f} s** ({o["frames_per_s"]:,.0f} frames/s; accumulate {o["accumulate_s"]:.1f} s,
solve {o["solve_s"]:.1f} s; CPU {o["cpu_s"]:.0f} s), **peak RSS {o["peak_rss_mb"]:.0f} MiB** for
the whole process; the accumulated Gram matrix is {o["gram_mb"]:.0f} MiB. The reference approach
needs the state matrix alone, {r["reference_state_matrix_gb"]:.1f} GB ({o["rows"]:,} rows ×
{c["units"] + 1} float64 columns), before pinv's workspace.

Beside the reference on {chk["frames"]:,} frames (array memory traced by `tracemalloc`):

{table(["method", "time (s)", "peak array memory (MiB)"], rows)}

Both readouts give the same fit there: max difference {chk["max_fit_difference"]:.2g}
(fit values up to {chk["fit_scale"]:.2g}).
"""


if __name__ == "__main__":
    sys.exit(main())
