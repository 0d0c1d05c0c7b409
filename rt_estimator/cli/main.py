"""``rt-estimator``: one command line for every part of the service.

Each subcommand parses its flags here and calls one function of the module that
does the work; modules are imported only when their command runs, so ``--help``
stays instant and a command never pays for Numba or Zenoh it does not use.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from . import __version__

Handler = Callable[[argparse.Namespace], int]


def _schemas(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("schemas", help="write (or --check) the JSON Schemas under schemas/")
    p.add_argument("--out", type=Path, default=Path("schemas"), help="directory (default schemas/)")
    p.add_argument("--check", action="store_true", help="fail if the files differ from the code")

    def run(args: argparse.Namespace) -> int:
        from .messages import MESSAGE_TYPES, schema_text

        stale = []
        args.out.mkdir(parents=True, exist_ok=True)
        for kind in MESSAGE_TYPES:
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

    p.set_defaults(handler=run)


def _stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM, for commands that run until told to stop."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _run(sub: argparse._SubParsersAction) -> None:
    from .bus import add_bus_arguments

    p = sub.add_parser("run", help="the estimator daemon: frames in, estimates out, until stopped")
    p.add_argument("--model", help="model file (.npz); overrides the config's `model`")
    p.add_argument("--key", help="marker frames to serve (default lpm/*/markers)")
    p.add_argument("--record", metavar="DIR", help="record every topic on lpm/** to MCAP in DIR")
    p.add_argument("--config", type=Path, help="TOML config (see examples/estimator.toml)")
    p.add_argument("--name", help="estimator name on the bus (default: estimator)")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    add_bus_arguments(p)

    def run(args: argparse.Namespace) -> int:
        import msgspec

        from .bus import options_from_args
        from .config import load_config
        from .daemon import run_daemon

        _logging(args.verbose)
        cfg = load_config(args.config)
        over = {
            k: v for k, v in (("model", args.model), ("key", args.key), ("name", args.name)) if v
        }
        if args.record:
            over["recording"] = msgspec.structs.replace(cfg.recording, dir=args.record)
        cfg = msgspec.structs.replace(cfg, **over)
        cli_bus = options_from_args(args)
        bus = cli_bus if cli_bus.explicit or args.zenoh_config else cfg.bus.options()
        return run_daemon(cfg, bus)

    p.set_defaults(handler=run)


def _router(sub: argparse._SubParsersAction) -> None:
    from .bus import DEFAULT_HUB, add_bus_arguments

    p = sub.add_parser("router", help="a Zenoh router for client-mode processes (scale-out)")
    add_bus_arguments(p)

    def run(args: argparse.Namespace) -> int:
        from dataclasses import replace

        from .bus import options_from_args, run_router

        _logging(False)
        opts = options_from_args(args)
        opts = replace(
            opts,
            mode="router",
            listen=opts.listen or (DEFAULT_HUB,),
            connect=opts.connect if "connect" in opts.explicit else (),
            explicit=opts.explicit | {"mode", "listen", "connect"},
        )
        print(f"router listening on {', '.join(opts.listen)}", flush=True)
        run_router(opts, _stop_on_signals())
        return 0

    p.set_defaults(handler=run)


def _logging(verbose: bool) -> None:
    import logging

    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )


def _record(sub: argparse._SubParsersAction) -> None:
    from .bus import add_bus_arguments

    p = sub.add_parser(
        "record",
        help="record the bus to MCAP files in DIR until stopped",
        description="Record every message on --key into DIR/<prefix>_<N>.mcap (json + "
        "jsonschema channels, zstd, flushed every second, rotated by size and duration). "
        "Publishes its status on lpm/@recorder/<name>/status once a second. A full or "
        "unwritable disk is reported there and recording resumes when it works again.",
    )
    p.add_argument("dir", type=Path, help="directory of the recording (created if missing)")
    p.add_argument("--key", default="lpm/**", help="key expression to record (default lpm/**)")
    p.add_argument("--prefix", help="file name prefix (default rec-<date>-<time>)")
    p.add_argument("--max-mb", type=float, help="start a new file after this many MiB")
    p.add_argument("--max-minutes", type=float, help="start a new file after this many minutes")
    p.add_argument("--name", default="recorder", help="name in the status key (default recorder)")
    p.add_argument(
        "--meta",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra metadata for every file (repeatable)",
    )
    p.add_argument("--parent", type=int, metavar="PID", help="stop when this parent process dies")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    add_bus_arguments(p)

    def run(args: argparse.Namespace) -> int:
        from .bus import options_from_args
        from .recorder import record

        _logging(args.verbose)
        bad = [m for m in args.meta if "=" not in m]
        if bad:
            print(f"error: --meta expects KEY=VALUE, got {bad[0]!r}", file=sys.stderr)
            return 2
        record(
            args.dir,
            args.key,
            options_from_args(args),
            name=args.name,
            prefix=args.prefix,
            max_mb=args.max_mb,
            max_minutes=args.max_minutes,
            metadata=dict(m.split("=", 1) for m in args.meta),
            parent_pid=args.parent,
            stop=_stop_on_signals(),
        )
        return 0

    p.set_defaults(handler=run)


def _replay(sub: argparse._SubParsersAction) -> None:
    from .bus import add_bus_arguments

    p = sub.add_parser(
        "replay",
        help="publish recorded messages onto the bus, like `ros2 bag play`",
        description="Publish the messages of MCAP files (or directories of them) on their "
        "topics, with their recorded spacing. By default only the inputs of an estimator "
        "(lpm/*/markers, heater, truth, target), so a live estimator answers them with its "
        "own estimates; --all or --key replays other topics.",
    )
    p.add_argument("files", nargs="+", type=Path, help="MCAP files or directories")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="time scale (default 1.0)")
    pace.add_argument("--max", action="store_true", help="as fast as possible")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--key", action="append", help="key expression to replay (repeatable)")
    which.add_argument("--all", action="store_true", help="replay every topic")
    p.add_argument(
        "--wait", type=float, default=2.0, help="seconds to wait for a subscriber (default 2)"
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    add_bus_arguments(p)

    def run(args: argparse.Namespace) -> int:
        from .bus import options_from_args
        from .replay import INPUT_KEYS, replay

        _logging(args.verbose)
        if not args.max and not args.speed > 0:
            print("error: --speed must be > 0", file=sys.stderr)
            return 2
        keys = None if args.all else tuple(args.key or INPUT_KEYS)
        try:
            report = replay(
                args.files,
                options_from_args(args),
                keys=keys,
                speed=None if args.max else args.speed,
                stop=_stop_on_signals(),
                wait_s=args.wait,
            )
        except (OSError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        print(
            f"replayed {report.messages} messages on {len(report.topics)} topics "
            f"in {report.duration_s:.2f} s"
        )
        return 0

    p.set_defaults(handler=run)


def _info(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="what is in MCAP files: messages per topic, duration")
    p.add_argument("files", nargs="+", type=Path, help="MCAP files or directories")
    p.add_argument("--json", action="store_true", help="one JSON object per file")

    def run(args: argparse.Namespace) -> int:
        import msgspec

        from .replay import recording_files, summary

        status = 0
        for path in recording_files(args.files):
            try:
                s = summary(path)
            except (OSError, ValueError) as exc:
                print(f"error: {exc}", file=sys.stderr)
                status = 1
                continue
            if args.json:
                print(msgspec.json.encode(s).decode())
                continue
            state = "complete" if s.complete else "NO FOOTER (crashed? run `rt-estimator recover`)"
            print(f"{path}: {s.messages} messages, {s.duration_s:.1f} s, {state}")
            for topic, n in sorted(s.topics.items()):
                print(f"  {n:>9}  {topic}")
        return status

    p.set_defaults(handler=run)


def _recover(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "recover",
        help="rewrite crashed MCAP files (no footer) into valid ones",
        description="Rewrite every readable message of a crashed MCAP file into a valid file. "
        "Without -o the file is replaced and the damaged original kept as FILE.crashed.",
    )
    p.add_argument("files", nargs="+", type=Path, help="MCAP files")
    p.add_argument("-o", "--output", type=Path, help="write here instead (one input file only)")

    def run(args: argparse.Namespace) -> int:
        from .recorder import recover

        if args.output and len(args.files) != 1:
            print("error: -o takes exactly one input file", file=sys.stderr)
            return 2
        status = 0
        for path in args.files:
            try:
                r = recover(path, args.output)
            except (OSError, ValueError) as exc:
                print(f"error: {exc}", file=sys.stderr)
                status = 1
                continue
            if r.already_valid:
                print(f"{path}: already complete, left as is")
                continue
            print(
                f"{path}: recovered {r.messages} messages on {r.channels} channels "
                f"({r.duration_s:.1f} s) into {r.output}; readable up to byte "
                f"{r.readable_bytes} of {r.size}"
                + (f", {r.bad_chunks} bad chunks skipped" if r.bad_chunks else "")
                + (f"; stopped: {r.stopped}" if r.stopped else "")
            )
        return status

    p.set_defaults(handler=run)


def _schedule_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("schedule (random from --seed and the pouch id, or explicit)")
    g.add_argument("--pairs", type=int, default=1000, help="random (t_on, t_off) pairs (1000)")
    g.add_argument("--schedule", metavar="T_ON:T_OFF,…", help='explicit pairs, e.g. "10:5,20:8"')
    g.add_argument("--schedule-file", type=Path, help="explicit pairs, T_ON:T_OFF per line")
    g.add_argument("--repeats", type=int, default=5, help="repeats of each pair (5)")
    g.add_argument("--pause", type=float, default=7.5, help="s off after each pair's repeats")


def _capture_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("capture model (defaults in parentheses)")
    g.add_argument("--rate", type=float, help="frames per second (120)")
    g.add_argument("--noise", type=float, metavar="MM", help="noise σ per axis (0.2 mm)")
    g.add_argument("--jitter-ms", type=float, help="timestamp jitter σ (0.25 ms)")
    g.add_argument("--occlusion-rate", type=float, metavar="HZ", help="per marker (0.02/s)")
    g.add_argument("--swap-rate", type=float, metavar="HZ", help="corner label swaps (0.005/s)")
    g.add_argument("--clean", action="store_true", help="perfect capture (rates and noise 0)")


def _control_arguments(p: argparse.ArgumentParser, grasp: bool = False) -> None:
    g = p.add_argument_group("closed-loop volume control (rt_estimator.control)")
    g.add_argument("--target-volume", type=float, metavar="UL", required=grasp,
                   help="hold this volume (µL) from the pouch's estimates instead of a schedule; "
                   "change it at run time with a Target on lpm/<pouch>/target")  # fmt: skip
    g.add_argument(
        "--controller",
        choices=("predictive", "thermostat"),
        default="predictive",
        help="on the predicted volume (default) or bang-bang on the measured",
    )
    g.add_argument("--min-volume", type=float, metavar="UL", help="reachable range, low (100)")
    g.add_argument("--max-volume", type=float, metavar="UL", help="reachable range, high (2200)")
    g.add_argument("--timeout", type=float, metavar="S", help="heater off without estimates (1)")


def _actuate(sub: argparse._SubParsersAction) -> None:
    from .bus import add_bus_arguments

    p = sub.add_parser(
        "actuate",
        help="drive pouch heaters on the paper's schedule (lpm/<pouch>/heater)",
        description="Publish HeaterCommands on every transition plus a heartbeat, with a "
        "maximum continuous on-time; the last command is always OFF (end, SIGINT, SIGTERM, "
        "error). Random schedule: t_on 1-40 s, t_off 5-15 s, each pair 5 times, then 7.5 s off.",
    )
    p.add_argument("--pouch", action="append", required=True, metavar="ID", help="(repeatable)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random schedules (0)")
    p.add_argument("--max-on", type=float, help="max continuous heating, s (45; control: 300)")
    p.add_argument("--cooldown", type=float, default=5.0, help="s off after a max-on trip (5)")
    p.add_argument("--heartbeat", type=float, default=0.5, help="heartbeat period, s (0.5)")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    _schedule_arguments(p)
    _control_arguments(p)
    add_bus_arguments(p)

    def run(args: argparse.Namespace) -> int:
        from . import actuator

        _logging(args.verbose)
        return actuator.main(args, _stop_on_signals())

    p.set_defaults(handler=run)


def _simulate(sub: argparse._SubParsersAction) -> None:
    from .bus import add_bus_arguments

    p = sub.add_parser(
        "simulate",
        help="the pouch twin: live on the bus, or --offline to a file",
        description="Live: follow lpm/<pouch>/heater, publish lpm/<pouch>/markers at 120 Hz "
        "(and lpm/<pouch>/truth with --truth); heater off when commands stop for --deadman s. "
        "--offline: run the schedule (as `actuate` would drive it) as fast as the CPU allows "
        "and write markers, heater and truth to -o run.mcap (or the arrays to run.npz).",
    )
    p.add_argument("--pouch", action="append", default=[], metavar="ID", help="(repeatable)")
    p.add_argument("--count", type=int, default=0, metavar="N",
                   help="also N pouches <prefix>0 … <prefix>N-1, all in this process")  # fmt: skip
    p.add_argument("--prefix", default="pouch-", help="name prefix for --count (pouch-)")
    p.add_argument("--seed", type=int, default=0, help="seed of the pouches (and schedules)")
    p.add_argument("--truth", action="store_true", help="live: publish lpm/<pouch>/truth")
    p.add_argument("--deadman", type=float, default=2.0, help="live: s without commands (2)")
    p.add_argument("--duration", type=float, help="s to run (live: until stopped)")
    p.add_argument("--offline", action="store_true", help="simulate a schedule run to -o")
    p.add_argument("-o", "--output", type=Path, help="offline: run.mcap or run.npz")
    p.add_argument("--start-ns", type=int, help="offline: wall-clock ns of the first frame")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    _schedule_arguments(p)
    _capture_arguments(p)
    add_bus_arguments(p)

    def run(args: argparse.Namespace) -> int:
        _logging(args.verbose)
        args.pouch = [*args.pouch, *(f"{args.prefix}{i}" for i in range(max(args.count, 0)))]
        if not args.pouch:
            print("error: give --pouch ID (repeatable) or --count N", file=sys.stderr)
            return 2
        if args.offline and not (args.output and args.duration):
            print("error: --offline needs -o FILE and --duration S", file=sys.stderr)
            return 2
        if args.offline:
            from .twin import main_offline

            return main_offline(args)
        from . import twin_live

        return twin_live.main(args, _stop_on_signals())

    p.set_defaults(handler=run)


def _dataset(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "dataset",
        help="a paper-shaped data set (experiments, frames, 16) from the twin, as .npy",
        description="Each experiment is one (t_on, t_off) pair x 5 + 7.5 s, simulated at "
        "120 Hz for its real duration and resampled to --frames, as in the paper. float32; "
        "columns: marker 0-4 x, y, z, then the heater; occluded markers are NaN. A JSON "
        "sidecar (same name, .json) lists the pairs, pouches and mislabelled experiments.",
    )
    p.add_argument("-o", "--output", type=Path, required=True, help="data.npy")
    p.add_argument("--experiments", type=int, default=416, help="(416)")
    p.add_argument("--frames", type=int, default=19588, help="frames per experiment (19588)")
    p.add_argument("--pouches", type=int, default=8, help="pouches sharing the experiments (8)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--truth", type=Path, metavar="FILE", help="also write true heights (E, F)")
    _capture_arguments(p)

    def run(args: argparse.Namespace) -> int:
        from . import twin

        return twin.main_dataset(args)

    p.set_defaults(handler=run)


def _plot(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="plot a run (.mcap or twin .npz): heater, height, markers")
    p.add_argument("run", type=Path, help="run.mcap or run.npz")
    p.add_argument("-o", "--output", type=Path, required=True, help="image, e.g. run.png")
    p.add_argument("--pouch", help="which pouch (default: the first)")

    def run(args: argparse.Namespace) -> int:
        from .plots import plot_run

        print(plot_run(args.run, args.output, args.pouch))
        return 0

    p.set_defaults(handler=run)


# Each entry adds one subcommand. Keep them in the order a newcomer meets them.
COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _run,
    _router,
    _schemas,
    _record,
    _replay,
    _info,
    _recover,
    _actuate,
    _simulate,
    _dataset,
    _plot,
]


def _train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="fit a model on recordings (MCAP or data.npy); held-out segments score it",
        description="Read recordings as the daemon would (intake, per-pouch calibration, "
        "heater lookup), cut them into segments at gaps and heater cycles, hold out a seeded "
        "test and validation split by segment, stream the ridge system over the training "
        "segments, choose β (and any comma-separated hyper-parameters) on validation, score "
        "on the test segments and write the model with its provenance and metrics.",
    )

    def run(args: argparse.Namespace) -> int:
        from .training import main

        return main(args)

    from .training import add_arguments

    add_arguments(p)
    p.set_defaults(handler=run)


def _evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="the causal protocol: a model (and baselines) vs persistence, per horizon",
        description="Run MODEL (and each --baseline model) forward over the recordings as the "
        "daemon would, and score each horizon on the same frames against the measured frames "
        "and, on twin data, the truth (with the noise floor), beside persistence.",
    )
    p.add_argument("model", type=Path, help="model file (.npz)")
    p.add_argument("files", nargs="+", type=Path, help="MCAP recordings, directories, data.npy")
    p.add_argument("--baseline", action="append", type=Path, metavar="MODEL",
                   help="another model scored beside it, e.g. an ESN (repeatable)")  # fmt: skip
    p.add_argument("--arx-train", action="append", type=Path, metavar="FILE",
                   help="fit the ARX baseline on this recording's training and validation "
                   "segments (the model's own split) and score it beside (repeatable)")  # fmt: skip
    p.add_argument("--json", type=Path, help="write the full report here")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write Fig. 4/5/7-like PNGs here")
    p.add_argument("--floor", type=float, default=20.0, help="µL below which Eq. 10 skips (20)")
    p.add_argument("--config", type=Path, help="estimator TOML (pose_frames, gap_frames, …)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")

    def run(args: argparse.Namespace) -> int:
        from .evaluation import main_evaluate

        return main_evaluate(args)

    p.set_defaults(handler=run)


def _paper_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "paper-eval",
        help="the paper's offline protocol on a (416, 19588, 16) array, then the causal one",
        description="Reproduce tatung/liquidpouch_reservoir's script exactly (pruned list, NaN "
        "to 0, seed 42, permutation, Fortran-order flattening, half shift, experiment index as "
        "reservoir time, pinv readout on 70 %%), then the causal protocol on the same data.",
    )
    p.add_argument("data", type=Path, help="data.npy (rt-estimator dataset -o data.npy)")
    p.add_argument("--units", type=int, default=1000, help="reservoir size (1000, as published)")
    p.add_argument("--block-rows", type=int, default=8192, help="rows of W_in drawn at a time")
    p.add_argument("--no-causal", action="store_true", help="only the paper's protocol")
    p.add_argument("--causal-units", type=int, default=1000, help="causal model's N (1000)")
    p.add_argument("--causal-scale", type=float, default=300.0, help="its input scale, mm (300)")
    p.add_argument("--causal-heater-scale", type=float, default=10.0, help="its heater's (10)")
    p.add_argument("--json", type=Path, help="write both results here")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")

    def run(args: argparse.Namespace) -> int:
        from .evaluation import main_paper

        return main_paper(args)

    p.set_defaults(handler=run)


COMMANDS += [_train, _evaluate, _paper_eval]


def _demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="the whole system for about a minute: twin, actuator, estimator, recording",
        description="Start the twin of a two-pouch gripper (gripper-L, gripper-R), the actuator "
        "on the paper's schedule and the estimator with the shipped model and recording on, as "
        "real processes on a private loopback bus; show a live status line; then stop "
        "everything, print latency and the accuracy of the live estimates against the twin's "
        "truth, and write the recording, a plot and summary.json under --out.",
    )
    p.add_argument(
        "--model",
        type=Path,
        default=Path("recordings/model.npz"),
        help="model to serve (recordings/model.npz)",
    )
    p.add_argument("--seconds", type=float, default=60.0, help="how long to run (60)")
    p.add_argument("--seed", type=int, help="pouches and schedule (default: both inflate early)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("recordings/demo"),
        help="each run writes a new <date>-<time> directory here (recordings/demo)",
    )
    p.add_argument("--no-plot", action="store_true", help="skip the PNG")

    def run(args: argparse.Namespace) -> int:
        from . import demo

        if args.seed is None:
            args.seed = demo.SEED
        return demo.main(args)

    p.set_defaults(handler=run)


def _bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="run the benchmarks in bench/ (results in bench/results, BENCHMARKS.md)",
        description="Run one benchmark (with its own flags after the name) or all of them. "
        "They live in the source tree's bench/ directory, not in the installed package.",
    )
    p.add_argument("name", help="all, table, or one: step, latency, capacity, train, record, "
                   "twin (and, not in all: control, faults, fuzz, soak)")  # fmt: skip
    p.add_argument("args", nargs=argparse.REMAINDER, help="flags for that benchmark")

    def run(args: argparse.Namespace) -> int:
        import subprocess

        script = Path(__file__).resolve().parent.parent / "bench" / "run_all.py"
        if not script.exists():
            print("error: no bench/ here: run from a source checkout", file=sys.stderr)
            return 2
        return subprocess.call([sys.executable, str(script), args.name, *args.args])

    p.set_defaults(handler=run)


COMMANDS += [_demo, _bench]


def _grasp(sub: argparse._SubParsersAction) -> None:
    from .bus import add_bus_arguments

    p = sub.add_parser(
        "grasp",
        help="two-finger gripper: close both pouches on a volume, hold, release, plot",
        description="Drive every --pouch to --target-volume with the volume controller, hold "
        "for --hold s once all are there, release (heaters off), and save a PNG of target, "
        "predicted and measured volume (and the twin's truth, if published) and heater. "
        "Needs the estimator (and the pouches, or `simulate --truth`) running on the bus.",
    )
    p.add_argument("--pouch", action="append", metavar="ID", help="(default gripper-L, gripper-R)")
    p.add_argument("--hold", type=float, default=20.0, help="s to hold the grip (20)")
    p.add_argument("--close-timeout", type=float, default=90.0, help="s to reach the volume (90)")
    p.add_argument("--release", type=float, default=15.0, help="s to watch the release (15)")
    p.add_argument("-o", "--output", type=Path, default=Path("grasp.png"), help="(grasp.png)")
    p.add_argument("--max-on", type=float, default=300.0, help="max continuous heating, s (300)")
    p.add_argument("--cooldown", type=float, default=5.0, help="s off after a max-on trip (5)")
    p.add_argument("--heartbeat", type=float, default=0.5, help="heartbeat period, s (0.5)")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    _control_arguments(p, grasp=True)
    add_bus_arguments(p)

    def run(args: argparse.Namespace) -> int:
        from . import control

        _logging(args.verbose)
        args.pouch = args.pouch or ["gripper-L", "gripper-R"]
        return control.main_grasp(args, _stop_on_signals())

    p.set_defaults(handler=run)


def _target(sub: argparse._SubParsersAction) -> None:
    from .bus import add_bus_arguments

    p = sub.add_parser(
        "target",
        help="set the target volume of running controllers (a Target on lpm/<pouch>/target)",
        description="Publish a Target to each pouch's controller and print its answer (the "
        "target taken, or refused and why). VOLUME in µL, or `release` (heater off).",
    )
    p.add_argument("volume", help="µL, or release")
    p.add_argument("--pouch", action="append", required=True, metavar="ID", help="(repeatable)")
    p.add_argument("--wait", type=float, default=3.0, help="s to wait for a controller (3)")
    add_bus_arguments(p)

    def run(args: argparse.Namespace) -> int:
        from . import control

        return control.main_target(args)

    p.set_defaults(handler=run)


COMMANDS += [_grasp, _target]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rt-estimator",
        description="Streaming state estimator for liquid phase-change pouch actuators.",
    )
    parser.add_argument("--version", action="version", version=f"rt-estimator {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Handler | None = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 2
    try:
        return int(handler(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (OSError, ValueError) as exc:  # bad input or a file that does not load, said plainly
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
