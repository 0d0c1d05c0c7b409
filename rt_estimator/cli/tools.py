"""``demo``, ``schemas``, ``plot``, ``bench``: the showcase and the tools around it."""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from .common import Sub, positive


def add_demo(sub: Sub) -> None:
    p = sub.add_parser(
        "demo",
        help="the whole system for about a minute: twin, actuator, estimator, recording",
        description="Start the twin of a two-pouch gripper (gripper-L, gripper-R), the actuator "
        "on the paper's schedule and the estimator with the shipped model and recording on, as "
        "real processes on a private loopback bus; show a live status line; then stop "
        "everything, print latency and the accuracy of the live estimates against the twin's "
        "truth, and write the recording, a plot and summary.json under --out.",
    )
    p.add_argument("--model", type=Path, default=Path("recordings/model.npz"),
                   help="model to serve")  # fmt: skip
    p.add_argument("--seconds", type=positive, default=60.0, help="how long to run, s")
    p.add_argument("--seed", type=int,
                   help="pouches and schedule (default: one where both inflate early)")  # fmt: skip
    p.add_argument(
        "--out",
        type=Path,
        default=Path("recordings/demo"),
        help="each run writes a new <date>-<time> directory here",
    )
    p.add_argument("--no-plot", action="store_true", help="skip the PNG")  # fmt: skip
    p.set_defaults(handler=_demo)


def _demo(args: argparse.Namespace) -> int:
    from ..core.model import ModelError
    from ..services.demo import SEED, report, run_demo
    from ..services.launch import ChildDied
    from ..services.signals import stop_on_signals

    if not args.model.exists():
        print(f"error: no model at {args.model}. The demo serves the shipped model; train one "
              "with `rt-estimator train RECORDINGS -o recordings/model.npz`, or pass "
              "--model FILE.", file=sys.stderr)  # fmt: skip
        return 2
    out = args.out / time.strftime("%Y%m%d-%H%M%S")
    tty = sys.stdout.isatty()
    last = [0.0]

    def status(line: str) -> None:
        if tty:
            print(f"\r\033[K{line}", end="", flush=True)
        elif time.monotonic() - last[0] >= 5.0:  # a log, not a terminal: every 5 s
            last[0] = time.monotonic()
            print(line, flush=True)

    try:
        with stop_on_signals() as stop:
            seed = SEED if args.seed is None else args.seed
            summary = run_demo(args.model, out, args.seconds, seed, plot=not args.no_plot,
                               stop=stop, status=status)  # fmt: skip
    except ModelError as exc:
        print(f"\nerror: {exc}", file=sys.stderr)
        return 2
    except (ChildDied, TimeoutError) as exc:
        print(f"\nerror: {exc}\n(everything else was stopped; logs in {out / 'logs'})",
              file=sys.stderr)  # fmt: skip
        return 1
    print(report(summary, out))
    return 0 if all(p["estimates"] for p in summary["pouches"].values()) else 1


def add_schemas(sub: Sub) -> None:
    p = sub.add_parser("schemas", help="write (or --check) the JSON Schemas under schemas/")
    p.add_argument("--out", type=Path, default=Path("schemas"), help="directory")
    p.add_argument("--check", action="store_true", help="fail if the files differ from the code")
    p.set_defaults(handler=_schemas)


def _schemas(args: argparse.Namespace) -> int:
    from ..bus.messages import MESSAGE_TYPES, schema_text
    from ..estimation.calibration import RigCalibration

    stale = []
    args.out.mkdir(parents=True, exist_ok=True)
    for kind in (*MESSAGE_TYPES, RigCalibration):  # the messages, and the calibration file
        path = args.out / f"{kind.__name__}.json"
        text = schema_text(kind)
        if path.exists() and path.read_text() == text:
            continue
        stale.append(path)
        if not args.check:
            path.write_text(text)
    verb = "out of date" if args.check else "written"
    for path in stale:
        print(f"{path}: {verb}")
    if args.check and stale:
        print("run `rt-estimator schemas` to regenerate", file=sys.stderr)
        return 1
    return 0


def add_plot(sub: Sub) -> None:
    p = sub.add_parser("plot", help="plot a run (.mcap or twin .npz): heater, height, markers")
    p.add_argument("run", type=Path, help="run.mcap or run.npz")
    p.add_argument("-o", "--output", type=Path, required=True, help="image, e.g. run.png")
    p.add_argument("--pouch", help="which pouch (default: the first)")
    p.set_defaults(handler=_plot)


def _plot(args: argparse.Namespace) -> int:
    from ..viz.plots import plot_run

    print(plot_run(args.run, args.output, args.pouch))
    return 0


def add_bench(sub: Sub) -> None:
    p = sub.add_parser(
        "bench",
        help="run the benchmarks in bench/ (results in bench/results, BENCHMARKS.md)",
        description="Run one benchmark (with its own flags after the name) or all of them. "
        "They live in the source tree's bench/ directory, not in the installed package.",
    )
    p.add_argument("name", help="all, table, or one: step, latency, capacity, train, record, "
                   "twin (and, not in all: control, faults, fuzz, soak)")  # fmt: skip
    p.add_argument("args", nargs=argparse.REMAINDER, help="flags for that benchmark")
    p.set_defaults(handler=_bench)


def _bench(args: argparse.Namespace) -> int:
    script = Path(__file__).resolve().parents[2] / "bench" / "run_all.py"
    if not script.exists():
        print("error: no bench/ here: run from a source checkout", file=sys.stderr)
        return 2
    return subprocess.call([sys.executable, str(script), args.name, *args.args])
