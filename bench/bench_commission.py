"""Commissioning on every plant variant, with its heaters wired right and wrong (issue 22).

    .venv/bin/python bench/bench_commission.py [--seeds 2] [--variants twin,rough,…] [--quick]

Target: commissioning finds 100 % of the swapped or dead heaters in the variants.

Per variant (every entry of ``plant.variants.VARIANTS``) and seed, a rig of three pouches
``a``, ``b``, ``c`` is commissioned offline (``offline.commission.commission_twins``: the
protocol, the actuators and the wiring of the live path, the twin stepped frame by frame
as fast as the CPU allows) under each wiring:

- ``right``: every key heats its own pouch;
- ``swap``: a's and b's heaters swapped;
- ``dead``: c's heater gives no heat;
- ``swap+dead``: both;
- ``unplugged``: nothing hears b's key;
- ``warm``: wired right, a heated for 30 s just before (it starts inflated).

The expected verdict of each pouch follows from the wiring alone (its heater key, or none:
``dead_heater``, ``unplugged_heater`` where nothing hears its key). Scored: the heater
found (and its verdict) against that; the sign against the truth (the side the centre moves
along the corner winding's normal as the pouch inflates, from the variant's noise-free
markers); the rest height against the pouch's true rest. ``--quick``: no reach pulse.

Writes ``bench/results/commission.json`` and ``commission.md``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import table, write

from rt_estimator.core.geometry import pouch_frame
from rt_estimator.offline.commission import CommissionOptions, commission_twins, lifts
from rt_estimator.plant.capture_model import CLEAN
from rt_estimator.plant.variants import VARIANTS, simulate_variant
from rt_estimator.plant.wiring import Wiring

POUCHES = ["a", "b", "c"]
WIRINGS = {
    "right": (Wiring(), {}),
    "swap": (Wiring(swapped=(("a", "b"),)), {}),
    "dead": (Wiring(dead=("c",)), {}),
    "swap+dead": (Wiring(swapped=(("a", "b"),), dead=("c",)), {}),
    "unplugged": (Wiring(unplugged=("b",)), {}),
    "warm": (Wiring(), {"a": 30.0}),
}


def expected(wiring: Wiring) -> dict[str, tuple[str, str | None]]:
    """pouch → (verdict, heater key) that the wiring makes right."""
    drivers = {p: wiring.driver(p) for p in POUCHES}
    out = {}
    for p, d in drivers.items():
        if d is None:
            verdict = "unplugged_heater" if not wiring.heard(p) else (
                "dead_heater" if any(drivers.values()) else "no_response")  # fmt: skip
        else:
            verdict = "ok" if d == p else "swapped_heater"
        out[p] = (verdict, d)
    return out


def truth(variant: str, seed: int, pouch: str) -> tuple[int, float]:
    """(the sign, the rest height on the inflating side) of the variant's pouch."""
    heater = np.r_[np.ones(120 * 30), np.zeros(120 * 5)]
    run = simulate_variant(variant, heater, seed=seed, pouch=pouch, capture=CLEAN)
    normal = pouch_frame(run.true_markers[0])[0][2]
    d = lifts(run.true_markers, normal)
    return int(np.sign(d[np.argmax(run.height_mm)] - d[0])), float(run.params.rest_mm)


def one(variant: str, seed: int, wiring_name: str, options: CommissionOptions) -> dict:
    wiring, preheat = WIRINGS[wiring_name]
    t0 = time.perf_counter()
    proto = commission_twins(POUCHES, variant, wiring=wiring, seed=seed, options=options,
                             preheat_s=preheat)  # fmt: skip
    cpu = time.perf_counter() - t0
    want = expected(wiring)
    out = {"variant": variant, "seed": seed, "wiring": wiring_name, "cpu_s": cpu,
           "simulated_s": float(max(tr.t[tr.n - 1] for tr in proto.tracks.values())),
           "pouches": {}}  # fmt: skip
    for p in POUCHES:
        r = proto.reports[p]
        sign, rest = truth(variant, seed, p)
        verdict, heater = want[p]
        # A noise verdict may stand in for "ok": the heater and sign are what is scored.
        noise = verdict == "ok" and r.verdict in ("noisy", "occluded")
        found = r.heater == heater and (r.verdict == verdict or noise)
        out["pouches"][p] = {
            "expected": verdict, "verdict": r.verdict, "heater": r.heater,
            "expected_heater": heater, "found": found,
            "sign": r.orientation, "true_sign": sign,
            "rest_error_mm": None if r.rest_height_mm is None else r.rest_height_mm - rest,
            "delay_s": r.delay_s, "gain_mm_per_s": r.gain_mm_per_s,
            "max_height_mm": r.max_height_mm, "waited_s": r.waited_s, "notes": r.notes,
        }  # fmt: skip
    return out


def summarise(runs: list[dict]) -> dict:
    kinds = ("swapped_heater", "dead_heater", "unplugged_heater")
    faults = [(r, p) for r in runs for p in r["pouches"].values() if p["expected"] in kinds]
    decided = [p for r in runs for p in r["pouches"].values() if p["sign"] is not None]
    rest = [abs(p["rest_error_mm"]) for p in decided if p["rest_error_mm"] is not None]
    return {
        "runs": len(runs),
        "pouches": sum(len(r["pouches"]) for r in runs),
        "faults": len(faults),
        "faults_found": sum(p["found"] for _, p in faults),
        "all_found": sum(p["found"] for r in runs for p in r["pouches"].values()),
        "signs_decided": len(decided),
        "signs_right": sum(p["sign"] == p["true_sign"] for p in decided),
        "rest_error_mm_median": float(np.median(rest)) if rest else None,
        "rest_error_mm_max": float(np.max(rest)) if rest else None,
    }


def markdown(runs: list[dict], total: dict, args) -> str:
    rows = []
    for v in dict.fromkeys(r["variant"] for r in runs):
        mine = [r for r in runs if r["variant"] == v]
        s = summarise(mine)
        warm = [r["pouches"]["a"] for r in mine if r["wiring"] == "warm"]
        rows.append([v, s["faults"], s["faults_found"], f"{s['all_found']}/{s['pouches']}",
                     f"{s['signs_right']}/{s['signs_decided']}",
                     s["rest_error_mm_median"] or 0.0, s["rest_error_mm_max"] or 0.0,
                     float(np.median([w["waited_s"] for w in warm])) if warm else 0.0,
                     float(np.median([r["simulated_s"] for r in mine]))])  # fmt: skip
    misses = [f"- {r['variant']} seed {r['seed']} {r['wiring']}: {p}: expected "
              f"{x['expected']}/{x['expected_heater']}, got {x['verdict']}/{x['heater']} "
              f"({'; '.join(x['notes'])})"
              for r in runs for p, x in r["pouches"].items() if not x["found"]]  # fmt: skip
    wrong = [f"- {r['variant']} seed {r['seed']} {r['wiring']}: {p}: sign {x['sign']}, "
             f"truth {x['true_sign']}" for r in runs for p, x in r["pouches"].items()
             if x["sign"] is not None and x["sign"] != x["true_sign"]]  # fmt: skip
    pct = 100 * total["faults_found"] / max(1, total["faults"])
    return f"""
Target: commissioning finds 100 % of the swapped or dead heaters in the variants.
**Found {total["faults_found"]} of {total["faults"]} faulty heaters ({pct:.0f} %)**; every
pouch's heater and verdict right in {total["all_found"]} of {total["pouches"]}; the sign
right for {total["signs_right"]} of {total["signs_decided"]} pouches it decided (the others
have no working heater: no sign, no calibration entry).

Protocol: a rig of three pouches per variant, seed and wiring (right, a↔b swapped, c dead,
both, b's key unplugged, a warm: heated 30 s just before); {args.seeds} seed(s);
{"no reach pulse" if args.quick else "the full protocol, reach pulse included"}; offline
(`commission_twins`: the live protocol and actuators, the twin stepped frame by frame).
Faults counted: every pouch whose heater is swapped, dead or unplugged; found = the right
heater key (or none) and the right verdict. Rest error: the rest height found minus the
pouch's true rest (the coolest state is pooled over every still stretch as cool).

{
        table(
            [
                "variant",
                "faulty heaters",
                "found",
                "every pouch right",
                "signs right",
                "rest error median (mm)",
                "rest error max (mm)",
                "warm pouch waited (s)",
                "simulated s (median)",
            ],
            rows,
        )
    }

Misses:
{chr(10).join(misses) or "- none"}

Wrong signs:
{chr(10).join(wrong) or "- none"}
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--wirings", default=",".join(WIRINGS))
    ap.add_argument("--quick", action="store_true", help="no reach pulse")
    args = ap.parse_args()
    options = CommissionOptions(reach=not args.quick)
    runs = []
    t0 = time.perf_counter()
    for v in args.variants.split(","):
        for seed in range(args.seeds):
            for w in args.wirings.split(","):
                runs.append(one(v, seed, w, options))
                bad = [p for p, x in runs[-1]["pouches"].items() if not x["found"]]
                print(f"{v} seed {seed} {w}: {runs[-1]['cpu_s']:.1f} s"
                      f"{' MISSED ' + ','.join(bad) if bad else ''}", flush=True)  # fmt: skip
    total = summarise(runs)
    total["wall_s"] = time.perf_counter() - t0
    result = {"protocol": {"pouches": POUCHES, "wirings": list(WIRINGS), "seeds": args.seeds,
                           "reach": not args.quick}, "total": total, "runs": runs}  # fmt: skip
    js, md = write("commission", "Commissioning: swapped, dead and unplugged heaters, signs, "
                   "rest, on every variant", result, markdown(runs, total, args))  # fmt: skip
    print(f"{total['faults_found']}/{total['faults']} faulty heaters found; {js}, {md}")
    return 0 if total["faults_found"] == total["faults"] else 1


if __name__ == "__main__":
    sys.exit(main())
