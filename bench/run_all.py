"""Run the benchmarks and refresh BENCHMARKS.md (``make bench``, ``rt-estimator bench …``).

    python bench/run_all.py all [--full-train]
    python bench/run_all.py latency --seconds 20      # one benchmark, with its own flags
    python bench/run_all.py table                     # only rebuild BENCHMARKS.md's tables

Each benchmark runs in its own process (so its peak memory is its own) and writes
``bench/results/<name>.json`` and ``.md``; then the results section of
``BENCHMARKS.md`` is rebuilt from the JSON files there. Paper-scale training takes
≈ 2.5 min on 2 cores, so ``all`` runs ``bench_train.py --small`` (a quick check that
prints and keeps the last full result) unless ``--full-train`` is given. The long
ones (control, faults, fuzz, flood, soak, commission, train_cluster: minutes each) run only by
name.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCHMARKS_MD = HERE.parent / "BENCHMARKS.md"
BENCHES = {
    "step": "bench_step.py",
    "latency": "bench_latency.py",
    "capacity": "bench_capacity.py",
    "train": "bench_train.py",
    "record": "bench_record.py",
    "foxglove": "bench_foxglove.py",
    "twin": "bench_twin.py",
    "natnet": "bench_natnet.py",
    "heater": "bench_heater.py",
    "hostile_models": "bench_hostile_models.py",
}
LONG = {
    "control": "bench_control.py",
    "faults": "bench_faults.py",
    "fuzz": "bench_fuzz.py",
    "flood": "bench_flood.py",
    "soak": "bench_soak.py",
    "commission": "bench_commission.py",
    "train_cluster": "bench_train_cluster.py",
}
"""Run by name only, not by ``all``: minutes each (the soak alone is 10)."""
SCRIPTS = BENCHES | LONG
START, END = "<!-- results: start (bench/run_all.py writes this) -->", "<!-- results: end -->"


def run(name: str, args: list[str]) -> int:
    print(f"== {name}: {SCRIPTS[name]} {' '.join(args)}", flush=True)
    t0 = time.monotonic()
    code = subprocess.call([sys.executable, str(HERE / SCRIPTS[name]), *args])
    print(f"== {name}: exit {code} after {time.monotonic() - t0:.0f} s", flush=True)
    return code


def _load(name: str) -> dict | None:
    path = HERE / "results" / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _date(r: dict) -> str:
    m = r.get("machine")
    return str(m["date"] if isinstance(m, dict) else r.get("when"))[:16]  # older files: "when"


def headline_rows() -> list[list[str]]:
    """One row per measured quantity: what, value, baseline of the same run, ratio, date."""
    rows = []
    if r := _load("step"):
        pf = r["per_frame"]
        ours, ref = pf["ours (float32)"]["median_us"], pf["numpy reference"]["median_us"]
        what = "per-frame compute, N = 1000 (median)"
        rows.append([what, f"{ours:.1f} µs", f"numpy reference {ref:.1f} µs",
                     f"{ref / ours:.1f}× faster", _date(r)])  # fmt: skip
    if r := _load("step_batch"):
        b = r["batched"]
        served = b["served_precision"]
        for pouches in (1, 200):
            want = {"P": pouches, "threads": 1, "method": "batched", "precision": served}
            row = next((x for x in b["rows"] if want.items() <= x.items()), None)
            if row:
                rows.append([f"batched compute, P = {pouches}, {served} (median / best round)",
                             f"{row['us_per_pouch_frame']:.1f} / {row['best_round_us']:.1f} µs "
                             "per pouch-frame",
                             f"floor at this core's peak {row['floor_at_peak_us']:.1f} µs",
                             f"goal ≤ {8 if pouches == 1 else 2} µs", _date(r)])  # fmt: skip
    if r := _load("latency"):
        for run_ in r["runs"]:
            e2e, floor = run_["capture_to_rig_estimate"], run_["floor_paced_round_trip"]
            q = run_["capture_to_rig_estimate_ratio"]
            tag = f"{run_['transport']}, recording {'on' if run_['recording'] else 'off'}"
            rows.append([f"capture → RigEstimate, p50 / p99 ({tag})",
                         f"{e2e['p50_us'] / 1e3:.2f} / {e2e['p99_us'] / 1e3:.2f} ms",
                         f"bare paced round trip {floor['p50_us'] / 1e3:.2f} / "
                         f"{floor['p99_us'] / 1e3:.2f} ms",
                         f"{q['p50']:.2f}× / {q['p99']:.2f}× (goal ≤ 1.2× / ≤ 2×)",
                         _date(r)])  # fmt: skip
    for layout, goal in (("rig", 1000), ("pouch", 50)):
        if r := _load(f"capacity_{layout}"):
            c, ip = r["config"], r["in_process"]
            best = [s for s in r["steps"] if s["passed"] and not s["echo"]]
            cpu = f", {best[-1]['cpu_per_pouch_percent']:.2f} % CPU per pouch" if best else ""
            shape = f"rigs of {c['rig_size']}" if layout == "rig" else "per-pouch frames"
            echo = r.get("echo_capacity")
            vs = f"; bare bus loop {echo}" if echo is not None else ""
            got = r["capacity"] or f"< {r['steps'][0]['count']}"
            rows.append([f"capacity at 120 Hz, one process ({shape})", f"{got}{cpu}",
                         f"in-process {ip['per_frame_us']:.1f} µs/pouch-frame "
                         f"({ip['pouches_per_core']:.0f} / core){vs}",
                         f"goal ≥ {goal}" + (" and ≥ 0.8× the bare loop" if layout == "pouch"
                                              else ", ≤ 1 core"), _date(r)])  # fmt: skip
    if r := _load("soak"):
        first, last = r["first"], r["last"]
        rows.append([f"soak, {r['pouches']} pouches × {r['seconds'] / 60:.0f} min (rig frames)",
                     f"RSS {r['rss_growth_pct']:+.1f} %, {r['missing']} missing; p99 publish "
                     f"{first['p99_us'] / 1e3:.1f} → {last['p99_us'] / 1e3:.1f} ms, arrival "
                     f"{first['e2e_p99_us'] / 1e3:.1f} → {last['e2e_p99_us'] / 1e3:.1f} ms",
                     "first minute after warm-up",
                     "goal RSS < 5 %, none lost, p99 flat", _date(r)])  # fmt: skip
    if r := _load("train"):
        o = r["ours"]
        rows.append(["training, 399 × 19588 frames, N = 1000",
                     f"{o['total_s']:.0f} s, peak RSS {o['peak_rss_mb']:.0f} MiB",
                     f"pinv needs the {r['reference_state_matrix_gb']:.0f} GB state matrix",
                     "streams in constant memory", _date(r)])  # fmt: skip
    if r := _load("record"):
        c = r["cases"]["mixed"]
        rows.append(["recording, markers + estimates", f"{c['write_msgs_per_s']:,} msg/s, "
                     f"{c['bytes_per_msg_1s_chunks_at_360_per_s']:.0f} B/msg",
                     f"bare mcap Writer {c['bare_mcap_msgs_per_s']:,} msg/s",
                     f"{c['write_cost_vs_bare_mcap']:.2f}× its cost", _date(r)])  # fmt: skip
    if r := _load("foxglove"):
        c, base = r["cases"]["3D, 30 scenes/s (default)"], r["cases"]["without 3D (baseline)"]
        rows.append(["recording with Foxglove 3D (30 scenes/s), one pouch",
                     f"{c['us_per_msg']:.1f} µs/msg, +{c['added_us_per_msg']:.1f} µs",
                     f"recorder without 3D {base['us_per_msg']:.1f} µs/msg",
                     f"{c['ratio_to_baseline']:.2f}× its cost", _date(r)])  # fmt: skip
    if r := _load("twin"):
        live = r["live"]
        per = next(iter(live["per_pouch"].values()))["period_us"]
        rows.append(["twin, live frame period p50 / p99",
                     f"{per['p50'] / 1e3:.3f} / {per['p99'] / 1e3:.3f} ms",
                     "nominal 8.333 ms", f"{100 * live['twin_cpu_fraction']:.1f} % CPU",
                     _date(r)])  # fmt: skip
    if r := _load("commission"):
        t = r["total"]
        rows.append([f"commissioning, every variant × {len(r['protocol']['wirings'])} wirings",
                     f"{t['faults_found']} of {t['faults']} faulty heaters found; signs "
                     f"{t['signs_right']} of {t['signs_decided']}",
                     "the wiring's and the variant's truth", "goal 100 %", _date(r)])  # fmt: skip
    return rows


def refresh_benchmarks_md() -> None:
    """Rewrite the block between the markers in BENCHMARKS.md from the JSON results."""
    sys.path.insert(0, str(HERE))
    from common import table

    heads = ["what", "measured", "baseline (same run)", "ratio / goal", "when"]
    block = f"{START}\n{table(heads, headline_rows())}\n{END}"
    text = BENCHMARKS_MD.read_text()
    pattern = re.compile(re.escape(START) + ".*?" + re.escape(END), re.S)
    if not pattern.search(text):
        raise SystemExit(f"{BENCHMARKS_MD}: no results markers to replace")
    BENCHMARKS_MD.write_text(pattern.sub(lambda _: block, text))
    print(f"updated {BENCHMARKS_MD.name}")


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        print(f"\nbenchmarks: {', '.join(BENCHES)}; by name only: {', '.join(LONG)}")
        return 0 if argv else 2
    name, args = argv[0], argv[1:]
    if name == "all":
        train = [] if "--full-train" in args else ["--small"]
        codes = [run(n, train if n == "train" else []) for n in BENCHES]
        status = max(codes)
    elif name in SCRIPTS:
        status = run(name, args)
    elif name == "table":
        status = 0
    else:
        print(f"unknown benchmark {name!r}: all, table, {', '.join(SCRIPTS)}", file=sys.stderr)
        return 2
    refresh_benchmarks_md()
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
