"""Per-frame compute: reservoir step + readout + geometry, N = 1000, D = 16, 4 horizons × 15.

    python bench/bench_step.py [--frames 2000] [--rounds 10] [--data twin|walk]

What the estimator daemon pays per frame and per pouch: one
``StreamingModel.update`` call (to the local frame, encode, PhysRes step,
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
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import msgspec
import numba as nb
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, percentiles, table, time_calls, write

from rt_estimator.core.geometry import pouch_frame, to_local
from rt_estimator.core.metrics import nrmse
from rt_estimator.core.model import Model
from rt_estimator.core.readout import DEFAULT_HORIZONS, InputEncoding, accumulate, predict
from rt_estimator.core.reservoir import Reservoir, ReservoirSpec, input_weights
from rt_estimator.core.streaming import DEFAULT_TOLERANCE_MM
from rt_estimator.core.streaming import update_frame as _update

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
    """Per-frame cost of each variant's ``StreamingModel.update`` (µs), interleaved."""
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
            est = model.streaming(1, precision=prec)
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=2000, help="frames per method per round")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--data", choices=("twin", "walk"), default="twin")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help="variants to time per frame, comma-separated, or none")  # fmt: skip
    a = p.parse_args(argv)

    model, trained = train_model(a.data, a.seed)
    total = a.frames * a.rounds
    markers, heater = pouch_run(a.data, total + FPS, a.seed + 1)
    rot, origin = pouch_frame(markers[:FPS])
    markers, heater = np.ascontiguousarray(markers[FPS:]), heater[FPS:]

    # Ours, one estimator per precision, all on the same frames.
    ests = {}
    for prec in PRECISIONS:
        est = model.streaming(1, precision=prec)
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
        "auto_precision": model.streaming(1).precision,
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
