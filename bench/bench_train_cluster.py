"""Training on a Dask cluster: one process against a LocalCluster, and the profile at 8 workers.

    python bench/bench_train_cluster.py [--fraction 1] [--workers 2] [--profile-workers 8]

The paper-scale default search: on a paper-shaped data set (``--fraction`` of the paper's
399 experiments × 19588 frames, made by ``rt-estimator dataset``'s generator into
``--work`` once), the built-in search's first round (a leaky-PhysRes and an ESN, N =
1000, horizons 1/30/60/120: what it runs at paper scale within its budget), with the
ARX baseline and the rank-auto readout, as ``rt-estimator train`` runs it. Each mode in
a fresh process: one process (the default), a LocalCluster of ``--workers`` worker
processes, and one of ``--profile-workers``; the cluster's start (its processes, their
kernels warmed) is timed apart from the training. Checks that every mode writes the
same model (id and W_out), and reports per shard task and per merge task where the time
went (Dask's task stream). Writes ``bench/results/train_cluster.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import table, write

PAPER = (399, 19588)


def worker(data: str, out: str, workers: int, units: int, shard_s: float) -> None:
    """One mode, in this fresh process: train, save W_out and what the run cost."""
    from rt_estimator.core.readout import DEFAULT_HORIZONS, accumulate
    from rt_estimator.offline.evaluation import ArxFit
    from rt_estimator.offline.search import default_candidates
    from rt_estimator.offline.segments import encode_segment, read_segments
    from rt_estimator.offline.shards import runner
    from rt_estimator.offline.training import train

    cands = default_candidates(n_units=units)[:2]
    seg = next(iter(read_segments(data)))
    for c in cands:  # this process's kernels from Numba's cache before the clock starts
        r = runner(c)
        u, z = encode_segment(seg, r.encoding)
        accumulate(r.reservoir, [(u[:400], z[:400])], progress=False)

    def run(cluster):
        load = os.getloadavg()[0]
        busy0 = _busy_core_s()
        t0, c0 = time.perf_counter(), time.process_time()
        arx = ArxFit(DEFAULT_HORIZONS, 100)
        result = train([data], cands, progress=False, arx=arx, rank="auto", truth=False,
                       cluster=cluster, shard_s=shard_s)  # fmt: skip
        took, cpu = time.perf_counter() - t0, time.process_time() - c0
        return result, {"train_s": took, "client_cpu_s": cpu, "load_before": load,
                        "load_after": os.getloadavg()[0],
                        "machine_busy_core_s": _busy_core_s() - busy0}  # fmt: skip

    started = time.perf_counter()
    if workers == 0:
        result, info = run(None)
        info["start_s"], profile = 0.0, None
    else:
        from rt_estimator.offline.distributed import Cluster

        with Cluster(workers=workers) as cluster:
            start_s = time.perf_counter() - started
            result, info = run(cluster)
            info["start_s"], profile = start_s, cluster.profiles[0]
    m = result.model
    np.save(out + ".npy", m.w_out)
    frames = sum(s["frames"] for s in result.segments)
    run_frames = sum(s["frames"] for s in result.segments if s["role"] in ("train", "val"))
    Path(out + ".json").write_text(json.dumps({
        **info, "model_id": m.model_id, "frames_read": frames, "frames_run": run_frames,
        "pass_s": m.provenance["search_info"]["passes"][0]["seconds"], "profile": profile,
    }))  # fmt: skip


def _busy_core_s() -> float:
    """Core-seconds the whole machine has spent busy (every process's, not only ours):
    what the other users of a shared machine took is this less the run's own CPU."""
    with open("/proc/stat") as f:
        ticks = [int(x) for x in f.readline().split()[1:]]
    idle = ticks[3] + ticks[4]
    return (sum(ticks[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def summarise(profile: dict) -> dict:
    """Shard and merge tasks: how many, their seconds, and how much of the wall the merges
    that nothing ran beside (the tree's last levels) took."""
    stream = profile["stream"]
    shards = [r for r in stream if r["key"] == "shard"]
    merges = [r for r in stream if r["key"] == "merge"]
    t0 = min(r["start"] for r in stream)
    last_shard = max(r["start"] + r["seconds"] for r in shards)
    end = max(r["start"] + r["seconds"] for r in stream)
    after = [r for r in merges if r["start"] + r["seconds"] > last_shard]
    s = np.array([r["seconds"] for r in shards])
    cpu = sum(t["cpu_s"] for t in profile["tasks"])
    ms = np.array([r["seconds"] for r in merges]) if merges else np.zeros(1)
    return {
        "workers": profile["workers"], "shard_tasks": len(shards),
        "shard_s": {"median": float(np.median(s)), "min": float(s.min()), "max": float(s.max()),
                    "sum": float(s.sum()), "cpu_sum": float(cpu)},
        "merge_tasks": len(merges),
        "merge_s": {"median": float(np.median(ms)), "max": float(ms.max()),
                    "sum": float(ms.sum()),
                    "transfer_sum": float(sum(r["transfer_s"] for r in merges))},
        "span_s": end - t0, "shards_span_s": last_shard - t0,
        "tail_after_last_shard_s": end - last_shard, "merges_after_last_shard": len(after),
        "per_worker_busy_s": _busy(stream),
    }  # fmt: skip


def _busy(stream: list[dict]) -> dict[str, float]:
    out: dict[str, float] = {}
    for r in stream:
        out[r["worker"]] = out.get(r["worker"], 0.0) + r["seconds"]
    return {k: round(v, 2) for k, v in sorted(out.items())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--fraction", type=float, default=1.0, help="of the paper's 399 experiments")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--profile-workers", type=int, default=8, help="0: no profile run")
    p.add_argument("--units", type=int, default=1000)
    p.add_argument("--rounds", type=int, default=1, help="one process and the cluster in turn")
    p.add_argument("--shard-minutes", type=float, default=30.0, help="as train's (its default)")
    p.add_argument("--work", type=Path, default=Path("out/cluster"), help="data set kept here")
    p.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        data, out, workers = args.worker
        worker(data, out, int(workers), args.units, args.shard_minutes * 60)
        return
    from rt_estimator.plant.dataset import make_dataset

    n = max(4, round(PAPER[0] * args.fraction))
    args.work.mkdir(parents=True, exist_ok=True)
    data = args.work / f"paper-{n}.npy"
    if not data.exists():
        print(f"making {data} ({n} × {PAPER[1]} frames)", flush=True)
        make_dataset(data, experiments=n, frames=PAPER[1], seed=3, pouches=min(8, n))
    modes = [0, args.workers] * args.rounds + (
        [args.profile_workers] if args.profile_workers else []
    )
    runs: list[tuple[int, dict]] = []
    weights = {}
    for k, w in enumerate(modes):
        out = str(args.work / f"run-{k}-{w}")
        subprocess.run([sys.executable, __file__, "--worker", str(data), out, str(w),
                        "--units", str(args.units), "--shard-minutes", str(args.shard_minutes)],
                       check=True)  # fmt: skip
        r = json.loads(Path(out + ".json").read_text())
        runs.append((w, r))
        weights[k] = np.load(out + ".npy", allow_pickle=False)
        print(f"workers={w}: train {r['train_s']:.1f} s (start {r['start_s']:.1f} s), model "
              f"{r['model_id']}, load {r['load_before']:.1f}", flush=True)  # fmt: skip
    ids = {r["model_id"] for _, r in runs}
    w0 = weights[0]
    rel = max(float(np.max(np.abs(w - w0)) / np.max(np.abs(w0))) for w in weights.values())
    one = [r["train_s"] for w, r in runs if w == 0]
    two = [r["train_s"] for w, r in runs if w == args.workers]
    speedup = float(np.median([a / b for a, b in zip(one, two, strict=True)]))
    rows = []
    for w, r in runs:
        worker_cpu = sum(t["cpu_s"] for t in r["profile"]["tasks"]) if r["profile"] else 0.0
        ours = r["client_cpu_s"] + worker_cpu
        others = max(r["machine_busy_core_s"] - ours, 0.0) / r["train_s"]
        r["others_cores"] = others
        rows.append([w or "one process", f"{r['start_s']:.1f}", f"{r['train_s']:.1f}",
                     f"{ours:.1f}", f"{ours / r['train_s']:.2f}", f"{others:.2f}",
                     f"{r['frames_run'] * 2 / r['train_s'] / 1e3:.1f}", r["model_id"],
                     f"{r['load_before']:.1f} → {r['load_after']:.1f}"])  # fmt: skip
    profiles = {str(w): summarise(r["profile"]) for w, r in runs if r["profile"]}
    result = {"data": {"experiments": n, "frames": n * PAPER[1], "fraction": n / PAPER[0]},
              "units": args.units, "runs": [{"workers": w, **r} for w, r in runs],
              "speedup": speedup, "same_model": len(ids) == 1, "model_ids": sorted(ids),
              "w_out_max_rel_diff": rel, "profiles": profiles}  # fmt: skip
    prof_rows = []
    for w, s in profiles.items():
        prof_rows.append([w, s["shard_tasks"], f"{s['shard_s']['median']:.2f}",
                          f"{s['shard_s']['max']:.2f}", f"{s['shard_s']['sum']:.1f}",
                          f"{s['shard_s']['cpu_sum']:.1f}",
                          s["merge_tasks"], f"{s['merge_s']['median'] * 1e3:.0f}",
                          f"{s['merge_s']['max'] * 1e3:.0f}", f"{s['merge_s']['sum']:.2f}",
                          f"{s['shards_span_s']:.1f}", f"{s['tail_after_last_shard_s']:.2f}",
                          s["merges_after_last_shard"]])  # fmt: skip
    body = (
        table(
            [
                "workers",
                "cluster start s",
                "train s",
                "CPU s (client + shard tasks)",
                "cores used",
                "cores others used",
                "k candidate-frames/s",
                "model",
                "load 1-min",
            ],
            rows,
        )
        + f"\n\nSpeed-up of {args.workers} workers over one process: {speedup:.2f}× (median of "
        f"the rounds' ratios). Every run wrote the same model: {len(ids) == 1} "
        f"({', '.join(sorted(ids))}; W_out max relative difference {rel:.1e}). Data: "
        f"{n} experiments × {PAPER[1]} frames ({n / PAPER[0]:.3f} of the paper's set), the "
        f"built-in search's first round (leaky-PhysRes and ESN, N = {args.units}), the ARX "
        f"baseline and the rank-auto readout included; shards of {args.shard_minutes:g} min; "
        f"train s excludes the cluster's start. Cores used: the run's CPU (the client's and "
        f"its shard tasks') over train s; cores others used: the machine's busy core-seconds "
        f"less that, over train s (other users of a shared machine, and Dask's own scheduler "
        f"and worker loops).\n\n"
        + table(
            [
                "workers",
                "shard tasks",
                "median s",
                "max s",
                "sum s",
                "CPU sum s",
                "merges",
                "merge median ms",
                "merge max ms",
                "merges sum s",
                "shards span s",
                "tail after last shard s",
                "merges in tail",
            ],
            prof_rows,
        )
        + "\n\nEach row is the last run of that many workers. The tail is what ran after "
        "the last shard task finished: the merges left on the tree's path to the root, and "
        "the root's return to the client.\n"
    )
    write("train_cluster", "Training on a Dask cluster", result, body,
          command=f"python bench/bench_train_cluster.py --fraction {args.fraction:g} "
          f"--workers {args.workers} --profile-workers {args.profile_workers} "
          f"--rounds {args.rounds} --units {args.units} "
          f"--shard-minutes {args.shard_minutes:g}")  # fmt: skip
    print(body)


if __name__ == "__main__":
    main()
