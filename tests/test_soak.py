"""The CI-sized soak: every frame answered, memory flat (``bench_soak.py`` runs it long)."""

from __future__ import annotations

import pytest

from .scenarios import (
    soak,
)


@pytest.mark.slow
def test_soak_every_frame_answered_and_memory_flat(procs, model_file):
    """30 s at 25 pouches (bench_soak.py: 10 minutes at 100): no frame dropped, none late in
    coming out, and the daemon's memory flat after warm-up (latency drift: bench only)."""
    r = soak(procs, model_file, seconds=30, pouches=25, warmup_s=10)
    print({k: v for k, v in r.items() if k not in ("rss_mib", "latency")})
    assert r["skipped_by_twin"] == 0 and r["missing"] == 0 and not r["rejected"]
    assert r["estimates_out"] == r["frames_in"]
    # Estimates go out with Zenoh's congestion control "drop": a subscriber that falls behind
    # (this one, on a busy machine) may lose a few rather than slow the estimator down.
    assert r["estimates_seen"] >= 0.98 * r["estimates_sent_to_seen"]
    assert r["frames_in"] >= r["frames_sent"] - 2 * 120 * r["pouches"]  # peers meet in ≤ 2 s
    assert r["rss_growth_pct"] <= 5.0
