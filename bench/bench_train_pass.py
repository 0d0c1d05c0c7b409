"""The built-in search's first round: µs per frame per candidate, this tree against a reference.

    python bench/bench_train_pass.py [--reference main] [--duration 600] [--rounds 2]

Records a twin run (two pouches, ``--duration`` s, into a temporary directory) and
times one training pass of the first round of :func:`default_candidates` (a
leaky-PhysRes and an ESN, N = 1000, horizons 1/30/60/120) on it, in a fresh process
per tree: the working tree and ``--reference`` (a git ref, exported to a temporary
directory), interleaved ``--rounds`` times so both see the same load. Each worker
warms the kernels first, then runs :func:`train` as ``rt-estimator train`` does (the
ARX baseline fitted on the way, readout rank auto); the pass is what the search's
first round costs. Checks that both trees train the same readout (relative
difference of W_out), and extrapolates the pass to paper scale (399 experiments ×
19588 frames, read whole, 80 % of them run: training and validation). Writes
``bench/results/train_pass.json`` and ``train_pass.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import table, write

ROOT = Path(__file__).resolve().parent.parent
PAPER_FRAMES = 399 * 19588
"""Frames of the paper's data set: every one is read, training and validation ones run."""


def worker(recording: str, out: str, n_units: int) -> None:
    """In the tree on PYTHONPATH: warm the kernels, train the first round, report the pass."""
    import inspect

    from rt_estimator.core.readout import DEFAULT_HORIZONS, accumulate
    from rt_estimator.offline.evaluation import ArxFit
    from rt_estimator.offline.search import default_candidates
    from rt_estimator.offline.segments import encode_segment, read_segments
    from rt_estimator.offline.training import _new_fit, train

    cands = default_candidates(n_units=n_units)[:2]
    seg = next(iter(read_segments(recording)))
    for c in cands:  # loads every kernel from Numba's cache before the clock starts
        fit = _new_fit(c)
        u, z = encode_segment(seg, fit.encoding)
        accumulate(fit.reservoir, [(u[:400], z[:400])], progress=False)
    load = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    # As `rt-estimator train` runs it: the ARX baseline fitted on the way, rank auto.
    kw = {"truth": False} if "truth" in inspect.signature(train).parameters else {}
    arx = ArxFit(DEFAULT_HORIZONS, 100)
    result = train([recording], cands, progress=False, budget_s=1e-3, observe=arx.add,
                   rank="auto", **kw)  # fmt: skip
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    info = result.model.provenance
    np.save(out + ".npy", result.model.w_out)
    frames = sum(s["frames"] for s in result.segments)
    run = sum(s["frames"] for s in result.segments if s["role"] in ("train", "val"))
    per = {s["variant"]: s["seconds"] for s in info["search"]}
    Path(out + ".json").write_text(json.dumps({
        "pass_s": info["search_info"]["passes"][0]["seconds"], "train_s": wall, "cpu_s": cpu,
        "frames_read": frames, "frames_run": run, "rows": info["rows"],
        "fit_s": per, "load_before": load, "load_after": os.getloadavg()[0],
    }))  # fmt: skip


def export(ref: str, into: Path) -> Path:
    """The tree of git ``ref`` as files under ``into``."""
    data = subprocess.run(["git", "-C", str(ROOT), "archive", ref, "rt_estimator"],
                          check=True, capture_output=True).stdout  # fmt: skip
    with tarfile.open(fileobj=BytesIO(data)) as tar:
        tar.extractall(into, filter="data")
    return into


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--reference", default="main", help="git ref to compare against")
    p.add_argument("--duration", type=float, default=600.0, help="twin seconds per pouch")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--units", type=int, default=1000)
    p.add_argument("--recording", help="an existing recording instead of a fresh twin run")
    p.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        worker(*args.worker, args.units)
        return
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ref = export(args.reference, tmp / "ref")
        rec = args.recording
        if rec is None:
            rec = str(tmp / "twin.mcap")
            subprocess.run([sys.executable, "-c", "import sys; from rt_estimator.cli import main;"
                            " sys.exit(main(sys.argv[1:]))", "simulate", "--offline", "-o", rec,
                            "--pouch", "a", "--pouch", "b", "--duration", str(args.duration)],
                           check=True, capture_output=True,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})  # fmt: skip
        trees = {"reference": ref, "this tree": ROOT}
        runs: dict[str, list[dict]] = {name: [] for name in trees}
        weights: dict[str, np.ndarray] = {}
        for r in range(args.rounds):
            for name, tree in trees.items():
                out = str(tmp / f"{name.replace(' ', '_')}-{r}")
                subprocess.run([sys.executable, __file__, "--worker", rec, out,
                                "--units", str(args.units)], check=True,
                               env={**os.environ, "PYTHONPATH": str(tree)})  # fmt: skip
                runs[name].append(json.loads(Path(out + ".json").read_text()))
                weights[name] = np.load(out + ".npy", allow_pickle=False)
                print(name, runs[name][-1], flush=True)
    w_ref = weights["reference"]
    rel = float(np.max(np.abs(weights["this tree"] - w_ref)) / np.max(np.abs(w_ref)))
    summary, rows = {}, []
    for name, rs in runs.items():
        best = rs[0]  # every run reads and runs the same frames
        median = float(np.median([x["pass_s"] for x in rs]))
        us = median / best["frames_run"] / 2 * 1e6
        paper_s = median / best["frames_read"] * PAPER_FRAMES
        summary[name] = {"pass_s": [x["pass_s"] for x in rs], "median_pass_s": median,
                         "us_per_frame_per_candidate": us, "paper_first_round_s": paper_s,
                         "cpu_s": [x["cpu_s"] for x in rs],
                         "load": [[x["load_before"], x["load_after"]] for x in rs]}  # fmt: skip
        rows.append([name, best["frames_read"], best["frames_run"],
                     ", ".join(f"{x['pass_s']:.1f}" for x in rs), us, paper_s / 60,
                     ", ".join(f"{x['cpu_s'] / x['train_s']:.2f}" for x in rs),
                     ", ".join(f"{x['load_before']:.1f}" for x in rs)])  # fmt: skip
    ratios = [a["pass_s"] / b["pass_s"] for a, b in zip(*runs.values(), strict=True)]
    speedup = float(np.median(ratios))
    result = {"reference": args.reference, "units": args.units, "recording_s": args.duration,
              "runs": runs, "summary": summary, "speedup": speedup, "ratios": ratios,
              "w_out_max_rel_diff": rel}  # fmt: skip
    body = (
        table(
            [
                "tree",
                "frames read",
                "frames run",
                "pass s (each round)",
                "µs/frame/candidate",
                "paper first round, min",
                "CPU/wall",
                "load 1-min",
            ],
            rows,
        )
        + f"\n\nSpeed-up {speedup:.2f}×, the median of the rounds' ratios "
        f"({', '.join(f'{r:.2f}' for r in ratios)}); per frame and at paper scale: the "
        f"median pass. W_out of the two trees: max "
        f"relative difference {rel:.1e}. First round of the built-in search: "
        f"2 candidates (leaky-PhysRes and ESN, N = {args.units}, 4 horizons × 15 "
        f"outputs), the ARX baseline and the rank-auto readout included; paper scale: "
        f"{PAPER_FRAMES:,} frames read, the pass scaled by frames read. CPU/wall near 1 means "
        f"the process got one core's worth: the machine is shared (load before each run "
        f"in the last column).\n"
    )
    write("train_pass", "Training pass: the built-in search's first round", result, body,
          command=f"python bench/bench_train_pass.py --reference {args.reference} "
          f"--duration {args.duration:g} --rounds {args.rounds}")  # fmt: skip
    print(body)


if __name__ == "__main__":
    main()
