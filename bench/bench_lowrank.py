"""Reduced-rank readout (issue 14): how much accuracy each rank keeps, and what it costs.

    python bench/bench_lowrank.py [--data samples|small] [--ranks 2,4,8,12,16,24] [--no-eval]

The shipped model's recipe (PhysRes N = 1000, 300 mm per unit, heater / 10, the
default split, β per output on validation) is fitted on its training recordings
(``--data samples``: ``out/samples/train-*.mcap`` as ``make samples`` writes them, made
here if missing; ``--data small``: 4 twin pouches × 10 min for training and 2 held-out
pouches × 10 min, in ``out/lowrank-small/``). Then, from the training sums, the fitted
outputs' covariance C = Wᵀ Cov(x) W, in the units each weighting gives the outputs,
has top-r eigenvectors V_r, and W_r = W V_r V_rᵀ (the bias keeps the mean output):
rank r costs 1001·r + r·60 multiply-adds per pouch-frame instead of 1001·60.
Every rank is scored on validation (as ``train`` chooses) and with the causal protocol
(``offline.evaluation``) on the held-out pouches and on the training pouches' test
segments. The per-frame cost of each rank, batched, is measured beside the full
readout in the same run, and the rigorous reduced-precision bounds of the factors.
Writes ``bench/results/lowrank.json`` and ``lowrank.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import percentiles, table, time_calls, write

from rt_estimator.core.lowrank import (
    RANK_TOLERANCE,
    choose_rank,
    fit_rank,
    output_weights,
    reduce_rank,
)
from rt_estimator.core.model import Model
from rt_estimator.core.readout import N_COORDS, RidgeAccumulator, accumulate
from rt_estimator.core.reservoir import Reservoir, ReservoirSpec, input_weights
from rt_estimator.offline.evaluation import evaluate
from rt_estimator.offline.segments import encode_segment, read_segments
from rt_estimator.offline.training import DEFAULT_BETAS, Candidate, Split, choose_beta

ROOT = Path(__file__).resolve().parent.parent
RECIPE = Candidate(ReservoirSpec(n_units=1000), scale_mm=300.0, heater_scale=10.0)
"""The shipped model's choice (recordings/README.md; ``make samples`` searches it again)."""
HORIZONS = (1, 30, 60, 120)
WASHOUT = 100
CENTRE_Z = 3 * 2 + 2


def data(kind: str) -> tuple[list[Path], list[Path]]:
    """Training and held-out recordings; made (once) if missing."""
    if kind == "samples":
        sys.path.insert(0, str(ROOT / "recordings"))
        from make_samples import twin_recordings

        return twin_recordings(ROOT / "out" / "samples")
    from rt_estimator.offline.simulate import record_offline

    work = ROOT / "out" / "lowrank-small"
    work.mkdir(parents=True, exist_ok=True)
    plan = {"train-0": (["a0", "a1"], 101), "train-1": (["a2", "a3"], 101),
            "heldout-0": (["b0", "b1"], 202)}  # fmt: skip
    paths = {}
    for name, (pouches, seed) in plan.items():
        path = paths[name] = work / f"{name}.mcap"
        if not path.exists():
            record_offline(path, pouches, 600.0, seed=seed, t0_ns=1_700_000_000_000_000_000)
    return [paths["train-0"], paths["train-1"]], [paths["heldout-0"]]


def fit(sources: list[Path]) -> dict:
    """One pass, as ``train`` makes it: train/val accumulators, the test segments kept."""
    split = Split()
    enc = RECIPE.encoding()
    res = Reservoir(RECIPE.spec, input_weights(RECIPE.spec, enc.n_inputs))
    acc: dict[str, RidgeAccumulator | None] = {"train": None, "val": None}
    rests, rest_heights, tests = [], [], []
    for src in sources:
        for seg in read_segments(src):
            role = split.role(seg)
            if role == "test":
                tests.append(seg)
                continue
            if role == "train":
                rests.append(seg.calibration.rest_local)
                rest_heights.append(seg.calibration.rest_height_mm)
            u, z = encode_segment(seg, enc)
            acc[role] = accumulate(res, [(u, z)], HORIZONS, washout=WASHOUT, progress=False,
                                   into=acc[role])  # fmt: skip
    w_out, beta, score = choose_beta(acc["train"], acc["val"], DEFAULT_BETAS, len(HORIZONS))
    import msgspec

    enc = msgspec.structs.replace(enc, rest=tuple(map(float, np.mean(rests, axis=0).ravel())))
    model = Model(spec=RECIPE.spec, w_in=res.w_in, encoding=enc, horizons=HORIZONS,
                  w_out=w_out, washout=WASHOUT,
                  rest_height_mm=float(np.mean(rest_heights)))  # fmt: skip
    return {"model": model, "acc": acc, "tests": tests, "beta": beta, "val_score": score}


_ACC_FIELDS = ("n_rows", "gram", "cross", "_sum_f", "_sum_y", "_sum_yy", "_shift_f", "_shift_y")


def save_fit(path: Path, f: dict) -> None:
    """A development cache of the sums (``--no-eval`` runs only): arrays, no pickle."""
    arrays = {f"{r}.{k}": np.asarray(getattr(f["acc"][r], k)) for r in f["acc"]
              for k in _ACC_FIELDS}  # fmt: skip
    m = f["model"]
    np.savez(path, **arrays, w_out=m.w_out, rest=np.asarray(m.encoding.rest),
             rest_height=m.rest_height_mm, val_score=f["val_score"])  # fmt: skip


def load_fit(path: Path) -> dict:
    import msgspec

    z = np.load(path, allow_pickle=False)
    acc = {}
    for r in ("train", "val"):
        a = acc[r] = RidgeAccumulator(*z[f"{r}.cross"].shape)
        for k in _ACC_FIELDS:
            setattr(a, k, z[f"{r}.{k}"] if k != "n_rows" else int(z[f"{r}.{k}"]))
    enc = msgspec.structs.replace(RECIPE.encoding(), rest=tuple(map(float, z["rest"])))
    model = Model(spec=RECIPE.spec, w_in=input_weights(RECIPE.spec, enc.n_inputs), encoding=enc,
                  horizons=HORIZONS, w_out=z["w_out"], washout=WASHOUT,
                  rest_height_mm=float(z["rest_height"]))  # fmt: skip
    return {"model": model, "acc": acc, "tests": [], "val_score": z["val_score"]}


def val_scores(w_out: np.ndarray, val: RidgeAccumulator, mm: np.ndarray) -> dict:
    """On validation, per horizon: the centre height coordinate's NRMSE (as ``train``
    scores) and the mean RMSE of the 15 coordinates, mm."""
    mse = val.errors(w_out) / val.n_rows
    nrmse = np.sqrt(mse / np.maximum(val.target_var, 1e-300)).reshape(len(HORIZONS), N_COORDS)
    rmse = (np.sqrt(mse) * mm).reshape(len(HORIZONS), N_COORDS)
    return {"centre_z": nrmse[:, CENTRE_Z].tolist(), "rmse_mm": rmse.mean(axis=1).tolist()}


def quality(a: argparse.Namespace) -> dict:
    """Validation and causal-protocol scores of the full readout and of every rank."""
    ranks = [int(r) for r in a.ranks.split(",")]
    t0 = time.perf_counter()
    train, held_out = data(a.data)
    f = fit(train)
    save_fit(fit_cache(a.data), f)
    model, acc = f["model"], f["acc"]
    seconds = time.perf_counter() - t0
    print(f"fit: {seconds:.0f} s; rows {acc['train'].n_rows} / {acc['val'].n_rows}", flush=True)
    mean, cov = acc["train"].moments()
    mm = output_weights(model.encoding.scale, len(HORIZONS))
    weightings = {"mm": mm, "nrmse": 1 / np.sqrt(np.maximum(acc["train"].target_var, 1e-300))}
    val = [{"weighting": "–", "rank": 0, **val_scores(model.w_out, acc["val"], mm)}]
    models, spectra = {"full": model}, {}
    for wname, wts in weightings.items():
        for r in ranks:
            w_r = reduce_rank(model.w_out, mean, cov, r, wts)
            val.append({"weighting": wname, "rank": r, **val_scores(w_r, acc["val"], mm)})
            models[f"{wname} r={r}"] = model.replace(w_out=w_r, readout_rank=r)
        ww = model.w_out[:-1] * wts
        s = np.linalg.eigvalsh(ww.T @ cov @ ww)[::-1]
        spectra[wname] = (s[:32] / s[0]).tolist()
    chosen, _ = choose_rank(model.w_out, acc["train"], acc["val"], mm, range(1, 25))
    auto, w_auto = fit_rank(model.w_out, acc["train"], acc["val"], mm, "auto")
    val.append({"weighting": "auto", "rank": auto, **val_scores(w_auto, acc["val"], mm)})
    models[f"auto r={auto}"] = model.replace(w_out=w_auto, readout_rank=auto)
    print(f"choose_rank: {chosen}; --rank auto: {auto}", flush=True)
    evaluation = {}
    for name, segs in (("held-out pouches", lambda: (
            s for src in held_out for s in read_segments(src, cut="none"))),
            ("held-out pouches, cut at every heating as training cuts", lambda: (
            s for src in held_out for s in read_segments(src))),
            ("test segments", lambda: iter(f["tests"]))):  # fmt: skip
        t1 = time.perf_counter()
        report = evaluate(models, segs(), progress=False)
        print(f"{name}: {time.perf_counter() - t1:.0f} s", flush=True)
        evaluation[name] = {"frames": report.frames, "segments": report.segments,
                            "pouches": report.pouches, "scores": scores(report)}  # fmt: skip
    return {
        "data": {"kind": a.data, "train": [rel(p) for p in train],
                 "held_out": [rel(p) for p in held_out],
                 "rows": {r: acc[r].n_rows for r in acc}, "fit_seconds": round(seconds, 1)},
        "recipe": RECIPE.describe(),
        "validation": val,
        "spectra": spectra,
        "chosen_rank": chosen,
        "auto_rank": auto,
        "rank_tolerance": RANK_TOLERANCE,
        "evaluation": evaluation,
    }  # fmt: skip


def scores(report) -> dict:
    """Per predictor and reference: centre-height NRMSE and mean marker RMSE, per horizon."""
    out: dict = {}
    for h in report.horizons:
        for ref, by_name in h.scores.items():
            for name, s in by_name.items():
                d = out.setdefault(name, {}).setdefault(ref, {"nrmse_height": [], "rmse_mm": []})
                d["nrmse_height"].append(s.nrmse_height)
                d["rmse_mm"].append(float(np.mean(s.rmse_coords_mm)))
    return out


def fit_cache(kind: str) -> Path:
    return ROOT / "out" / f"lowrank-{kind}-fit.npz"


def rel(p: Path) -> str:
    p = Path(p).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", choices=("samples", "small"), default="samples")
    ap.add_argument("--ranks", default="2,4,8,12,16,24")
    ap.add_argument("--rounds", type=int, default=10, help="speed: interleaved rounds")
    ap.add_argument("--pouch-frames", type=int, default=2000, help="speed: per model per round")
    ap.add_argument(
        "--part",
        choices=("all", "quality", "speed"),
        default="all",
        help="run one part; the other's numbers are kept from the last run",
    )
    a = ap.parse_args()
    path = ROOT / "bench" / "results" / "lowrank.json"
    result = json.loads(path.read_text()) if a.part != "all" and path.exists() else {}
    result.pop("machine", None)
    if a.part in ("all", "quality"):
        result["quality"] = quality(a)
    if a.part in ("all", "speed"):
        result["speed"] = speed(a)
    write(
        "lowrank",
        "Reduced-rank readout",
        result,
        markdown(result),
        "python bench/bench_lowrank.py" + (f" --data {a.data}" if a.data != "samples" else ""),
    )
    return 0


def markdown(result: dict) -> str:
    out = []
    q = result.get("quality")
    if q:
        out.append(quality_md(q))
    sp = result.get("speed")
    if sp:
        out.append(speed_md(sp))
    return "\n\n".join(out)


def quality_md(q: dict) -> str:
    d = q["data"]
    hz = [str(h) for h in HORIZONS]
    lines = [
        "## Accuracy by rank",
        "",
        f"The shipped model's recipe ({q['recipe']['variant']} N = {q['recipe']['n_units']}, "
        f"{q['recipe']['scale_mm']:g} mm per unit, heater / {q['recipe']['heater_scale']:g}, β per "
        f"output on validation) fitted on {', '.join(d['train'])} ({d['rows']['train']} training, "
        f"{d['rows']['val']} validation rows, {d['fit_seconds']:.0f} s). Rank r: the fitted "
        "outputs projected onto their top r principal directions in the weighting's units "
        "(mm: every coordinate by its millimetres; nrmse: each output by its training "
        "standard deviation).",
        "",
        "### Validation (what `train` chooses on)",
        "",
        "Centre-height coordinate NRMSE per horizon (frames) and its worst change from the full "
        "readout; mean RMSE over the 15 coordinates, mm, and its worst change.",
        "",
    ]
    full = q["validation"][0]
    rows = []
    for v in q["validation"]:
        cz = np.array(v["centre_z"])
        rm = np.array(v["rmse_mm"])
        rows.append(
            [
                v["weighting"],
                "full" if not v["rank"] else v["rank"],
                *np.round(cz, 4),
                pct(cz, full["centre_z"]),
                *np.round(rm, 4),
                pct(rm, full["rmse_mm"]),
            ]
        )
    lines.append(table(["weighting", "rank", *hz, "worst Δ", *[f"{h} mm" for h in hz],
                        "worst Δ"], rows))  # fmt: skip
    s = q["spectra"]
    lines += ["", "Eigenvalues of the fitted outputs' covariance, relative to the largest: "
              + "; ".join(f"{w}: " + ", ".join(f"{x:.2g}" for x in s[w][:10]) for w in s),
              "", f"`lowrank.choose_rank` (the smallest rank within {q['rank_tolerance']:.1%} of "
              f"the full readout on validation, centre height and mean coordinate, every "
              f"horizon): **r = {q['chosen_rank']}**; `train --rank auto` raises it to the "
              f"largest rank served at the same cost (modes padded to a register tile): "
              f"**r = {q.get('auto_rank')}**. Every reduced model below is served and scored "
              "through its factors (`Model.predict`, as the daemon's kernel)."]  # fmt: skip
    for name, e in q["evaluation"].items():
        sc = e["scores"]
        lines += ["", f"### Causal protocol: {name}", "",
                  f"{e['frames']} frames, {e['segments']} segments, pouches "
                  f"{', '.join(e['pouches'])}. Centre-height NRMSE per horizon against the "
                  "measurement and against the twin's truth, with the worst change from the "
                  "full readout; mean marker RMSE (mm) against the truth.", ""]  # fmt: skip
        rows = []
        for name_m, by_ref in sc.items():
            if name_m == "noise floor":
                continue
            cells = [name_m]
            for ref in ("measured", "truth"):
                v = np.array(by_ref[ref]["nrmse_height"])
                cells += [*np.round(v, 4), pct(v, sc["full"][ref]["nrmse_height"])]
            cells += list(np.round(by_ref["truth"]["rmse_mm"], 4))
            rows.append(cells)
        lines.append(table(["model", *hz, "worst Δ", *[f"{h} truth" for h in hz], "worst Δ",
                            *[f"{h} mm" for h in hz]], rows))  # fmt: skip
    return "\n".join(lines)


def pct(v, ref) -> str:
    return f"{100 * np.max(np.asarray(v) / np.asarray(ref) - 1):+.2f} %"


SPEED_SIZES = (1, 200)
SPEED_PRECISIONS = ("float64", "auto")


def speed(a: argparse.Namespace) -> dict:
    """µs per pouch-frame of ``update_many`` for the full readout and ``train --rank auto``'s
    rank of the same fit, P = 1 and 200, interleaved round by round, one thread."""
    from bench_step import batch_scene, cpu_details, peak_gflops

    from rt_estimator.core.streaming import StreamingModel, _readout

    cache = fit_cache(a.data)
    if not cache.exists():
        raise SystemExit(f"{rel(cache)} missing: run --part quality (or all) first")
    f = load_fit(cache)
    full, acc = f["model"], f["acc"]
    mm = output_weights(full.encoding.scale, len(HORIZONS))
    rank, w_r = fit_rank(full.w_out, acc["train"], acc["val"], mm, "auto")
    models = {"full": full, f"rank {rank} (auto)": full.replace(w_out=w_r, readout_rank=rank)}
    cals, frames = batch_scene(full, max(SPEED_SIZES), 4000, seed=11)
    peaks, rows = [peak_gflops(matmul=False)], []
    for p in SPEED_SIZES:
        calls = max(5, a.pouch_frames // p)
        slots = np.arange(p, dtype=np.int64)
        markers, heater = frames(range(a.rounds * calls), p)
        ests = {}
        for (name, m), prec in ((mp, q) for mp in models.items() for q in SPEED_PRECISIONS):
            est = ests[name, prec] = StreamingModel(m, p, prec, threads=1)
            est.warm()
            for s, cal in enumerate(cals[:p]):
                est.reset(s, cal.rot, cal.origin, cal.rest_height_mm, cal.rest_local)
        samples = {k: [] for k in ests}
        alone = {k: [] for k in ests}
        for r in range(a.rounds):
            for k, est in ests.items():

                def step(i, e=est, b=r * calls, s=slots, m=markers, h=heater):
                    e.update_many(s, m[b + i], h[b + i])

                samples[k].append(time_calls(step, calls))
            for k, est in ests.items():  # the readout alone, on the last batch's features
                x, h, y = est._serial[-4:-1]

                def read(i, e=est, x=x, h=h, y=y, p=p):
                    _readout(x, e._w_out, e._right, h, y, p)

                alone[k].append(time_calls(read, calls))
        peaks.append(peak_gflops(matmul=False))
        for (name, prec), est in ests.items():
            v = samples[name, prec]
            call = percentiles(np.concatenate(v))
            rows.append({"model": name, "precision": prec, "served": est.precision, "P": p,
                         "us_per_pouch_frame": call["median_us"] / p,
                         "best_round_us": min(float(np.median(r)) for r in v) / 1e3 / p,
                         "p99_call_us": call["p99_us"],
                         "readout_alone_us": float(np.median(np.concatenate(alone[name, prec])))
                         / 1e3 / p,
                         "weight_kib_per_batch": est.weight_bytes / 1024,
                         "flop": flop(est), "bounds_mm": est.bounds_mm})  # fmt: skip
    peak = {k: max(q[k] for q in peaks) for k in peaks[0]}
    for r in rows:
        arith = "float32" if r["served"] == "float32" else "float64"
        r["floor_us"] = ((r["flop"]["total"] - r["flop"]["readout"]) / peak["fma_tile_float64"]
                         + r["flop"]["readout"] / peak[f"fma_tile_{arith}"]) / 1e3  # fmt: skip
    full_floor = next(r["floor_us"] for r in rows if r["model"] == "full"
                      and r["precision"] == "float64")  # fmt: skip
    return {"rank": rank, "rounds": a.rounds, "pouch_frames_per_round": a.pouch_frames,
            "peak_gflops": peak, "cpu": cpu_details(), "full_float64_floor_us": full_floor,
            "rows": rows}  # fmt: skip


def flop(est) -> dict:
    """FLOP per pouch-frame (an FMA counts 2): the reservoir's step as ``bench_step`` counts
    it, and the readout as served, padded columns included (they are computed)."""
    from bench_step import flop_per_pouch_frame

    parts = flop_per_pouch_frame(est.model)
    n_f, cols = est._w_out.shape
    parts["readout"] = 2 * n_f * cols + 2 * est._right.shape[0] * est._right.shape[1]
    return {**parts, "total": sum(parts.values())}


def _speed_order(r: dict) -> tuple:
    return r["P"], r["precision"], r["model"]


def speed_md(sp: dict) -> str:
    peak = sp["peak_gflops"]
    head = ["model", "precision (served)", "P", "µs / pouch-frame", "best round",
            "vs full, same precision", "readout alone µs", "call p99 µs", "kFLOP / pouch-frame",
            "floor at peak µs",
            "above the floor µs", "KiB weights / batch", "bound mm"]  # fmt: skip
    ref = {(r["precision"], r["P"]): r["us_per_pouch_frame"] for r in sp["rows"]
           if r["model"] == "full"}  # fmt: skip
    rows = [[r["model"], f"{r['precision']} ({r['served']})", r["P"], r["us_per_pouch_frame"],
             r["best_round_us"], f"{r['us_per_pouch_frame'] / ref[r['precision'], r['P']]:.2f}×",
             r["readout_alone_us"], r["p99_call_us"], r["flop"]["total"] / 1e3, r["floor_us"],
             r["us_per_pouch_frame"] - sp["full_float64_floor_us"],
             r["weight_kib_per_batch"], f"{r['bounds_mm'][r['served']]:.3g}"]
            for r in sorted(sp["rows"], key=_speed_order)]  # fmt: skip
    return f"""## Batched compute: full readout vs rank {sp["rank"]} (`--rank auto`), same fit

`StreamingModel.update_many`, one thread, P pouches per call, the two models interleaved
round by round ({sp["rounds"]} rounds of about {sp["pouch_frames_per_round"]} pouch-frames
each; the machine is shared, so the best round's median is closest to the code alone).
"auto" is the precision the daemon serves (the fastest within its rigorous bound).
Floor at peak: the FLOP count at this run's measured peak of one core (the FMA tile in L1:
float64 {peak["fma_tile_float64"]:.1f}, float32 {peak["fma_tile_float32"]:.1f} GFLOP/s);
"above the floor" is the median minus the full float64 readout's floor
({sp["full_float64_floor_us"]:.2f} µs), the reference issue 14's target is stated against.
"Readout alone": the readout kernel by itself on the batch's features (µs per pouch-frame,
median): what is left of the median without it is the reservoir step, encode, decode and
the call.

{table(head, rows)}
"""


if __name__ == "__main__":
    raise SystemExit(main())
