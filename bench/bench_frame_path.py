"""The per-pouch frame path in-process: this tree against a reference tree (main), the same
estimates bit for bit, and what each costs per frame.

    python bench/bench_frame_path.py [--ref main] [--counts 1,25,50] [--periods 240]

1. **The same estimates.** The faulty stream of ``tests/streams.py`` (4 pouches, 900
   ticks: occlusions short and too long, label swaps, gaps short and long, a source
   restart, a moved pouch, duplicates, out-of-order, backwards, future and stale frames,
   malformed ones, wrong keys, an occluded first frame, a degenerate frame, heater
   commands) goes through the reference's ``Estimator.process`` frame by frame, and
   through this tree's: frame by frame, in drained batches of 1–8 (``process_frames``,
   as the daemon drains its queue), and as rig frames (``process_rig``, ``rig_estimate``
   with markers, ``estimates``); and pouches whose height sign the first inflation
   decides (``flipping_stream``: mirrored pouches flipped and restarted). Every
   Estimate's and RigEstimate's JSON must be the reference's byte for byte, every
   rejection the same reason, the intake's counts the same. The reference is
   ``git archive <ref>`` imported as a second package.
2. **The cost.** ``Estimator.process`` + ``encode`` per frame (each frame its own batch,
   the per-pouch layout at 120 Hz), over N pouches of the capacity benchmark's twin
   frames, the two trees interleaved period by period in one process; and frames
   drained in pairs. CPU time of this thread (``thread_time``), so other processes' time
   slices do not count; the caches are shared with them, as they are live. Then this
   tree's time by phase (judge = decode + key + intake, step, estimates, encode).

Writes ``bench/results/frame_path.json`` and ``.md``; exits 1 if an estimate differs.
"""

from __future__ import annotations

import argparse
import importlib
import io
import subprocess
import sys
import tarfile
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))

from common import bench_model, table, write  # noqa: E402

REF_PACKAGE = "rt_ref"


def reference(ref: str):
    """The package as of git ``ref``, imported as :data:`REF_PACKAGE` (kept in the temp
    directory by commit, so its Numba cache survives the next run)."""
    sha = subprocess.check_output(["git", "-C", str(ROOT), "rev-parse", ref], text=True).strip()
    home = Path(tempfile.gettempdir()) / f"rt-estimator-ref-{sha[:12]}"
    if not (home / REF_PACKAGE).exists():
        tar = subprocess.check_output(["git", "-C", str(ROOT), "archive", sha, "rt_estimator"])
        with tarfile.open(fileobj=io.BytesIO(tar)) as t:
            t.extractall(home / "tmp", filter="data")
        (home / "tmp" / "rt_estimator").rename(home / REF_PACKAGE)
    sys.path.insert(0, str(home))
    return importlib.import_module(REF_PACKAGE), sha


class Tree:
    """One package's estimator parts, by module (this tree's or the reference's)."""

    def __init__(self, name: str) -> None:
        mod = lambda m: importlib.import_module(f"{name}.{m}")  # noqa: E731
        self.name = name
        self.Estimator = mod("estimation.estimator").Estimator
        self.Rejected = mod("estimation.intake").Rejected
        self.load_model = mod("core.model").load_model
        self.encode = mod("bus.messages").encode

    def estimator(self, model: Path):
        return self.Estimator(self.load_model(model))


# ---- 1. the same estimates ----------------------------------------------------------------


def _heater(est, payload: bytes) -> None:
    from rt_estimator.bus.messages import HeaterCommand, decode

    cmd = decode(HeaterCommand, payload)
    est.heater.add(cmd.pouch, cmd.t_ns, cmd.level)


def one_by_one(tree: Tree, model: Path, items) -> tuple[list[bytes], list[str], Counter]:
    """Each frame through ``process``: the estimates' JSON, the rejections' reasons, counts."""
    est, out, refused = tree.estimator(model), [], []
    for key, payload, now in items:
        if key.endswith("/heater"):
            _heater(est, payload)
            continue
        r = est.process(key, payload, now)
        if isinstance(r, tree.Rejected):
            refused.append(r.reason)
        else:
            out.append(tree.encode(r))
    return out, refused, est.intake.counts


def drained(tree: Tree, model: Path, items, seed: int = 0
            ) -> tuple[list[bytes], list[str], Counter]:  # fmt: skip
    """Frames in drained batches of 1–8 (``process_frames``, one receiver clock per batch)."""
    est, out, refused = tree.estimator(model), [], []
    rng = np.random.default_rng(seed)
    pending: list = []

    def flush() -> None:
        frames = []
        for key, payload, _ in pending:
            f = est.intake.decode_frame(key, payload)
            if isinstance(f, tree.Rejected):
                refused.append(f.reason)
            else:
                frames.append(f)
        if frames:
            for st in est.process_frames(frames, pending[-1][2]):
                refused.extend(r.reason for r in st.batch.rejected)
                out.extend(tree.encode(e) for e in est.estimates(st))
        pending.clear()

    size = 1
    for item in items:
        if item[0].endswith("/heater"):
            flush()
            _heater(est, item[1])
            continue
        pending.append(item)
        if len(pending) >= size:
            flush()
            size = int(rng.integers(1, 9))
    flush()
    return out, refused, est.intake.counts


def rigs(tree: Tree, model: Path, items) -> tuple[list[bytes], list[str], Counter]:
    """Rig frames: each tick's RigEstimate (markers included) and per-pouch Estimates."""
    est, out, refused = tree.estimator(model), [], []
    for key, payload, now in items:
        if key.endswith("/heater"):
            _heater(est, payload)
            continue
        st = est.process_rig(key, payload, now)
        if isinstance(st, tree.Rejected):
            refused.append(st.reason)
            continue
        refused.extend(r.reason for r in st.batch.rejected)
        out.append(tree.encode(est.rig_estimate("r", st, markers=True)))
        out.extend(tree.encode(e) for e in est.estimates(st))
    return out, refused, est.intake.counts


def compare(name: str, got, want, ordered: bool = True) -> dict:
    """Estimates byte for byte; rejections in order (or as counts); the intake's counts."""
    (g_out, g_ref, g_n), (w_out, w_ref, w_n) = got, want
    first = next((i for i, (a, b) in enumerate(zip(g_out, w_out, strict=False)) if a != b), None)
    same_refused = g_ref == w_ref if ordered else Counter(g_ref) == Counter(w_ref)
    ok = g_out == w_out and same_refused and g_n == w_n
    return {"path": name, "estimates": len(g_out), "reference_estimates": len(w_out),
            "rejections": len(g_ref), "first_difference": first, "same_rejections": same_refused,
            "same_counts": g_n == w_n, "identical": ok}  # fmt: skip


def same_estimates(ours: Tree, ref: Tree, model: Path) -> tuple[list[dict], dict]:
    from tests.streams import faulty_stream, flipping_stream

    items, rig_items, flips = faulty_stream(), faulty_stream(rig=True), flipping_stream()
    want, want_flips = one_by_one(ref, model, items), one_by_one(ref, model, flips)
    rows = [
        compare("process, frame by frame", one_by_one(ours, model, items), want),
        compare("process_frames, drained 1–8", drained(ours, model, items), want, ordered=False),
        compare("process_rig + rig_estimate + estimates", rigs(ours, model, rig_items),
                rigs(ref, model, rig_items)),
        compare("signs decided: process, frame by frame", one_by_one(ours, model, flips),
                want_flips),
        compare("signs decided: process_frames, drained 1–8", drained(ours, model, flips),
                want_flips, ordered=False),
    ]  # fmt: skip
    reasons = Counter(want[1])
    stream = {"items": len(items), "rig_items": len(rig_items), "estimates": len(want[0]),
              "rejected": dict(reasons.most_common()),
              "repaired": {k: want[2][k] for k in ("filled", "relabelled", "gap", "restart",
                                                    "clock_jump") if want[2][k]},
              "flip_items": len(flips), "flip_estimates": len(want_flips[0]),
              "reoriented": want_flips[2]["reoriented"]}  # fmt: skip
    return rows, stream


# ---- 2. the cost ---------------------------------------------------------------------------


def periods(count: int, n: int) -> list[list[tuple[str, bytes]]]:
    """``n`` periods of ``count`` pouches' frames, as the capacity benchmark sends them."""
    from bench_capacity import PREFIX, RUNS, _first_whole, twin_frames

    runs = twin_frames()
    starts = [_first_whole(runs[i % RUNS], 0) for i in range(count)]
    return [[(f"lpm/{PREFIX}{i}/markers", b'{"pouch":"%s%d","seq":%d,"t_ns":%d,"markers":%s}'
              % (PREFIX.encode(), i, k, 10**18 + k * 8_333_333, runs[i % RUNS][starts[i] + k]))
             for i in range(count)] for k in range(n)]  # fmt: skip


def _ones(tree: Tree, est):
    encode, process = tree.encode, est.process

    def run(period) -> None:
        for key, payload in period:
            encode(process(key, payload))

    return run


def _pairs(tree: Tree, est):
    encode, decode_frame = tree.encode, est.intake.decode_frame

    def run(period) -> None:
        for j in range(0, len(period), 2):
            out = est.process_frames([decode_frame(k, p) for k, p in period[j : j + 2]])
            for st in out if isinstance(out, list) else [out]:
                for e in est.estimates(st):
                    encode(e)

    return run


def cost(ours: Tree, ref: Tree, model: Path, count: int, n: int, warm: int = 360) -> dict:
    """Per-frame CPU µs of both trees, interleaved period by period (order alternating)."""
    import gc

    data = periods(count, warm + 2 * n)
    ests = {t.name: t.estimator(model) for t in (ours, ref)}
    for t in (ours, ref):
        ests[t.name].warm()
        for p in data[:warm]:
            _ones(t, ests[t.name])(p)
    gc.freeze()  # as the daemon does after its warm-up
    clock = time.thread_time_ns
    out = {}
    for mode, make, part in (("one", _ones, data[warm : warm + n]),
                             ("pairs", _pairs, data[warm + n :])):  # fmt: skip
        if mode == "pairs" and count < 2:
            continue
        runs = {t.name: make(t, ests[t.name]) for t in (ours, ref)}
        times: dict[str, list[float]] = {t.name: [] for t in (ours, ref)}
        for k, period in enumerate(part):
            order = (ours, ref) if k % 2 else (ref, ours)
            for t in order:
                t0 = clock()
                runs[t.name](period)
                times[t.name].append((clock() - t0) / count / 1e3)
        a, b = np.median(times[ours.name]), np.median(times[ref.name])
        out[mode] = {"ours_us": float(a), "reference_us": float(b), "ratio": float(b / a)}
    return {"count": count, **out}


def phases(ours: Tree, model: Path, count: int, n: int, warm: int = 360) -> dict:
    """This tree's time per frame by phase (wall clock, median over periods)."""
    data = periods(count, warm + n)
    est = ours.estimator(model)
    est.warm()
    for p in data[:warm]:
        _ones(ours, est)(p)
    clock, judge, encode = time.perf_counter_ns, est.intake.judge_one, ours.encode
    rows = []
    for period in data[warm:]:
        acc = np.zeros(4)
        for key, payload in period:
            t0 = clock()
            b = judge(key, payload)
            t1 = clock()
            st = est.step(b)
            t2 = clock()
            e = est.estimates(st)[0]
            t3 = clock()
            encode(e)
            acc += (t1 - t0, t2 - t1, t3 - t2, clock() - t3)
        rows.append(acc / count / 1e3)
    med = np.median(np.array(rows), axis=0)
    return {"count": count, **dict(zip(("judge_us", "step_us", "estimates_us", "encode_us"),
                                       map(float, med), strict=True))}  # fmt: skip


def markdown(r: dict) -> str:
    same = table(["path", "estimates", "reference's", "rejections", "same rejections",
                  "same counts", "identical"],
                 [[s["path"], s["estimates"], s["reference_estimates"], s["rejections"],
                   s["same_rejections"], s["same_counts"], "yes" if s["identical"] else "**no**"]
                  for s in r["same"]])  # fmt: skip
    rows = []
    for c in r["cost"]:
        for mode in ("one", "pairs"):
            if mode in c:
                m = c[mode]
                rows.append(
                    [
                        c["count"],
                        "one frame a batch" if mode == "one" else "pairs",
                        m["reference_us"],
                        m["ours_us"],
                        f"{m['ratio']:.2f}×",
                    ]
                )
    cost = table(["pouches", "batches", "reference µs/frame", "this tree µs/frame", "speed-up"],
                 rows)  # fmt: skip
    ph = r["phases"]
    s = r["stream"]
    return f"""
Reference: `{r["ref"]}` ({r["ref_sha"][:10]}); model: {r["model"]}.

**Same estimates** on the faulty stream ({s["items"]} items, {s["estimates"]} estimates;
rejected {", ".join(f"{k} {v}" for k, v in s["rejected"].items())}; repaired
{", ".join(f"{k} {v}" for k, v in s["repaired"].items())}) and its rig form ({s["rig_items"]}
rig frames); and pouches whose height sign the first inflation decides
(`tests/streams.py` `flipping_stream`: {s["flip_items"]} items, {s["flip_estimates"]}
estimates, {s["reoriented"]} signs flipped, one pouch calibrated again while others are watched):

{same}

**Cost** per frame, `Estimator.process` + `encode` (pairs: two frames drained together),
CPU time of the thread, median over {r["periods"]} periods, the trees interleaved:

{cost}

This tree by phase ({ph["count"]} pouches, wall clock, median): judge (decode, key,
intake) {ph["judge_us"]:.1f} µs, step {ph["step_us"]:.1f} µs, estimates
{ph["estimates_us"]:.1f} µs, encode {ph["encode_us"]:.1f} µs.
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, help="the model to serve (default: the shipped one)")
    ap.add_argument("--ref", default="main", help="git ref of the reference tree (main)")
    ap.add_argument("--counts", default="1,25,50", help="pouch counts for the cost (1,25,50)")
    ap.add_argument("--periods", type=int, default=240, help="measured periods per count (240)")
    args = ap.parse_args(argv)
    _, sha = reference(args.ref)
    ours, ref = Tree("rt_estimator"), Tree(REF_PACKAGE)
    with tempfile.TemporaryDirectory(prefix="bench-frame-path-") as tmp:
        model, about = bench_model(Path(tmp), args.model)
        same, stream = same_estimates(ours, ref, model)
        for s in same:
            print(f"  {s['path']}: {'identical' if s['identical'] else 'DIFFERENT'} {s}",
                  flush=True)  # fmt: skip
        costs = []
        for n in (int(c) for c in args.counts.split(",")):
            costs.append(cost(ours, ref, model, n, args.periods))
            print(f"  cost {costs[-1]}", flush=True)
        ph = phases(ours, model, 25, args.periods)
    result = {"ref": args.ref, "ref_sha": sha, "model": about, "periods": args.periods,
              "stream": stream, "same": same, "cost": costs, "phases": ph}  # fmt: skip
    command = "python bench/bench_frame_path.py " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )
    write("frame_path", "Per-pouch frame path, in-process", result, markdown(result),
          command=command.strip())  # fmt: skip
    print(markdown(result))
    return 0 if all(s["identical"] for s in same) else 1


if __name__ == "__main__":
    sys.exit(main())
