"""``rt-estimator commission``: the first command on a rig never seen (docs/commissioning.md).

With the capture bridge and the heater bridge (or the twin) on the bus, it watches every
pouch, pulses each heater in turn within the actuator's safety limits, names what is wrong,
writes the rig's calibration file, and says how to record the training set.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

from .common import (
    Sub,
    add_bus_arguments,
    add_verbose,
    bus_options,
    existing_file,
    name,
    positive,
    positive_int,
    setup_logging,
)

__all__ = ["add_commission"]

log = logging.getLogger("rt_estimator.cli")

_PAIRS = 40
"""Training pairs offered: the paper's schedule of 40 (t_on, t_off) pairs, each 5 times."""


def add_commission(sub: Sub) -> None:
    p = sub.add_parser(
        "commission",
        help="commission a rig: heater mapping, sign, rest, noise, delay, gain; write its "
        "calibration",
        description="Watch every pouch with the heaters off (capture rate, occlusions, noise), "
        "pulse each heater key in turn and see which pouch moves and which way (a swapped, "
        "dead or unplugged heater is named), find the rest (the coolest sustained state), "
        "the delay, the gain and the largest height within the actuator's limits, write the "
        "calibration file, print a verdict per pouch and what to do, and say how to record "
        "the training set. Needs the capture bridge and the heater bridge (or `simulate`) on "
        "the bus. Every heater is commanded OFF on every exit. Exit 0: every pouch ok; 1: a "
        "verdict needs fixing; 130 or 143: stopped by SIGINT or SIGTERM.",
    )
    p.add_argument("--rig", type=existing_file, metavar="RIG.toml",
                   help="the rig file: its pouches and its name")  # fmt: skip
    p.add_argument("--pouch", action="append", type=name, default=[], metavar="ID",
                   help="a pouch to commission (repeatable; default: every pouch seen on the "
                   "bus)")  # fmt: skip
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="the estimator's TOML config: its `name` and `calibration` say where "
                   "the file goes, the very place `run --config FILE` reads it")  # fmt: skip
    p.add_argument("--name", type=name,
                   help="the estimator's name, as given to `run --name` (default: the config's, "
                   "else `estimator`): the calibration is written for it")  # fmt: skip
    p.add_argument("-o", "--calibration", "--output", dest="output", type=Path, metavar="FILE",
                   help="calibration file, as given to `run --calibration` (default: the "
                   "config's `calibration`, else where `run` looks: "
                   "$XDG_STATE_HOME/rt-estimator/calibration/NAME.json)")  # fmt: skip
    g = p.add_argument_group("protocol (docs/commissioning.md)")
    g.add_argument("--watch", type=positive, default=5.0, metavar="S",
                   help="s to watch with every heater off first")  # fmt: skip
    g.add_argument("--wait", type=positive, default=10.0, metavar="S",
                   help="s to wait for a first frame of any pouch")  # fmt: skip
    g.add_argument("--pulse-max", type=positive, default=40.0, metavar="S",
                   help="longest identification pulse (it stops at the first answer)")  # fmt: skip
    g.add_argument("--cool-max", type=positive, default=120.0, metavar="S",
                   help="longest wait for a warm pouch to cool")  # fmt: skip
    g.add_argument("--no-reach", action="store_true",
                   help="skip the reach pulse: no largest height, the gain from the short "
                   "pulse (quicker)")  # fmt: skip
    g.add_argument(
        "--max-height",
        type=positive,
        metavar="MM",
        help="stop the reach pulse at this height (default: where it stops rising)",
    )
    g.add_argument("--max-on", type=positive, default=45.0, metavar="S",
                   help="the actuator's maximum continuous heating, s")  # fmt: skip
    g.add_argument("--heartbeat", type=positive, default=0.5, help="heartbeat period, s")
    t = p.add_argument_group("the training set")
    t.add_argument(
        "--record",
        type=Path,
        metavar="DIR",
        help="then record the training set into DIR (every pouch must be ok)",
    )
    t.add_argument("--pairs", type=positive_int, default=_PAIRS,
                   help="random (t_on, t_off) pairs of the training schedule")  # fmt: skip
    t.add_argument("--seed", type=int, default=0, help="seed of the training schedules")
    add_verbose(p)
    add_bus_arguments(p)
    p.set_defaults(handler=_commission)


def _checked_output(path: Path) -> None:
    """Fail now, not after minutes of heating, if the file cannot be written there."""
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if path.is_dir() or not parent.is_dir() or not os.access(parent, os.W_OK):
        raise ValueError(f"{path}: cannot write a calibration file there")


def calibration_target(
    config: Path | None, name: str | None, output: Path | None
) -> tuple[str, Path]:
    """The estimator name and the calibration file that ``run`` given the same ``--config``,
    ``--name`` and ``--calibration`` reads: commissioning writes exactly there."""
    import msgspec

    from ..estimation.config import load_config

    cfg = load_config(config)
    over = {k: v for k, v in (("name", name), ("calibration", output and str(output))) if v}
    cfg = msgspec.structs.replace(cfg, **over)
    path = cfg.calibration_path()
    if path is None:
        raise ValueError(f"{config}: `calibration = \"none\"` keeps no calibration file: give "
                         "-o FILE (and `run --calibration FILE`)")  # fmt: skip
    return cfg.name, path


def _commission(args: argparse.Namespace) -> int:
    if args.max_on <= 1.0:
        raise ValueError(f"--max-on {args.max_on:g}: a pulse needs more than 1 s")
    rig_name, path = calibration_target(args.config, args.name, args.output)
    _checked_output(path)
    from ..bus.session import open_session
    from ..estimation.calibration import (
        CalibrationError,
        load_calibration,
        save_calibration,
    )
    from ..offline.commission import Commissioning, CommissionOptions
    from ..ops import startup
    from ..rig.rigfile import load_rig
    from ..services.commission import run_commission
    from ..services.signals import handle_signals

    setup_logging(args.verbose, args)
    rig = load_rig(args.rig) if args.rig else None
    pouches = [*(s.id for s in rig.pouch), *args.pouch] if rig else list(args.pouch)
    pouches = list(dict.fromkeys(pouches))
    options = CommissionOptions(
        listen_s=args.watch,
        wait_s=args.wait,
        pulse_max_s=args.pulse_max,
        cool_max_s=args.cool_max,
        reach=not args.no_reach,
        max_height_mm=args.max_height,
    ).within(args.max_on)
    proto = Commissioning(pouches or None, options)
    caught: list[int] = []
    stop = threading.Event()

    def on(sig: int):
        return lambda: (caught.append(sig), stop.set())

    with handle_signals({s: on(s) for s in (signal.SIGINT, signal.SIGTERM)}), \
            open_session(bus_options(args)) as session:  # fmt: skip
        what = ", ".join(pouches) if pouches else "every pouch seen on the bus"
        startup.ready("commission", session, f"commissioning {what}: the heaters are pulsed in "
                      "turn on lpm/<pouch>/heater")  # fmt: skip
        run_commission(session, proto, stop, rig=rig.rig if rig else None,
                             max_on_s=args.max_on, heartbeat_s=args.heartbeat)  # fmt: skip
    if caught:
        print(f"commission: stopped by {signal.Signals(caught[0]).name} in its "
              f"{proto.phase} phase: every heater commanded OFF, nothing written",
              file=sys.stderr)  # fmt: skip
        return 128 + caught[0]
    if not proto.reports:
        print("error: no pouch seen on the bus while listening: is the capture bridge (or "
              "`rt-estimator simulate`) running on this bus?", file=sys.stderr)  # fmt: skip
        return 1
    base = None
    if path.exists():
        try:
            base = load_calibration(path, rig_name)
        except CalibrationError as exc:
            backup = path.with_name(path.name + ".bak")
            os.replace(path, backup)
            print(f"commission: {exc}; kept as {backup}, writing a new one", file=sys.stderr)
    cal = proto.calibration(rig_name, base)
    print(_table(proto))
    learnt = [p for p, r in proto.reports.items() if r.calibration is not None]
    if learnt or (base is not None and base.pouches != cal.pouches):
        save_calibration(path, cal)
        print(f"\ncalibration of rig {rig_name!r}: {path} ({len(learnt)} of "
              f"{len(proto.reports)} pouches{_dropped(proto, base)}); "
              f"`rt-estimator run{_run_flags(args)}` reads it and serves each pouch in it "
              "with its sign from the first frame")  # fmt: skip
    else:
        print("\nnothing learnt: no calibration written")
    ok = all(r.verdict == "ok" for r in proto.reports.values())
    print(_next_steps(args, proto, rig_name, ok))
    if args.record is not None:
        if not ok:
            print("not recording: fix the failures above first, then commission again")
            return 1
        return _record(args, [p for p in proto.reports])
    return 0 if ok else 1


def _run_flags(args: argparse.Namespace) -> str:
    """The flags that make ``run`` read the file just written."""
    flags = [f"--config {args.config}"] if args.config else []
    flags += [f"--name {args.name}"] if args.name else []
    flags += [f"--calibration {args.output}"] if args.output else []
    return "".join(f" {f}" for f in flags)


def _dropped(proto, base) -> str:
    if base is None:
        return ""
    gone = [p for p, r in proto.reports.items() if r.calibration is None and p in base.pouches]
    return f"; forgot {', '.join(gone)}: nothing may be kept of them now" if gone else ""


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _table(proto) -> str:
    """One line per pouch, then what to do about each failure."""
    head = ("pouch", "verdict", "heater", "sign", "Hz", "occl %", "σ mm", "rest mm",
            "delay s", "gain mm/s", "max mm", "max µL")  # fmt: skip
    rows = []
    for p, r in proto.reports.items():
        heater = "-" if r.heater is None else ("own" if r.heater == p else r.heater)
        occl = None if r.occluded_fraction is None else 100 * r.occluded_fraction
        rows.append((p, r.verdict, heater, _fmt(r.orientation, "+d"), _fmt(r.capture_hz, ".1f"),
                     _fmt(occl, ".1f"), _fmt(r.noise_mm, ".3f"), _fmt(r.rest_height_mm, ".2f"),
                     _fmt(r.delay_s, ".1f"), _fmt(r.gain_mm_per_s, ".3f"),
                     _fmt(r.max_height_mm, ".2f"), _fmt(r.max_volume_ul, ".0f")))  # fmt: skip
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows, strict=True)]
    lines = ["  ".join(str(x).ljust(w) for x, w in zip(row, widths, strict=True)).rstrip()
             for row in (head, *rows)]  # fmt: skip
    for p, r in proto.reports.items():
        if r.fix or r.notes:
            lines.append("")
            if r.fix:
                lines.append(f"{p}: {r.verdict}: {r.fix}")
            lines += [f"{p}: note: {n}" for n in r.notes]
    return "\n".join(lines)


def _bus_flags(args: argparse.Namespace) -> str:
    flags = [f"--connect {c}" for c in args.connect or ()]
    if args.zenoh_config:
        flags.append(f"--zenoh-config {args.zenoh_config}")
    return "".join(f" {f}" for f in flags)


def _next_steps(args: argparse.Namespace, proto, rig_name: str, ok: bool) -> str:
    from ..plant.schedule import PAPER_REPEATS, Schedule

    pouches = list(proto.reports)
    hours = max(Schedule.random(args.seed, p, args.pairs).duration_s for p in pouches) / 3600
    bus = _bus_flags(args)
    first = "" if ok else "After fixing the failures above (and commissioning again): "
    pouch_flags = " ".join(f"--pouch {p}" for p in pouches)
    return (
        f"\n{first}record the training set. A model learns from heating cycles: the paper's "
        f"random schedule of {args.pairs} (t_on, t_off) pairs, each {PAPER_REPEATS} times, is "
        f"{args.pairs * PAPER_REPEATS} heating cycles per pouch in about {hours:.1f} h; fewer "
        "cycles make a weaker model, and `train` warns when the data is short.\n"
        f"  rt-estimator record recordings/{rig_name}/{bus} &\n"
        f"  rt-estimator actuate {pouch_flags} --pairs {args.pairs} --seed {args.seed}{bus}\n"
        f"  rt-estimator train recordings/{rig_name}/ -o {rig_name}.npz\n"
        f"(or run both with: rt-estimator commission … --record recordings/{rig_name}/)"
    )


def _record(args: argparse.Namespace, pouches: list[str]) -> int:
    """Record the training set: a recorder child, and the paper's schedule on every pouch."""
    from ..bus.session import open_session
    from ..plant.actuator import Actuator
    from ..plant.schedule import Schedule, ScheduleSource
    from ..services.actuator import run_actuators
    from ..services.recorder import start_recorder
    from ..services.signals import stop_on_signals

    schedules = {p: Schedule.random(args.seed, p, args.pairs) for p in pouches}
    hours = max(s.duration_s for s in schedules.values()) / 3600
    bus = bus_options(args)
    recorder = start_recorder(args.record, bus=bus, metadata={"source": "commission --record"})
    print(f"recording the training set into {args.record} for about {hours:.1f} h "
          f"(Ctrl-C stops it; every heater OFF)", flush=True)  # fmt: skip
    t0_ns = time.time_ns()
    try:
        with stop_on_signals() as stop, open_session(bus) as session:
            actuators = [Actuator(p, ScheduleSource(schedules[p]), max_on_s=args.max_on,
                                  heartbeat_s=args.heartbeat, t0_ns=t0_ns)
                         for p in pouches]  # fmt: skip
            run_actuators(session, actuators, stop)
    finally:
        rc = recorder.stop()
    print(f"recorded into {args.record} (recorder exit {rc}); next: rt-estimator train "
          f"{args.record} -o model.npz")  # fmt: skip
    return 0 if rc == 0 else 1
