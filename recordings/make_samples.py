"""Remake the shipped sample recording and models, and the evaluation tables (``make samples``).

    python recordings/make_samples.py [--work out/samples] [--paper]

1. Twin recordings (MCAP, as ``rt-estimator simulate --offline`` writes them) in a
   work directory that is not committed: 8 training pouches (seed 101) and 4
   held-out pouches (seed 202), 30 min each on the paper's random schedule.
2. ``rt-estimator train`` on the training pouches only: ``recordings/model.npz``
   (``train`` with no flags: whatever its built-in search finds), ``recordings/esn.npz``
   (the ESN baseline of the same size) and ``recordings/hybrid.npz`` (the leaky-PhysRes
   hybrid), each choosing its candidates and β on validation segments; and, for the
   tables only, PhysRes with our encoding and with the published one.
3. ``recordings/sample.mcap``: the first 150 s of what ``make demo`` runs — its two
   pouches (``gripper-L``, ``gripper-R``) in its world and on its random schedule
   (seed 14) — with truth, coordinates rounded to 1 µm so it stays a few MB. Neither
   model has seen these pouches.
4. ``rt-estimator evaluate`` of the models on the held-out pouches and on the
   sample: ``bench/results/eval.json`` and ``eval.md``, figures in ``docs/eval/``.
   ``--paper`` adds ``rt-estimator paper-eval`` on a full-size data set;
   ``--reuse-models`` keeps the models (and a paper-eval) already made and only
   evaluates again.

Takes about half an hour on two cores (most of it the training passes).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import resource
import sys
import time
from pathlib import Path

import msgspec

from rt_estimator.bus.keys import message_type
from rt_estimator.bus.messages import decode
from rt_estimator.cli.main import main as cli
from rt_estimator.offline.simulate import record_offline
from rt_estimator.recording.reader import read_raw, summary
from rt_estimator.recording.writer import RecordingWriter
from rt_estimator.services.demo import SEED as DEMO_SEED

ROOT = Path(__file__).resolve().parent.parent
T0_NS = 1_700_000_000_000_000_000
TRAIN = [[f"train-{2 * k}", f"train-{2 * k + 1}"] for k in range(4)]
HELD_OUT = [[f"heldout-{2 * k}", f"heldout-{2 * k + 1}"] for k in range(2)]
MINUTES = 30
SAMPLE_POUCHES = ["gripper-L", "gripper-R"]
SAMPLE_S = 150.0

DEFAULT: list[str] = []
"""``train`` as a user runs it: no hyper-parameters, the built-in search."""
# The baselines' choices, from the searches in recordings/README.md (validation segments
# only). Each list is searched again here, so the command shows its own choice.
PHYSRES = ["--units", "1000", "--scale", "300", "--heater-scale", "10,30", "--heater", "on",
           "--direct-input", "off"]  # fmt: skip
ESN = ["--variant", "esn", "--units", "1000", "--leak", "0.02,0.03", "--spectral-radius", "0.9",
       "--input-scaling", "0.1", "--scale", "1"]  # fmt: skip
HYBRID = ["--variant", "leaky-physres", "--units", "1000", "--leak", "0.03,0.05", "--scale",
          "10,30", "--heater-scale", "30"]  # fmt: skip
"""The hybrid: its grid from bench/bench_variants.py (validation segments only)."""
PUBLISHED = ["--units", "1000", "--scale", "1", "--heater-scale", "1"]
"""PhysRes with the published encoding (mm as is, the heater 0/1): evaluated, not shipped."""


def twin_recordings(
    work: Path, train=TRAIN, held_out=HELD_OUT, minutes: float = MINUTES
) -> tuple[list[Path], list[Path]]:
    """Training pouches of the world of seed 101, held-out ones of seed 202 (kept if present)."""
    work.mkdir(parents=True, exist_ok=True)
    out = []
    for seed, groups, name in ((101, train, "train"), (202, held_out, "heldout")):
        paths = []
        for k, pouches in enumerate(groups):
            path = work / f"{name}-{k}.mcap"
            if not path.exists():
                record_offline(path, pouches, minutes * 60.0, seed=seed, t0_ns=T0_NS)
            paths.append(path)
        out.append(paths)
    return out[0], out[1]


def rounded(o, digits: int = 3):
    if isinstance(o, float):
        return round(o, digits)
    if isinstance(o, list | tuple):
        return [rounded(v, digits) for v in o]
    if isinstance(o, dict):
        return {k: rounded(v, digits) for k, v in o.items()}
    return o


def sample_recording(path: Path, work: Path) -> None:
    """The demo's pouches, with their coordinates (not the heater) rounded to 1 µm."""
    raw = work / "sample-raw.mcap"
    record_offline(raw, SAMPLE_POUCHES, SAMPLE_S, seed=DEMO_SEED, t0_ns=T0_NS)
    meta = next(iter(summary(raw).metadata.values()), {})
    meta = {k: v for k, v in meta.items() if k in ("source", "seed", "pouches", "duration_s")}
    meta |= {"schedule": "random (seed, pouch)", "rounded_mm": "0.001"}
    with RecordingWriter(path, metadata=meta) as w:
        for topic, payload, log_ns, pub_ns in read_raw(raw):
            if not topic.endswith("/heater"):
                msg = msgspec.to_builtins(decode(message_type(topic), payload))
                payload = msgspec.json.encode(rounded(msg))
            w.write(topic, payload, log_ns, pub_ns)


def run(args: list[str], log: list[str] | None = None) -> str:
    """One ``rt-estimator`` command, its output echoed and returned (its line kept in ``log``)."""
    line = "rt-estimator " + " ".join(args)
    print("$ " + line, flush=True)
    if log is not None:
        log.append(line)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        status = cli(args)
    print(buf.getvalue(), flush=True)
    if status:
        sys.exit(f"rt-estimator {args[0]} failed ({status})")
    return buf.getvalue()


def rel(p: Path) -> str:
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=ROOT / "out" / "samples")
    ap.add_argument("--paper", action="store_true", help="also paper-eval a full-size data set")
    ap.add_argument("--reuse-models", action="store_true",
                    help="keep the models in recordings/; only evaluate again")  # fmt: skip
    a = ap.parse_args()
    os.chdir(ROOT)  # paths in the model files and tables are relative to the repository
    a.work = a.work.resolve()
    rec, results = ROOT / "recordings", ROOT / "bench" / "results"
    started = time.perf_counter()
    train, held_out = twin_recordings(a.work)
    sample = rec / "sample.mcap"
    if not (a.reuse_models and sample.exists()):
        sample_recording(sample, a.work)
    model, esn, hybrid = rec / "model.npz", rec / "esn.npz", rec / "hybrid.npz"
    physres, published = a.work / "physres.npz", a.work / "physres-published.npz"
    files = [rel(p) for p in train]
    log = {}
    for path, flags in ((model, DEFAULT), (esn, ESN), (hybrid, HYBRID), (physres, PHYSRES),
                        (published, PUBLISHED)):  # fmt: skip
        if not (a.reuse_models and path.exists()):
            log[f"train {path.name}"] = run(["train", *files, "-o", rel(path), *flags, "-q"])
    tables = {}
    for name, data, plots in (("held-out pouches", held_out, ROOT / "docs" / "eval"),
                              ("sample", [sample], None)):  # fmt: skip
        out = a.work / f"eval-{name.split()[0]}.json"
        args = ["evaluate", rel(model), *map(rel, data), "--json", rel(out),
                "--baseline", rel(esn), "--baseline", rel(hybrid),
                "--baseline", rel(physres), "--baseline", rel(published)]  # fmt: skip
        tables[name] = run([*args, *(["--plots", rel(plots)] if plots else []), "-q"])
        log[name] = json.loads(out.read_text())
    if a.paper:
        data = a.work / "data.npy"
        if not data.exists():
            run(["dataset", "-o", rel(data), "--truth", rel(a.work / "data_truth.npy")])
        out, text = a.work / "paper.json", a.work / "paper.txt"
        if not (a.reuse_models and text.exists()):
            text.write_text(run(["paper-eval", rel(data), "--json", rel(out), "-q"]))
        tables["paper-eval (full size)"] = text.read_text()
        log["paper"] = json.loads(out.read_text())
    (results / "eval.json").write_bytes(msgspec.json.format(msgspec.json.encode(log)))
    body = [f"# Evaluation (make samples, {time.strftime('%Y-%m-%d')})", ""]
    for name, text in tables.items():
        body += [f"## {name}", "", "```", text.strip(), "```", ""]
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    body.append(f"Whole run: {time.perf_counter() - started:.0f} s, peak RSS {rss:.0f} MiB.")
    (results / "eval.md").write_text("\n".join(body) + "\n")
    print(f"{rel(results / 'eval.md')}: written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
