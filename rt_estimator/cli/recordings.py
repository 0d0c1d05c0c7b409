"""``record``, ``replay``, ``info`` and ``recover``: recordings, like ``ros2 bag``."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from ..ops.logs import ENV_FORMAT
from .common import (
    Sub,
    add_bus_arguments,
    add_verbose,
    bus_options,
    name,
    non_negative,
    positive,
    positive_int,
    setup_logging,
)
from .ops import add_retention_arguments


def add_record(sub: Sub) -> None:
    p = sub.add_parser(
        "record",
        help="record the bus to MCAP files in DIR until stopped",
        description="Record every message on --key into DIR/<prefix>_<N>.mcap (json + "
        "jsonschema channels, zstd, flushed every second, rotated by size and duration). "
        "Publishes its status on lpm/@recorder/<name>/status once a second. A full or "
        "unwritable disk is reported there and recording resumes when it works again.",
    )
    p.add_argument("dir", type=Path, help="directory of the recording (created if missing)")
    p.add_argument("--key", default="lpm/**", help="key expression to record")
    p.add_argument("--prefix", help="file name prefix (default rec-<date>-<time>)")
    p.add_argument("--max-mb", type=positive, help="start a new file after this many MiB")
    p.add_argument("--max-minutes", type=positive, help="start a new file after this many minutes")
    p.add_argument("--name", type=name, default="recorder",
                   help="name in the status key")  # fmt: skip
    p.add_argument(
        "--meta",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra metadata for every file (repeatable)",
    )
    p.add_argument("--parent", type=positive_int, metavar="PID",
                   help="stop when this parent process dies")  # fmt: skip
    p.add_argument(
        "--no-3d", action="store_true", help="without the Foxglove 3D channels (/foxglove/…)"
    )
    p.add_argument("--scene-hz", type=non_negative, default=30.0, metavar="HZ",
                   help="most 3D scenes per pouch and second (0: every message)")  # fmt: skip
    add_verbose(p)
    add_bus_arguments(p)
    add_retention_arguments(p)

    def run(args: argparse.Namespace) -> int:
        from ..ops.sdnotify import Notifier
        from ..services.recorder import record
        from ..services.signals import stop_on_signals

        setup_logging(args.verbose, args)
        bad = [m for m in args.meta if "=" not in m]
        if bad:
            print(f"error: --meta expects KEY=VALUE, got {bad[0]!r}", file=sys.stderr)
            return 2
        with stop_on_signals() as stop:
            done = record(
                args.dir,
                args.key,
                bus_options(args),
                name=args.name,
                prefix=args.prefix,
                max_mb=args.max_mb,
                max_minutes=args.max_minutes,
                metadata=dict(m.split("=", 1) for m in args.meta),
                parent_pid=args.parent,
                stop=stop,
                keep_gb=args.keep_gb,
                keep_days=args.keep_days,
                notifier=Notifier.from_env(),
                foxglove=not args.no_3d,
                scene_hz=max(args.scene_hz, 0.0),
            )
        if os.environ.get(ENV_FORMAT) == "json":  # one kind of line in a JSON log
            logging.getLogger("rt_estimator.recorder").info(done.summary())
        else:
            print(done.summary(), flush=True)
        return 0

    p.set_defaults(handler=run)


def add_replay(sub: Sub) -> None:
    p = sub.add_parser(
        "replay",
        help="publish recorded messages onto the bus, like `ros2 bag play`",
        description="Publish the messages of MCAP files (or directories of them) on their "
        "topics, with their recorded spacing. By default only the inputs of an estimator "
        "(lpm/*/markers, heater, truth, target), so a live estimator answers them with its "
        "own estimates; --all or --key replays other topics. --loop and --passes play it "
        "again: each pass is stamped from now and its sequence numbers continue the last "
        "pass's, so an estimator takes it as the pouch moving, not as frames it saw (with "
        "--keep-time it rejects them as duplicates). A progress line goes to stderr (every "
        "5 s when it is not a terminal).",
    )
    p.add_argument("files", nargs="+", type=Path, help="MCAP files or directories")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=positive, default=1.0, help="time scale")
    pace.add_argument("--max", action="store_true", help="as fast as possible")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--key", action="append", help="key expression to replay (repeatable)")
    which.add_argument("--all", action="store_true", help="replay every topic")
    p.add_argument(
        "--wait",
        type=non_negative,
        default=2.0,
        help="seconds to wait for a subscriber",
    )
    p.add_argument("--keep-time", action="store_true",
                   help="publish the recorded timestamps (default: moved so the first is now, "
                   "as a live estimator checks them against its clock)")  # fmt: skip
    p.add_argument("--start-offset", type=non_negative, default=0.0, metavar="S",
                   help="skip the first S seconds of the recording")  # fmt: skip
    again = p.add_mutually_exclusive_group()
    again.add_argument("--loop", action="store_true",
                       help="play it again and again until interrupted")  # fmt: skip
    again.add_argument("--passes", type=positive_int, default=1, metavar="N",
                       help="play it N times in all")  # fmt: skip
    p.add_argument("-q", "--quiet", action="store_true", help="no progress line on stderr")
    add_verbose(p)
    add_bus_arguments(p)

    def run(args: argparse.Namespace) -> int:
        from ..ops.progress import Progress
        from ..recording.replay import INPUT_KEYS, replay
        from ..services.signals import stop_on_signals

        setup_logging(args.verbose, args)
        keys = None if args.all else tuple(args.key or INPUT_KEYS)
        progress = None if args.quiet else Progress("replay")
        try:
            with stop_on_signals() as stop:  # a bad file or bus: one `error:` line (cli.main)
                report = replay(
                    args.files,
                    bus_options(args),
                    keys=keys,
                    speed=None if args.max else args.speed,
                    stop=stop,
                    wait_s=args.wait,
                    retime=not args.keep_time,
                    passes=None if args.loop else args.passes,
                    start_offset_s=args.start_offset,
                    progress=progress,
                )
        finally:
            if progress is not None:
                progress.close()
        again = f" ({report.passes} passes)" if report.passes > 1 else ""
        print(
            f"replayed {report.messages} messages on {len(report.topics)} topics "
            f"in {report.duration_s:.2f} s{again}"
        )
        return 0

    p.set_defaults(handler=run)


def add_info(sub: Sub) -> None:
    p = sub.add_parser(
        "info",
        help="what is in MCAP files, like `ros2 bag info`: span, size, topics and their rates",
        description="For each MCAP file (directories: every *.mcap below them): start and end "
        "(wall clock), duration, size, chunk compression, and per topic its messages, rate, "
        "schema (name/encoding) and message encoding, from the file's summary section. A "
        "crashed file is read as far as it goes and says why it stops; a file that is not "
        "MCAP is named with the reason, and the others are still listed. Exit 1 when a "
        "path holds no MCAP file or a file cannot be read at all.",
    )
    p.add_argument("files", nargs="+", type=Path, help="MCAP files or directories")
    p.add_argument("--json", action="store_true", help="one JSON object per file")
    p.set_defaults(handler=_info)


def _info(args: argparse.Namespace) -> int:
    import msgspec

    from ..recording.reader import recording_files, summary

    status = 0
    done = []
    for item in args.files:
        if not item.exists():
            print(f"error: {item}: no such file or directory", file=sys.stderr)
            status = 1
            continue
        files = recording_files(item, recursive=True)
        if not files:
            print(f"error: {item}: no MCAP files in this directory", file=sys.stderr)
            status = 1
        for path in files:
            try:
                s = summary(path)
            except (OSError, ValueError) as exc:
                reason = str(exc).removeprefix(f"{path}: ")
                print(f"error: {path}: {reason}", file=sys.stderr)
                status = 1
                continue
            done.append(s)
            print(msgspec.json.encode(s).decode() if args.json else _describe(s), flush=True)
    if len(done) > 1 and not args.json:
        print(_total(done))
    return status


def _describe(s) -> str:
    """One file as ``info`` prints it: a header, the time span, then a row per topic."""
    from ..ops.progress import duration

    chunks = ", ".join(f"{n} {c}" for c, n in sorted(s.compression.items())) or "none"
    state = "complete" if s.complete else (
        f"NO FOOTER: {s.stopped}; `rt-estimator recover` makes it a valid file")  # fmt: skip
    lines = [
        f"{s.path}: {state}",
        f"  {s.messages} messages on {len(s.channels)} topics, "
        f"{s.duration_s:.1f} s ({duration(s.duration_s)}), {_size(s.size_bytes)}, "
        f"chunks: {chunks}",
    ]
    if s.messages:
        lines.append(f"  start {_wall(s.start_ns)}   end {_wall(s.end_ns)}")
    if s.channels:
        rows = sorted(s.channels.items())
        width = max(len(t) for t, _ in rows)
        schemas = [f"{t.schema}/{t.schema_encoding}" if t.schema else "-" for _, t in rows]
        sw = max(len(x) for x in ["SCHEMA", *schemas])
        lines.append(f"  {'MESSAGES':>9} {'HZ':>8}  {'TOPIC':<{width}}  {'SCHEMA':<{sw}}  ENCODING")
        for (topic, t), schema in zip(rows, schemas, strict=True):
            hz = f"{t.messages / s.duration_s:.1f}" if s.duration_s > 0 else "-"
            lines.append(f"  {t.messages:>9} {hz:>8}  {topic:<{width}}  {schema:<{sw}}  "
                         f"{t.message_encoding}")  # fmt: skip
    return "\n".join(lines)


def _total(done: list) -> str:
    start = min(s.start_ns for s in done if s.messages) if any(s.messages for s in done) else 0
    end = max(s.end_ns for s in done)
    span = f", {_wall(start)} to {_wall(end)}" if start else ""
    messages = sum(s.messages for s in done)
    return (f"{len(done)} files: {messages} messages, "
            f"{_size(sum(s.size_bytes for s in done))}{span}")  # fmt: skip


def _wall(t_ns: int) -> str:
    """Wall-clock time of a log time, in this machine's zone, to the millisecond."""
    from datetime import datetime

    return datetime.fromtimestamp(t_ns / 1e9).astimezone().isoformat(" ", "milliseconds")


def _size(n: int) -> str:
    for unit in ("bytes", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} bytes"


def add_recover(sub: Sub) -> None:
    p = sub.add_parser(
        "recover",
        help="rewrite crashed MCAP files (no footer) into valid ones",
        description="Rewrite every readable message of a crashed MCAP file into a valid file. "
        "Without -o the file is replaced and the damaged original kept as FILE.crashed.",
    )
    p.add_argument("files", nargs="+", type=Path, help="MCAP files")
    p.add_argument("-o", "--output", type=Path, help="write here instead (one input file only)")

    def run(args: argparse.Namespace) -> int:
        from ..ops.progress import Progress
        from ..recording.recover import recover

        if args.output and len(args.files) != 1:
            print("error: -o takes exactly one input file", file=sys.stderr)
            return 2
        if args.output and args.output.resolve() == args.files[0].resolve():
            args.output = None  # -o FILE FILE is the default: replace it, keep FILE.crashed
        status = 0
        for path in args.files:
            progress = Progress("recover")
            try:
                r = recover(path, args.output, progress)
            except (OSError, ValueError) as exc:
                print(f"error: {exc}", file=sys.stderr)
                status = 1
                continue
            finally:
                progress.close()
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
