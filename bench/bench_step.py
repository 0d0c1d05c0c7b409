"""Per-frame compute: reservoir step + readout + geometry, N = 1000, D = 16, 4 horizons × 15.

    python bench/bench_step.py [--frames 2000] [--rounds 10] [--data twin|walk]

What the estimator daemon pays per frame and per pouch: one
``StreamingEstimator.update`` call (to the local frame, encode, PhysRes step,
readout of 4 × 15 outputs, decode, back to capture coordinates, 4 heights), timed
call by call from Python, for each readout precision. Beside it, in the same run
and interleaved round by round (the machine is shared): the reference's numpy
step + readout (``prc/model.py``, no geometry), and a reservoirpy
``Reservoir(1000) >> Ridge`` model stepped one frame at a time. Also: the kernel
alone (a Numba loop over the frames, no call overhead), the bytes of weights read
per frame, and how far each reduced precision moves the predictions from float64.

The readout is trained on twin data (``--data twin``, the default) or on random
walks, with β chosen on validation frames, so that W_out and its float32 error
are realistic. Writes ``bench/results/step.json`` and ``step.md``.

**Per variant** (``--variants``, default all): the same per-frame call for every
reservoir variant at N = 1000, float32 and float64 readout, interleaved round by
round, beside the variant's accuracy where ``bench/results/variants.json`` has it
(``bench/bench_variants.py``), whose chosen hyper-parameters it then times.

**Batched** (``--batch-sizes``, default 1,10,200,1000; ``--batch-only`` for this part
alone): ``StreamingModel.update_many`` for P pouches per call, on the shipped model
(``recordings/model.npz``, else the one trained here), every precision, 1 and 2 threads,
beside today's per-pouch ``_update`` loop and per-pouch ``update()`` calls in the same
run: µs per pouch-frame, weight bytes per batch and per pouch-frame, FLOP per batch and
the fraction of this machine's peak (measured in the same run). Writes
``bench/results/step_batch.json`` and ``step_batch.md``.

**Kernel and precision** (``--kernel``, alone): the served kernel at P = 1000 (one rig tick
per call), one and two threads, float32 / mixed / float64, beside the float64 kernel of
``--base`` (a git ref, default ``main``: its tree from ``git archive``, timed in a
subprocess between our rounds, so the same minutes); and each precision's largest
deviation from float64 (mm, every coordinate and height of every horizon) on held-out
twin pouches and on ``recordings/sample.mcap``, beside its rigorous readout bound. Writes
``bench/results/step_kernel.json`` and ``step_kernel.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import numba as nb
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from baseline_frame import PerFrameEstimator, _update
from common import RESULTS, percentiles, table, time_calls, write

from rt_estimator.core.fma import _fma_tile
from rt_estimator.core.geometry import calibrate, pouch_frame, to_local
from rt_estimator.core.metrics import nrmse
from rt_estimator.core.model import Model, load_model
from rt_estimator.core.readout import DEFAULT_HORIZONS, InputEncoding, accumulate, predict
from rt_estimator.core.reservoir import Reservoir, ReservoirSpec, input_weights
from rt_estimator.core.streaming import DEFAULT_TOLERANCE_MM, StreamingModel

FPS = 120
PRECISIONS = ("float32", "mixed", "float64")
VARIANTS = ("physres", "esn", "leaky-physres")
VARIANT_PRECISIONS = ("float32", "float64")
HORIZON_NAMES = ("8 ms", "0.25 s", "0.5 s", "1 s")


def heater_schedule(frames: int, rng: np.random.Generator) -> np.ndarray:
    """On/off pulses like the paper's (t_on 1–40 s, t_off 5–15 s)."""
    h = np.zeros(frames)
    t = 0
    while t < frames:
        on, off = int(rng.uniform(1, 40) * FPS), int(rng.uniform(5, 15) * FPS)
        h[t : t + on] = 1.0
        t += on + off
    return h


def forward_fill(markers: np.ndarray) -> np.ndarray:
    """Occluded (NaN) coordinates take their last seen value (the first frame is whole)."""
    m = markers.copy()
    for i in range(1, len(m)):
        bad = np.isnan(m[i])
        m[i][bad] = m[i - 1][bad]
    return m


def pouch_run(data: str, frames: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Captured markers (T, 5, 3) and heater (T,) of one pouch: from the twin or a random walk."""
    rng = np.random.default_rng(seed)
    heater = heater_schedule(frames, rng)
    if data == "twin":
        from rt_estimator.plant.twin import PouchParams, simulate_offline

        run = simulate_offline(PouchParams(), heater, seed=seed, pouch=f"bench-{seed}")
        return forward_fill(run.markers), heater
    local = np.zeros((frames, 5, 3))
    local[:, [1, 0, 3, 4], :2] = [(-10, 10), (10, 10), (10, -10), (-10, -10)]
    rise = np.convolve(heater, np.ones(3 * FPS) / (3 * FPS), mode="full")[:frames]
    local[:, 2, 2] = 0.5 + 2.5 * rise + np.cumsum(rng.normal(0, 0.002, frames))
    local += rng.normal(0, 0.2, local.shape)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return local @ (q * np.sign(np.linalg.det(q))) + rng.uniform(-200, 200, 3), heater


def train_model(
    data: str, seed: int, spec: ReservoirSpec | None = None, minutes: float = 8.0
) -> tuple[Model, dict]:
    """``spec`` (default PhysRes N = 1000, paper defaults), 15 coordinates + heater, β chosen
    on validation."""
    markers, heater = pouch_run(data, round(minutes * 60 * FPS), seed)
    rot, origin = pouch_frame(markers[:FPS])
    local = to_local(markers, rot, origin)
    enc = InputEncoding.from_rest(local[:FPS], scale_mm=1.0, heater=True)
    u = enc.encode(local, heater)
    spec = spec or ReservoirSpec(n_units=1000, seed=seed)
    res = Reservoir(spec, input_weights(spec, enc.n_inputs))
    split = int(0.8 * len(u))
    acc = accumulate(res, [(u[:split], u[:split, :15])], DEFAULT_HORIZONS, progress=False)
    x = res.run(u)
    stop = len(u) - max(DEFAULT_HORIZONS)
    y_val = np.hstack([u[split + h : stop + h, :15] for h in DEFAULT_HORIZONS])
    betas = [1e-6, 1e-4, 1e-2, 1.0, 1e2]
    scores = [
        float(np.mean(nrmse(y_val, predict(x[split:stop], w)))) for w in acc.solve_many(betas)
    ]
    beta = betas[int(np.argmin(scores))]
    model = Model(
        spec=spec, w_in=res.w_in, encoding=enc, horizons=DEFAULT_HORIZONS,
        w_out=acc.solve(beta), fps=FPS,
    )  # fmt: skip
    return model, {"data": data, "train_frames": split, "beta": beta, "val_nrmse": min(scores)}


def variant_specs(accuracy: dict | None) -> dict[str, ReservoirSpec]:
    """The spec to time per variant: the one evaluated in ``variants.json``, else the defaults."""
    specs = {v: ReservoirSpec(variant=v, n_units=1000) for v in VARIANTS}
    for name, desc in ((accuracy or {}).get("models") or {}).items():
        fields = {k: v for k, v in desc.items() if k in ReservoirSpec.__struct_fields__}
        specs[name] = ReservoirSpec(**fields)
    return specs


def load_accuracy(path: Path = RESULTS / "variants.json") -> dict | None:
    """Held-out accuracy per variant from ``bench_variants.py``'s JSON, if it was written."""
    if not path.is_file():
        return None
    report = json.loads(path.read_text()).get("held-out")
    if not report:
        return None
    truth = [h["scores"].get("truth", {}) for h in report["horizons"]]
    return {
        "source": str(path.relative_to(RESULTS.parent.parent)),
        "models": report["models"],
        "nrmse_truth": {n: [t[n]["nrmse_height"] if n in t else None for t in truth]
                        for n in [*report["models"], "persistence"]},
    }  # fmt: skip


def variant_costs(
    data: str = "twin",
    seed: int = 0,
    frames: int = 2000,
    rounds: int = 5,
    accuracy: dict | None = None,
    names: tuple[str, ...] = VARIANTS,
) -> dict:
    """Per-frame cost of each variant's ``StreamingEstimator.update`` (µs), interleaved."""
    specs = variant_specs(accuracy)
    total = frames * rounds
    markers, heater = pouch_run(data, total + FPS, seed + 1)
    rot, origin = pouch_frame(markers[:FPS])
    markers, heater = np.ascontiguousarray(markers[FPS:]), heater[FPS:]
    runners, info, ests = {}, {}, {}
    for name in names:
        spec = specs.get(name, ReservoirSpec(variant=name, n_units=1000))
        model, trained = train_model(data, seed, spec, minutes=4.0)
        info[name] = {"spec": {"variant": spec.variant, **msgspec.to_builtins(spec)},
                      "val_nrmse": trained["val_nrmse"]}  # fmt: skip
        for prec in VARIANT_PRECISIONS:
            est = PerFrameEstimator(model, 1, precision=prec)
            est.warm()
            est.reset(0, rot, origin)
            ests[name, prec] = est
            runners[name, prec] = lambda i, est=est: est.update(0, markers[i], heater[i])
    samples: dict = {k: [] for k in runners}
    for r in range(rounds):
        for key, fn in runners.items():
            samples[key].append(time_calls(lambda i, fn=fn, b=r * frames: fn(b + i), frames))
    out = {}
    for name in names:
        row = {**info[name]}
        for prec in VARIANT_PRECISIONS:
            row[prec] = percentiles(np.concatenate(samples[name, prec]))
            est = ests[name, prec]
            est.reset(0, rot, origin)
            _kernel_loop(est._step.args, markers[:10], heater[:10])
            t0 = time.perf_counter_ns()
            _kernel_loop(est._step.args, markers, heater)
            row[prec]["kernel_only_us"] = (time.perf_counter_ns() - t0) / total / 1e3
        if accuracy and name in accuracy["nrmse_truth"]:
            row["nrmse_truth"] = accuracy["nrmse_truth"][name]
        out[name] = row
    return {"frames": frames, "rounds": rounds, "accuracy_from": (accuracy or {}).get("source"),
            "persistence_nrmse_truth": (accuracy or {}).get("nrmse_truth", {}).get("persistence"),
            "variants": out}  # fmt: skip


def variants_markdown(v: dict) -> str:
    """The per-variant table: cost per frame beside held-out accuracy (vs the twin's truth)."""
    rows = []
    for name, r in v["variants"].items():
        acc = r.get("nrmse_truth") or [None] * len(HORIZON_NAMES)
        rows.append([name, r["float32"]["median_us"], r["float32"]["p99_us"],
                     r["float32"].get("kernel_only_us", "–"),
                     r["float64"]["median_us"], r["float64"]["p99_us"],
                     *(f"{a:.4f}" if a is not None else "–" for a in acc)])  # fmt: skip
    if v.get("persistence_nrmse_truth"):
        rows.append(["persistence", "–", "–", "–", "–", "–",
                     *(f"{a:.4f}" for a in v["persistence_nrmse_truth"])])  # fmt: skip
    head = ["variant", "f32 median µs", "f32 p99 µs", "f32 kernel alone µs", "f64 median µs",
            "f64 p99 µs",
            *(f"NRMSE {h}" for h in HORIZON_NAMES)]  # fmt: skip
    src = v.get("accuracy_from")
    note = (f"NRMSE: centre height vs the twin's truth on held-out pouches, from `{src}`."
            if src else "No accuracy: run `bench/bench_variants.py` first.")  # fmt: skip
    return f"""
## Per variant (N = 1000, {v["rounds"]} interleaved rounds of {v["frames"]} frames)

The whole per-frame call, as above, for each reservoir variant (float32 and float64
readout), and the float32 kernel alone (a Numba loop over the frames). The variants run
in interleaved rounds, so on a shared machine compare them with each other rather than
with numbers from another run. {note}

{table(head, rows)}
"""


@nb.njit
def _kernel_loop(args, markers, heater):
    """The estimator's kernel over many frames, called from Numba: its cost without dispatch."""
    for i in range(markers.shape[0]):
        _update(*args, 0, markers[i], heater[i])


# --- batched: P pouches per call ------------------------------------------------------------

BATCH_SIZES = (1, 10, 200, 1000)
SHIPPED = Path(__file__).resolve().parent.parent / "recordings" / "model.npz"


@nb.njit
def _per_pouch(args, slots, markers, heater):
    """Today's frame path for a batch: one ``_update`` per pouch, looped in Numba (no dispatch)."""
    for p in range(slots.shape[0]):
        _update(*args, slots[p], markers[p], heater[p])


@nb.njit
def _tile_in_l1(x, w, y, reps):
    """The readout's register tile on data that stays in L1: the kernel's own ceiling."""
    for _ in range(reps):
        if x.itemsize == 8:
            _fma_tile(x, w, y, 0, 0, 4, 3)
        else:
            _fma_tile(x, w, y, 0, 0, 6, 2)


def peak_gflops(matmul: bool = True) -> dict:
    """Peak FLOP/s of one core, float64 and float32: the FMA tile in L1 (best of 15 short
    runs: the machine is shared), and a 1000³ matmul (OpenBLAS on one thread, in a child
    process so that the setting takes)."""
    out = {}
    for dtype, (rows, cols) in ((np.float64, (4, 12)), (np.float32, (6, 16))):
        x, w, y = np.full((rows, 128), 0.5, dtype), np.full((128, cols), 0.25, dtype), \
            np.zeros((rows, cols), dtype)  # fmt: skip
        reps = 20_000
        _tile_in_l1(x, w, y, 10)
        best = min(_timed(_tile_in_l1, x, w, y, reps) for _ in range(15))
        out[f"fma_tile_{np.dtype(dtype).name}"] = 2 * rows * cols * 128 * reps / best / 1e9
    if not matmul:
        return out
    code = ("import time, numpy as np\n"
            "for d in (np.float64, np.float32):\n"
            "    a = np.random.default_rng(0).random((1000, 1000)).astype(d); a @ a\n"
            "    t = min((lambda t0: (a @ a, time.perf_counter() - t0)[1])(time.perf_counter())"
            " for _ in range(5))\n"
            "    print(2e9 / t / 1e9)\n")  # fmt: skip
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    if run.returncode == 0:
        f64, f32 = map(float, run.stdout.split())
        out |= {"matmul_float64": f64, "matmul_float32": f32}
    return out


def _timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def cpu_details() -> dict:
    """What /proc/cpuinfo says beyond the model name (family/model tell the core generation)."""
    keys = {"cpu family", "model", "cpu MHz", "cache size"}
    info: dict = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            k, _, v = line.partition(":")
            if k.strip() in keys and k.strip() not in info:
                info[k.strip()] = v.strip()
            if k.strip() == "flags" and "simd" not in info:
                info["simd"] = [f for f in ("sse4_2", "avx", "avx2", "fma", "avx512f")
                                if f in v.split()]  # fmt: skip
    except OSError:
        pass
    return info


def flop_per_pouch_frame(model: Model) -> dict:
    """Floating-point operations of one pouch-frame (an FMA counts 2), by part, for PhysRes.

    drive 2·D·N + N; the sigmoid per unit: its argument (4), the degree-11 polynomial
    (11 FMA), m squarings (2^m reduction of exp), 1/(1 + e) (2); readout 2·F·K; encode,
    decode and heights a few hundred. Min-max is integer work, not counted.
    """
    n, d = model.spec.n_units, model.encoding.n_inputs
    f, k = model.w_out.shape
    bound, m = abs(model.spec.alpha), 0
    while bound > 0.25:
        bound, m = bound / 2, m + 1
    n_h = len(model.horizons)
    return {"encode": 15 * 8 + 1, "drive": 2 * d * n + n, "sigmoid": n * (4 + 22 + m + 2),
            "readout": 2 * f * k, "decode": n_h * (15 * 12 + 120)}  # fmt: skip


def batch_scene(model: Model, n_pouches: int, n_frames: int, seed: int):
    """Twin frames of one pouch, seen by ``n_pouches`` pouches at random poses and offsets.

    Returns (calibrations, frames(i, P) → (markers (P, 5, 3), heater (P,)) for call i).
    """
    markers, heater = pouch_run("twin", n_frames + FPS, seed)
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(n_pouches, 3, 3)))
    q *= np.sign(np.linalg.det(q))[:, None, None]
    shift = rng.uniform(-500, 500, (n_pouches, 1, 3))
    offsets = rng.integers(0, n_frames, n_pouches)
    cals = [calibrate(markers[:FPS] @ q[p] + shift[p]) for p in range(n_pouches)]
    markers, heater = markers[FPS:], heater[FPS:]

    def frames(calls: range, p: int) -> tuple[np.ndarray, np.ndarray]:
        idx = (np.asarray(calls)[:, None] + offsets[:p]) % n_frames
        m = np.einsum("cpij,pjk->cpik", markers[idx], q[:p]) + shift[:p]
        return np.ascontiguousarray(m), np.ascontiguousarray(heater[idx])

    return cals, frames


def batch_costs(model: Model, about: str, sizes: tuple[int, ...], rounds: int,
                pouch_frames: int, threads: tuple[int, ...]) -> dict:  # fmt: skip
    """µs per pouch-frame of ``update_many`` at each P, precision and thread count, beside
    the per-pouch ``_update`` loop and per-pouch ``update()`` calls, round by round."""
    flop = flop_per_pouch_frame(model)
    total = sum(flop.values())
    cals, frames = batch_scene(model, max(sizes), 4000, seed=11)
    peaks, runs = [peak_gflops()], {}
    for p in sizes:  # the machine is shared: the peak is the best of one run per batch size
        runs[p] = batch_runs(model, p, cals, frames, rounds, pouch_frames, threads)
        peaks.append(peak_gflops(matmul=False))
    peak = {k: max(q.get(k, 0.0) for q in peaks) for k in peaks[0]}
    for dtype in ("float64", "float32"):
        peak[dtype] = max(v for k, v in peak.items() if k.endswith(dtype))
    rows = []
    for p, by_key in runs.items():
        for key, (est, call) in by_key.items():
            prec, method, th = key
            us, best = call["median_us"] / p, call["best_round_median_us"] / p
            wbytes = est.weight_bytes * (1 if method == "batched" else p)
            arith = "float32" if prec == "float32" else "float64"
            floor_us = ((total - flop["readout"]) / peak["float64"]
                        + flop["readout"] / peak[arith]) / 1e3  # fmt: skip
            rows.append({"precision": prec, "P": p, "method": method, "threads": th,
                         "us_per_pouch_frame": us, "best_round_us": best, "call": call,
                         "weight_bytes_per_batch": wbytes,
                         "weight_bytes_per_pouch_frame": wbytes / p,
                         "flop_per_batch": total * p, "gflops": total / best / 1e3,
                         "floor_at_peak_us": floor_us,
                         "fraction_of_peak": floor_us / best})  # fmt: skip
    return {"model": about, "served_precision": PerFrameEstimator(model, 1).precision,
            "bounds_mm": StreamingModel(model, 1).bounds_mm, "rounds": rounds,
            "pouch_frames_per_round": pouch_frames, "peak_gflops": peak, "cpu": cpu_details(),
            "flop_per_pouch_frame": flop, "rows": rows}  # fmt: skip


def batch_runs(model, p, cals, frames, rounds, pouch_frames, threads) -> dict:
    """{(precision, method, threads): (estimator, call percentiles)} for batches of ``p``."""
    calls = max(5, pouch_frames // p)
    slots = np.arange(p, dtype=np.int64)
    markers, heater = frames(range(rounds * calls), p)
    runners, ests = {}, {}
    for prec in PRECISIONS:
        for th in threads:
            est = ests[prec, "batched", th] = StreamingModel(model, p, prec, threads=th)
            runners[prec, "batched", th] = lambda i, e=est: e.update_many(
                slots, markers[i], heater[i])  # fmt: skip
        base = PerFrameEstimator(model, p, prec)
        ests[prec, "per-pouch _update loop", 1] = ests[prec, "per-pouch update() calls", 1] = base
        runners[prec, "per-pouch _update loop", 1] = lambda i, a=base._step.args: _per_pouch(
            a, slots, markers[i], heater[i])  # fmt: skip
        runners[prec, "per-pouch update() calls", 1] = lambda i, b=base: [
            b.update(s, markers[i, s], heater[i, s]) for s in slots]  # fmt: skip
    for est in ests.values():
        est.warm()
        for s, cal in enumerate(cals[:p]):
            est.reset(s, cal.rot, cal.origin, cal.rest_height_mm, cal.rest_local)
    samples: dict = {k: [] for k in runners}
    for r in range(rounds):
        for key, fn in runners.items():
            samples[key].append(time_calls(lambda i, fn=fn, b=r * calls: fn(b + i), calls))
    out = {}
    for k, v in samples.items():
        call = percentiles(np.concatenate(v))
        call["best_round_median_us"] = min(float(np.median(r)) for r in v) / 1e3
        out[k] = ests[k], call
    return out


def batch_model(trained: Model | None) -> tuple[Model, str]:
    """The shipped model when there is one (what the demo serves), else the one trained here."""
    if SHIPPED.exists() or trained is None:
        return load_model(SHIPPED), f"shipped {SHIPPED.relative_to(SHIPPED.parents[1])}"
    return trained, "trained by this benchmark on twin data"


def _row_order(r: dict) -> tuple:
    return PRECISIONS.index(r["precision"]), r["P"], r["method"] != "batched", r["threads"]


def batch_markdown(b: dict) -> str:
    peak, cpu = b["peak_gflops"], b["cpu"]
    served = b["served_precision"]
    head = ["precision", "P", "method", "threads", "µs / pouch-frame", "best round",
            "call p99 µs",
            "KiB weights / batch", "KiB / pouch-frame", "MFLOP / batch", "GFLOP/s (best)",
            "floor at peak µs", "of peak"]  # fmt: skip
    rows = [[r["precision"] + (" (served)" if r["precision"] == served else ""), r["P"],
             r["method"], r["threads"], r["us_per_pouch_frame"], r["best_round_us"],
             r["call"]["p99_us"],
             r["weight_bytes_per_batch"] / 1024, r["weight_bytes_per_pouch_frame"] / 1024,
             r["flop_per_batch"] / 1e6, r["gflops"], r["floor_at_peak_us"],
             f"{100 * r['fraction_of_peak']:.0f} %"]
            for r in sorted(b["rows"], key=_row_order)]  # fmt: skip
    flop = b["flop_per_pouch_frame"]
    parts = ", ".join(f"{k} {v / 1e3:.1f}k" for k, v in flop.items())
    bounds = ", ".join(f"{k} {v:.3g} mm" for k, v in b["bounds_mm"].items())
    return f"""
## Batched: P pouches per call (`StreamingModel.update_many`)

Model: {b["model"]}; it serves **{served}** (worst-case readout bounds: {bounds}).
CPU: family {cpu.get("cpu family")}, model {cpu.get("model")}, {cpu.get("cpu MHz")} MHz
nominal, {"/".join(cpu.get("simd", []))}. Peak of one core measured in this run:
float64 {peak["float64"]:.1f}, float32 {peak["float32"]:.1f} GFLOP/s (the readout's FMA tile
in L1: {peak.get("fma_tile_float64", 0):.1f} / {peak.get("fma_tile_float32", 0):.1f};
OpenBLAS 1000³ on one thread: {peak.get("matmul_float64", 0):.1f} /
{peak.get("matmul_float32", 0):.1f}).

"batched" is the whole frame path of P pouches in one call from Python; "per-pouch
`_update` loop" is today's kernel once per pouch, looped in Numba (no call overhead: the
most favourable baseline); "per-pouch update() calls" is today's Python call per pouch.
Median over {b["rounds"]} interleaved rounds, and the best round's median (the machine is
shared: the best round is closest to what the code costs alone). FLOP per pouch-frame: {parts}
(total {sum(flop.values()) / 1e3:.0f}k). "Floor at peak": that FLOP count at the measured
peak (readout at its arithmetic's, the rest at float64's); "of peak" = floor / best round.
Weights: W_in (float32) + W_out as stored, read from memory once per batch by "batched"
and once per pouch by the baselines.

{table(head, rows)}
"""


KERNEL_TIMER = """
import json, sys, time
import numpy as np
from rt_estimator.core.model import load_model
from rt_estimator.core.streaming import StreamingModel
model, p, th, calls = load_model(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
est = StreamingModel(model, p, "float64", threads=th)
est.warm()
rng = np.random.default_rng(0)
markers = np.asarray(model.encoding.rest).reshape(5, 3) + rng.normal(0, 0.2, (calls, p, 5, 3))
slots, heater = np.arange(p, dtype=np.int64), np.zeros(p)
for line in sys.stdin:
    t0 = time.perf_counter_ns()
    for i in range(calls):
        est.update_many(slots, markers[i], heater)
    print(json.dumps((time.perf_counter_ns() - t0) / (calls * p) / 1e3), flush=True)
"""
"""The timing loop of :func:`.streaming.serving_cost_us`, for a tree of another commit."""


def kernel_costs(model_path: Path, base: str, pouches: int, rounds: int) -> dict:
    """µs per pouch-frame at P = ``pouches``: ours per precision and thread count, and the
    float64 kernel of ``base``, round by round (a round: one timed loop each)."""
    import tempfile

    from rt_estimator.core.streaming import PRECISIONS as SERVED

    model = load_model(model_path)
    calls = 20
    rng = np.random.default_rng(0)
    markers = (np.asarray(model.encoding.rest).reshape(5, 3)
               + rng.normal(0, 0.2, (calls, pouches, 5, 3)))  # fmt: skip
    slots, heater = np.arange(pouches, dtype=np.int64), np.zeros(pouches)
    ests = {(prec, th): StreamingModel(model, pouches, prec, threads=th)
            for prec in SERVED for th in (1, 2)}  # fmt: skip
    for est in ests.values():
        est.warm()
    samples: dict[str, list[float]] = {f"{prec}, {th} thread(s)": [] for prec, th in ests}
    tree = Path(tempfile.mkdtemp(prefix="bench-base-"))
    repo = Path(__file__).resolve().parent.parent
    archive = subprocess.run(["git", "-C", str(repo), "archive", base, "rt_estimator"],
                             check=True, capture_output=True).stdout  # fmt: skip
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    env = {**os.environ, "PYTHONPATH": str(tree), "NUMBA_CACHE_DIR": str(tree / "cache")}
    timers = {th: subprocess.Popen([sys.executable, "-c", KERNEL_TIMER, str(model_path),
                                    str(pouches), str(th), str(calls)], env=env,
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
              for th in (1, 2)}  # fmt: skip
    for th in (1, 2):
        samples[f"{base} float64, {th} thread(s)"] = []
    for _ in range(rounds):
        for (prec, th), est in ests.items():
            t0 = time.perf_counter_ns()
            for i in range(calls):
                est.update_many(slots, markers[i], heater)
            samples[f"{prec}, {th} thread(s)"].append(
                (time.perf_counter_ns() - t0) / (calls * pouches) / 1e3
            )
        for th, proc in timers.items():
            proc.stdin.write("go\n")
            proc.stdin.flush()
            samples[f"{base} float64, {th} thread(s)"].append(json.loads(proc.stdout.readline()))
    for proc in timers.values():
        proc.stdin.close()
        proc.wait()
    return {k: {"median_us": float(np.median(v)), "best_us": float(min(v)), "rounds": v}
            for k, v in samples.items()}  # fmt: skip


def kernel_deviations(model: Model, pouches: int, minutes: float) -> dict:
    """Each precision's largest deviation from float64 (mm) on held-out twin pouches (seeds
    the training world never had) and on the sample recording, with the readout bounds."""
    from rt_estimator.core.geometry import calibrate as _cal
    from rt_estimator.core.streaming import Stream, precision_deviations, readout_bounds_mm
    from rt_estimator.offline.segments import read_segments

    twin = []
    for k in range(pouches):
        markers, heater = pouch_run("twin", round(minutes * 60 * FPS), 900 + k)
        cal = _cal(markers[:FPS])
        twin.append(Stream(cal.rot, cal.origin, cal.rest_height_mm, cal.rest_local,
                           markers, heater))  # fmt: skip
    sample = []
    for seg in read_segments(SHIPPED.parent / "sample.mcap"):
        cal = seg.calibration
        from rt_estimator.core.geometry import to_global

        sample.append(Stream(cal.rot, cal.origin, cal.rest_height_mm, cal.rest_local,
                             to_global(seg.local, cal.rot, cal.origin), seg.heater))  # fmt: skip
    out = {"bounds_mm": readout_bounds_mm(model)}
    for name, streams in (("twin", twin), ("sample.mcap", sample)):
        out[name] = {"streams": len(streams), "frames": int(sum(len(s.heater) for s in streams)),
                     "worst_mm": precision_deviations(model, streams)}  # fmt: skip
    return out


def kernel_markdown(costs: dict, dev: dict, base: str, pouches: int) -> str:
    ref = {th: costs[f"{base} float64, {th} thread(s)"]["median_us"] for th in (1, 2)}
    rows = [[k, v["median_us"], v["best_us"], ref[int(k.split(", ")[1][0])] / v["median_us"]]
            for k, v in costs.items()]  # fmt: skip
    head = ["kernel", "µs / pouch-frame (median)", "best round", f"× faster than {base}"]
    dev_rows = [[p, dev["bounds_mm"][p], dev["twin"]["worst_mm"][p],
                 dev["sample.mcap"]["worst_mm"][p]] for p in ("float32", "mixed")]  # fmt: skip
    return f"""
## Kernel at P = {pouches}: `StreamingModel.update_many`, one rig tick per call

{table(head, rows)}

## Precision: largest deviation from float64, mm (tolerance 0.01 mm)

Twin: {dev["twin"]["streams"]} held-out pouches, {dev["twin"]["frames"]} frames; sample.mcap:
{dev["sample.mcap"]["streams"]} segments, {dev["sample.mcap"]["frames"]} frames.

{table(["precision", "readout bound", "twin", "sample.mcap"], dev_rows)}
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=2000, help="frames per method per round")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--data", choices=("twin", "walk"), default="twin")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help="variants to time per frame, comma-separated, or none")  # fmt: skip
    p.add_argument("--batch-sizes", default=",".join(map(str, BATCH_SIZES)),
                   help="pouches per batched call, comma-separated, or none")  # fmt: skip
    p.add_argument("--batch-threads", default="1,2", help="thread counts of the batched call")
    p.add_argument("--batch-only", action="store_true", help="only the batched part")
    p.add_argument("--kernel", action="store_true", help="only the kernel and precision part")
    p.add_argument("--base", default="main", help="git ref of the float64 baseline (--kernel)")
    p.add_argument("--pouches", type=int, default=1000, help="P of --kernel")
    p.add_argument("--minutes", type=float, default=5.0, help="twin minutes per pouch (--kernel)")
    a = p.parse_args(argv)
    if a.kernel:
        costs = kernel_costs(SHIPPED, a.base, a.pouches, a.rounds)
        dev = kernel_deviations(load_model(SHIPPED), 4, a.minutes)
        body = kernel_markdown(costs, dev, a.base, a.pouches)
        write("step_kernel", "Kernel cost and precision", {"costs": costs, "deviations": dev},
              body, "python bench/bench_step.py --kernel")  # fmt: skip
        print(body)
        return 0

    sizes = tuple(int(v) for v in a.batch_sizes.split(",") if v and v != "none")
    model = trained = None
    if not (a.batch_only and SHIPPED.exists()):
        model, trained = train_model(a.data, a.seed)
    if sizes:
        shipped, about = batch_model(model)
        threads = tuple(int(v) for v in a.batch_threads.split(","))
        batched = batch_costs(shipped, about, sizes, max(a.rounds // 2, 3), a.frames, threads)
        body = batch_markdown(batched)
        command = "python bench/bench_step.py" + " --batch-only" * a.batch_only
        write("step_batch", "Per-frame compute, batched", {"batched": batched}, body, command)
        print(body)
    if a.batch_only:
        return 0
    total = a.frames * a.rounds
    markers, heater = pouch_run(a.data, total + FPS, a.seed + 1)
    rot, origin = pouch_frame(markers[:FPS])
    markers, heater = np.ascontiguousarray(markers[FPS:]), heater[FPS:]

    # Ours, one estimator per precision, all on the same frames.
    ests = {}
    for prec in PRECISIONS:
        est = PerFrameEstimator(model, 1, precision=prec)
        est.warm()
        est.reset(0, rot, origin)
        ests[prec] = est

    # The reference's numpy step + readout, on the same inputs.
    u = model.encoding.encode(to_local(markers, rot, origin), heater)
    w_in, w_out = model.w_in, np.ascontiguousarray(model.w_out[:-1])
    x_ref = [np.zeros(model.spec.n_units)]

    def reference(i: int) -> None:
        a_ = np.dot(u[i], w_in) + x_ref[0]
        op = 2 * (a_ - a_.min()) / (a_.max() - a_.min()) - 1  # normalize(·, −1, 1)
        f = 1 / (1 + np.exp(-model.spec.alpha * op))
        x_ref[0] = np.hstack((np.zeros(1), f[:-1]))  # sigma(·, λ = 1)
        np.dot(x_ref[0], w_out)

    def ours(est):
        return lambda i: est.update(0, markers[i], heater[i])

    runners = {f"ours ({p})": ours(ests[p]) for p in PRECISIONS}
    runners["numpy reference"] = reference
    rpy = reservoirpy_model(u[: 4 * FPS * 60], model)
    if rpy is not None:
        runners["reservoirpy"] = lambda i: rpy.step(u[i])

    samples: dict[str, list[np.ndarray]] = {k: [] for k in runners}
    for r in range(a.rounds):
        base = r * a.frames
        for name, fn in runners.items():
            samples[name].append(time_calls(lambda i, fn=fn, b=base: fn(b + i), a.frames))
    stats = {k: percentiles(np.concatenate(v)) for k, v in samples.items()}

    # The kernel alone: no Python, no dispatch (the estimator's bound arguments, reused).
    kernel_us = {}
    for prec, est in ests.items():
        est.reset(0, rot, origin)
        _kernel_loop(est._step.args, markers[:10], heater[:10])
        t0 = time.perf_counter_ns()
        _kernel_loop(est._step.args, markers, heater)
        kernel_us[prec] = (time.perf_counter_ns() - t0) / total / 1e3

    # What each reduced precision does to the predictions (same frames, mm).
    preds = {}
    for prec, est in ests.items():
        est.reset(0, rot, origin)
        preds[prec] = np.array(
            [est.update(0, m, h)[0].copy() for m, h in zip(markers, heater, strict=True)]
        )
    errors = {
        p: {
            "max_abs_mm": float(np.max(np.abs(preds[p] - preds["float64"]))),
            "bound_mm": ests[p].bounds_mm[p],
        }
        for p in PRECISIONS
    }

    n = model.spec.n_units
    state_bytes = 2 * n * 8  # read x(t − τ), write x(t)
    result = {
        "config": {
            "n_units": n,
            "n_inputs": model.encoding.n_inputs,
            "horizons": list(model.horizons),
            "outputs": model.w_out.shape[1],
            "frames": a.frames,
            "rounds": a.rounds,
            **trained,
        },
        "per_frame": stats,
        "kernel_only_us": kernel_us,
        "bytes_per_frame": {p: ests[p].weight_bytes + state_bytes for p in PRECISIONS},
        "readout_error": errors,
        "auto_precision": PerFrameEstimator(model, 1).precision,
        "tolerance_mm": DEFAULT_TOLERANCE_MM,
        "ratios": {
            f"{base} / ours ({p})": stats[base]["median_us"] / stats[f"ours ({p})"]["median_us"]
            for p in PRECISIONS
            for base in ("numpy reference", "reservoirpy")
            if base in stats
        },
    }
    names = tuple(v for v in a.variants.split(",") if v and v != "none")
    body = markdown(result)
    if names:
        result["per_variant"] = variant_costs(a.data, a.seed, a.frames, max(a.rounds // 2, 1),
                                              load_accuracy(), names)  # fmt: skip
        body += variants_markdown(result["per_variant"])
    write("step", "Per-frame compute", result, body)
    print(body)
    return 0


def reservoirpy_model(u_train: np.ndarray, model: Model):
    """``Reservoir(1000) >> Ridge`` fitted on the same inputs and targets, or None if absent."""
    try:
        from reservoirpy.nodes import Reservoir as RpyReservoir
        from reservoirpy.nodes import Ridge
    except ImportError:
        return None
    h = max(model.horizons)
    y = np.hstack([u_train[k : len(u_train) - h + k, :15] for k in model.horizons])
    rpy = RpyReservoir(model.spec.n_units, seed=0) >> Ridge(ridge=1e-6)
    rpy.fit(u_train[: len(y)], y, warmup=100)
    return rpy


def markdown(r: dict) -> str:
    c = r["config"]
    rows = [
        [name, s["median_us"], s["p90_us"], s["p99_us"], s["n"]]
        for name, s in r["per_frame"].items()
    ]
    prec_rows = [
        [p, r["kernel_only_us"][p], r["bytes_per_frame"][p] / 1024,
         r["readout_error"][p]["max_abs_mm"], r["readout_error"][p]["bound_mm"]]
        for p in PRECISIONS
    ]  # fmt: skip
    ratio_rows = [[k, v] for k, v in r["ratios"].items()]
    prec_head = ["precision", "kernel alone (µs)", "KiB / frame", "max error (mm)", "bound (mm)"]
    return f"""
N = {c["n_units"]}, D = {c["n_inputs"]} (15 coordinates + heater), horizons {c["horizons"]} frames
→ {c["outputs"]} outputs. Readout trained on {c["data"]} data ({c["train_frames"]} frames,
β = {c["beta"]:g} chosen on validation, NRMSE {c["val_nrmse"]:.3f}). {c["rounds"]} interleaved
rounds of {c["frames"]} frames per method.

## Per frame, one call from Python (µs)

"ours" is the whole per-frame path of the daemon (local frame, encode, step, readout,
decode, capture frame, 4 heights); the baselines are step + readout only.

{table(["method", "median", "p90", "p99", "frames"], rows)}

## Ratios of medians (same run)

{table(["baseline / ours", "×"], ratio_rows)}

## Readout precision

"auto" picks **{r["auto_precision"]}** for this model (the fastest whose rigorous worst-case
bound is within {r["tolerance_mm"]} mm). Kernel alone = a Numba loop over the frames (no call
overhead). Bytes = W_in + W_out streamed, plus the state read and written.

{table(prec_head, prec_rows)}
"""


if __name__ == "__main__":
    sys.exit(main())
