"""Soak: one daemon, one twin process with 100 pouches at 120 Hz, for 10 minutes.

    python bench/bench_soak.py [--minutes 10] [--pouches 100] [--warmup 60]

What ``tests/test_soak.py::test_soak…`` runs for 30 s at 25 pouches, here at
full size with a full-size model (N = 1000, horizons 1, 30, 60, 120). The twin sends one
RigFrame a tick (its default), the daemon answers each with one RigEstimate (a rig of
100 pouches gets no per-pouch Estimates). Goals: the daemon's RSS grows by less than 5 %
from the first minute after warm-up to the last; p99 stays flat (capture → publish from
the daemon's 1 Hz Health, and capture → arrival at a separate subscriber of the
RigEstimates, minute by minute); no frame is lost (``Health.missing`` = 0, none skipped by
the twin, every frame received is answered, and the subscriber sees every tick). Writes
``bench/results/soak.json`` and ``soak.md``. No recording: at 100 pouches that is
≈ 8 MB/s of MCAP (the recorder's own rate is in ``bench_record.py``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))

from common import table, write  # noqa: E402

from rt_estimator.core.model import save_model  # noqa: E402
from tests import scenarios as rel  # noqa: E402
from tests.harness import Procs, make_model  # noqa: E402

DRIFT = 1.5
"""Last-minute percentile / first-minute percentile above which latency has drifted."""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--pouches", type=int, default=100)
    ap.add_argument("--warmup", type=float, default=60.0, help="seconds before measuring (60)")
    args = ap.parse_args()
    procs = Procs()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            model = Path(tmp) / "model.npz"
            save_model(model, make_model(n_units=1000, horizons=(1, 30, 60, 120)))
            r = rel.soak(procs, model, seconds=args.minutes * 60, pouches=args.pouches,
                         warmup_s=args.warmup)  # fmt: skip
    finally:
        procs.close()
    first, last = r["first"], r["last"]
    drift = {k: last[k] / first[k] for k in ("p50_us", "p99_us", "e2e_p99_us")}
    lost = r["estimates_sent_to_seen"] - r["estimates_seen"]
    checks = {
        "RSS growth < 5 %": r["rss_growth_pct"] < 5.0,
        f"p99 flat: last / first minute ≤ {DRIFT}× (publish, arrival)":
            max(drift.values()) <= DRIFT,
        "no frame lost (Health.missing = 0, none skipped by the twin)":
            r["missing"] == 0 and r["skipped_by_twin"] == 0,
        "every frame received after warm-up answered": r["answered_after_warmup"]
            and not r["rejected_after_warmup"],
        "every tick's RigEstimate seen by the subscriber": lost == 0
            and r["tick_holes_seen"] == 0,
    }  # fmt: skip
    r["drift"], r["checks"] = drift, checks
    rows = [[name, first[k], last[k], round(last[k] / first[k], 3)] for name, k in (
        ("capture → publish p50 (µs)", "p50_us"), ("capture → publish p99 (µs)", "p99_us"),
        ("capture → publish max (µs)", "max_us"), ("capture → arrival p50 (µs)", "e2e_p50_us"),
        ("capture → arrival p99 (µs)", "e2e_p99_us"), ("daemon RSS (MiB)", "rss_mib"))]  # fmt: skip
    per_minute = [[f"{m['from_s'] / 60:.0f}–{min(m['from_s'] + 60, r['seconds']) / 60:.0f}",
                   m["ticks_seen"], m["p50_us"], m["p99_us"], m["e2e_p50_us"], m["e2e_p99_us"],
                   m["rss_mib"]] for m in r["minutes"]]  # fmt: skip
    body = f"""
{args.pouches} pouches at 120 Hz from one `rt-estimator simulate` process (one RigFrame a
tick) into one `rt-estimator run` for {args.minutes:g} min; model N = 1000, 4 horizons.
"First" is the {r["window_s"]:g} s after a {args.warmup:g} s warm-up, "last" the final
{r["window_s"]:g} s. Capture → publish: medians of the daemon's per-second Health
percentiles. Capture → arrival: every RigEstimate at a separate subscriber (this script).
RSS sampled every second from /proc.

{table(["", "first", "last", "last / first"], rows)}

Minute by minute:

{table(["minute", "ticks seen", "publish p50 µs", "publish p99 µs", "arrival p50 µs",
        "arrival p99 µs", "RSS MiB"], per_minute)}

Frames: {r["frames_sent"]:,} sent by the twin ({r["skipped_by_twin"]} skipped), {r["frames_in"]:,}
received by the daemon, {r["estimates_out"]:,} answered, {r["missing"]} missing, rejected
{r["rejected"] or "none"} (after the warm-up: {r["rejected_after_warmup"] or "none"}; a rig
of over 64 pouches comes in at the admission rate, docs/intake.md); {r["late"]:,} estimates
later than the 5 ms budget. The
subscriber saw {r["ticks_seen"]:,} RigEstimates with {r["estimates_seen"]:,} pouch-estimates
({lost:,} not seen, {r["tick_holes_seen"]} ticks missing from its sequence; estimates are
published with Zenoh's "drop" congestion control: a subscriber that falls behind loses
estimates rather than slowing the estimator).

{table(["goal", "met"], [[k, "yes" if v else "**no**"] for k, v in checks.items()])}
"""  # fmt: skip
    write("soak", f"Soak: {args.pouches} pouches for {args.minutes:g} minutes", r, body)
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
