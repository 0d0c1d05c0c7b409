"""``actuate``, ``simulate``, ``dataset``, ``grasp``, ``target``: driving pouches, real or twin."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from .common import (
    Sub,
    add_bus_arguments,
    add_capture_arguments,
    add_schedule_arguments,
    add_verbose,
    bus_options,
    capture_of,
    name,
    non_negative,
    non_negative_int,
    positive,
    positive_int,
    schedule_of,
    setup_logging,
)

log = logging.getLogger("rt_estimator.cli")


def _add_control_arguments(p: argparse.ArgumentParser, grasp: bool = False) -> None:
    g = p.add_argument_group("closed-loop volume control (docs/control.md)")
    g.add_argument("--target-volume", type=non_negative, metavar="UL", required=grasp,
                   help="hold this volume (µL) from the pouch's estimates instead of a schedule; "
                   "change it at run time with a Target on lpm/<pouch>/target")  # fmt: skip
    g.add_argument(
        "--controller",
        choices=("predictive", "thermostat"),
        default="predictive",
        help="on the predicted volume, or bang-bang on the measured",
    )
    g.add_argument("--min-volume", type=non_negative, metavar="UL",
                   help="reachable range, low (100)")  # fmt: skip
    g.add_argument("--max-volume", type=positive, metavar="UL",
                   help="reachable range, high (2200)")  # fmt: skip
    g.add_argument("--timeout", type=positive, metavar="S",
                   help="heater off without estimates (1)")  # fmt: skip


def _add_safety_arguments(p: argparse.ArgumentParser, max_on: str) -> None:
    p.add_argument("--max-on", type=positive, help=f"max continuous heating, s ({max_on})")
    p.add_argument("--cooldown", type=non_negative, default=5.0,
                   help="s off after a max-on trip")  # fmt: skip
    p.add_argument("--heartbeat", type=positive, default=0.5, help="heartbeat period, s")


def _controllers(args: argparse.Namespace, target: float | None) -> list:
    """The controllers of ``actuate --target-volume`` / ``grasp`` (ValueError: a bad target)."""
    from ..plant.control import CONTROLLERS, ControlConfig

    over = {k: v for k, v in (("min_ul", args.min_volume), ("max_ul", args.max_volume),
                              ("timeout_s", args.timeout)) if v is not None}  # fmt: skip
    kind = CONTROLLERS[args.controller]
    return [kind(p, ControlConfig(**over), target) for p in args.pouch]


def _safety(args: argparse.Namespace, mode: str) -> dict:
    from ..plant.actuator import MAX_ON_S

    max_on = MAX_ON_S[mode] if args.max_on is None else args.max_on
    return {"max_on_s": max_on, "heartbeat_s": args.heartbeat, "cooldown_s": args.cooldown}


def add_actuate(sub: Sub) -> None:
    p = sub.add_parser(
        "actuate",
        help="drive pouch heaters on the paper's schedule (lpm/<pouch>/heater)",
        description="Publish HeaterCommands on every transition plus a heartbeat, with a "
        "maximum continuous on-time; the last command is always OFF (end, SIGINT, SIGTERM, "
        "error). Random schedule: t_on 1-40 s, t_off 5-15 s, each pair 5 times, then 7.5 s off.",
    )
    p.add_argument("--pouch", action="append", type=name, required=True, metavar="ID",
                   help="(repeatable)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of the random schedules")
    _add_safety_arguments(p, "45; control: 300")
    add_verbose(p)
    add_schedule_arguments(p)
    _add_control_arguments(p)
    add_bus_arguments(p)
    p.set_defaults(handler=_actuate)


def _pouches(ids) -> str:
    ids = list(ids)
    return ", ".join(ids) if len(ids) <= 4 else f"{len(ids)} pouches ({ids[0]} … {ids[-1]})"


def _actuate(args: argparse.Namespace) -> int:
    from ..bus.session import open_session
    from ..ops import startup
    from ..plant.actuator import Actuator
    from ..plant.schedule import ScheduleSource
    from ..services.actuator import run_actuators
    from ..services.controller import run_control
    from ..services.signals import stop_on_signals

    setup_logging(args.verbose, args)
    if args.target_volume is not None:
        controllers = _controllers(args, args.target_volume)
        with stop_on_signals() as stop, open_session(bus_options(args)) as session:
            log.info("%s control of %s to %g µL", args.controller,
                     ", ".join(c.pouch for c in controllers), args.target_volume)  # fmt: skip
            startup.ready("actuate", session, f"{args.controller} control of "
                          f"{_pouches(c.pouch for c in controllers)} to "
                          f"{args.target_volume:g} µL on lpm/<pouch>/heater")  # fmt: skip
            run_control(session, controllers, stop, actuator=_safety(args, "control"))
        log.info("heaters off, stopped")
        return 0
    t0_ns = time.time_ns()
    safety = _safety(args, "schedule")
    actuators = [Actuator(p, ScheduleSource(schedule_of(args, p)), t0_ns=t0_ns, **safety)
                 for p in args.pouch]  # fmt: skip
    with stop_on_signals() as stop, open_session(bus_options(args)) as session:
        log.info("driving %s", ", ".join(a.key for a in actuators))
        startup.ready("actuate", session, f"driving the heaters of {_pouches(args.pouch)} "
                      "on the schedule (lpm/<pouch>/heater)")  # fmt: skip
        run_actuators(session, actuators, stop)
    log.info("heaters off, stopped")
    return 0


def add_simulate(sub: Sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="the pouch twin: live on the bus, or --offline to a file",
        description="Live: follow lpm/<pouch>/heater, publish every pouch's markers at 120 Hz "
        "as one rig frame per tick on lpm/rig/<rig>/markers (--per-pouch: lpm/<pouch>/markers), "
        "and lpm/<pouch>/truth with --truth; heater off when commands stop for --deadman s. "
        "--offline: run the schedule (as `actuate` would drive it) as fast as the CPU allows "
        "and write markers, heater and truth to -o run.mcap (or the arrays to run.npz).",
    )
    p.add_argument("--pouch", action="append", type=name, default=[], metavar="ID",
                   help="(repeatable)")  # fmt: skip
    p.add_argument("--count", type=non_negative_int, default=0, metavar="N",
                   help="also N pouches <prefix>0 … <prefix>N-1, all in this process")  # fmt: skip
    p.add_argument("--prefix", type=_prefix, default="pouch-",
                   help="name prefix for --count")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of the pouches (and schedules)")
    p.add_argument("--truth", action="store_true", help="live: publish lpm/<pouch>/truth")
    p.add_argument(
        "--deadman",
        type=positive,
        default=2.0,
        help="live: heater off after S s without commands",
        metavar="S",
    )
    p.add_argument(
        "--rig",
        type=name,
        default="twin",
        metavar="NAME",
        help="live: publish each tick as one RigFrame on lpm/rig/NAME/markers",
    )
    p.add_argument(
        "--per-pouch",
        action="store_true",
        help="live: a MarkerFrame per pouch on lpm/<pouch>/markers instead",
    )
    p.add_argument("--duration", type=positive, help="s to run (live: until stopped)")
    _add_plant_arguments(p)
    p.add_argument("--offline", action="store_true", help="simulate a schedule run to -o")
    p.add_argument("-o", "--output", type=Path, help="offline: run.mcap or run.npz")
    p.add_argument("--start-ns", type=non_negative_int,
                   help="offline: wall-clock ns of the first frame")  # fmt: skip
    p.add_argument("--no-3d", action="store_true",
                   help="offline: without the Foxglove 3D channels (/foxglove/…) that "
                   "`record` writes too")  # fmt: skip
    p.add_argument("--scene-hz", type=non_negative, default=30.0, metavar="HZ",
                   help="offline: most 3D scenes per pouch and second (0: all)")  # fmt: skip
    add_verbose(p)
    add_schedule_arguments(p)
    add_capture_arguments(p)
    add_bus_arguments(p)
    p.set_defaults(handler=_simulate)


def _variant_name(text: str) -> str:
    from ..plant.variants import VARIANTS

    if text not in VARIANTS:
        raise argparse.ArgumentTypeError(f"unknown variant {text!r}: one of {', '.join(VARIANTS)}")
    return text


def _pair(text: str) -> tuple[str, str]:
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected two pouch ids A,B, got {text!r}")
    a, b = (name(x) for x in parts)
    return a, b


def _add_plant_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("plant variants and heater wiring (docs/twin.md)")
    g.add_argument("--variant", type=_variant_name, metavar="NAME",
                   help="a plant variant instead of the twin (plant/variants.py: superheat, film, "
                   "rough, mirrored, y-up, upside-down, on-side, left-handed, …)")  # fmt: skip
    g.add_argument("--swap-heaters", action="append", type=_pair, default=[], metavar="A,B",
                   help="A's heater follows B's commands and B's A's (repeatable)")  # fmt: skip
    g.add_argument("--dead-heater", action="append", type=name, default=[], metavar="ID",
                   help="this pouch's heater gives no heat; its commands are heard "
                   "(repeatable)")  # fmt: skip
    g.add_argument("--unplugged-heater", action="append", type=name, default=[], metavar="ID",
                   help="nothing hears lpm/ID/heater: the heater it drives stays cold "
                   "(repeatable)")  # fmt: skip


def _wiring(args: argparse.Namespace, pouches: list[str]):
    """The heater wiring of the flags (ValueError: a pouch it names is not simulated)."""
    from ..plant.wiring import Wiring

    wiring = Wiring(swapped=tuple(args.swap_heaters), dead=tuple(args.dead_heater),
                    unplugged=tuple(args.unplugged_heater))  # fmt: skip
    wiring.check(pouches)
    return wiring


def _simulate(args: argparse.Namespace) -> int:
    setup_logging(args.verbose, args)
    pouches = [*args.pouch, *(f"{args.prefix}{i}" for i in range(max(args.count, 0)))]
    if not pouches:
        print("error: give --pouch ID (repeatable) or --count N", file=sys.stderr)
        return 2
    wiring = _wiring(args, pouches)
    if args.offline:
        if not (args.output and args.duration):
            print("error: --offline needs -o FILE and --duration S", file=sys.stderr)
            return 2
        from ..offline.simulate import record_offline, record_variant
        from ..ops.progress import Progress
        from ..services.recorder import foxglove_drawing

        start = time.perf_counter()
        schedules = {p: schedule_of(args, p) for p in pouches}
        progress = Progress("simulate")
        drawing = None
        if not args.no_3d and args.output.suffix == ".mcap":
            drawing = foxglove_drawing(args.scene_hz)
        try:
            if args.variant is None:
                runs = record_offline(args.output, pouches, args.duration, seed=args.seed,
                                      schedules=schedules, capture=capture_of(args),
                                      t0_ns=args.start_ns, progress=progress,
                                      drawing=drawing, wiring=wiring)  # fmt: skip
            else:
                runs = record_variant(args.output, args.variant, pouches, args.duration,
                                      args.seed, schedules=schedules, capture=capture_of(args),
                                      t0_ns=args.start_ns, drawing=drawing,
                                      wiring=wiring)  # fmt: skip
        finally:
            progress.close()
        frames = sum(len(r.t_ns) for r in runs.values())
        print(f"{args.output}: {len(runs)} pouches, {frames} frames, {args.duration:g} s "
              f"simulated in {time.perf_counter() - start:.1f} s")  # fmt: skip
        return 0
    from ..bus.session import open_session
    from ..ops import startup
    from ..services.signals import stop_on_signals
    from ..services.twin_live import run_twins

    with stop_on_signals() as stop, open_session(bus_options(args)) as session:
        frames = "lpm/<pouch>/markers" if args.per_pouch else f"lpm/rig/{args.rig}/markers"
        truth = " and lpm/<pouch>/truth" if args.truth else ""
        plant = f"variant {args.variant}" if args.variant else "the twin"
        startup.ready("simulate", session, f"{plant} of {_pouches(pouches)}: {frames}{truth}, "
                      "following lpm/<pouch>/heater")  # fmt: skip
        run_twins(session, pouches, stop, seed=args.seed, capture=capture_of(args),
                  truth=args.truth, deadman_s=args.deadman, duration_s=args.duration,
                  rig=None if args.per_pouch else args.rig, variant=args.variant,
                  wiring=wiring)  # fmt: skip
    return 0


def add_dataset(sub: Sub) -> None:
    p = sub.add_parser(
        "dataset",
        help="a paper-shaped data set (experiments, frames, 16) from the twin, as .npy",
        description="Each experiment is one (t_on, t_off) pair x 5 + 7.5 s, simulated at "
        "120 Hz for its real duration and resampled to --frames, as in the paper. float32; "
        "columns: marker 0-4 x, y, z, then the heater; occluded markers are NaN. A JSON "
        "sidecar (same name, .json) lists the pairs, pouches and mislabelled experiments.",
    )
    p.add_argument("-o", "--output", type=Path, required=True, help="data.npy")
    p.add_argument("--experiments", type=positive_int, default=416, help="experiments in the set")
    p.add_argument("--frames", type=positive_int, default=19588,
                   help="frames per experiment")  # fmt: skip
    p.add_argument("--pouches", type=positive_int, default=8,
                   help="pouches sharing the experiments")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of the pairs, pouches and capture")
    p.add_argument("--truth", type=Path, metavar="FILE", help="also write true heights (E, F)")
    add_capture_arguments(p)
    p.set_defaults(handler=_dataset)


def _dataset(args: argparse.Namespace) -> int:
    from ..ops.progress import Progress
    from ..plant.dataset import make_dataset

    start = time.perf_counter()
    progress = Progress("dataset")
    try:
        info = make_dataset(args.output, experiments=args.experiments, frames=args.frames,
                            seed=args.seed, pouches=args.pouches, capture=capture_of(args),
                            truth_path=args.truth, progress=progress)  # fmt: skip
    finally:
        progress.close()
    took = time.perf_counter() - start
    print(f"{args.output}: {info.shape} {info.dtype} in {took:.1f} s; "
          f"mislabelled {info.mislabelled}; see {args.output.with_suffix('.json')}")  # fmt: skip
    return 0


def add_grasp(sub: Sub) -> None:
    p = sub.add_parser(
        "grasp",
        help="two-finger gripper: close both pouches on a volume, hold, release, plot",
        description="Drive every --pouch to --target-volume with the volume controller, hold "
        "for --hold s once all are there, release (heaters off), and save a PNG of target, "
        "predicted and measured volume (and the twin's truth, if published) and heater. "
        "Needs the estimator (and the pouches, or `simulate --truth`) running on the bus.",
    )
    p.add_argument("--pouch", action="append", type=name, metavar="ID",
                   help="(default gripper-L, gripper-R)")  # fmt: skip
    p.add_argument("--hold", type=non_negative, default=20.0, help="s to hold the grip")
    p.add_argument("--close-timeout", type=positive, default=90.0,
                   help="s to reach the volume")  # fmt: skip
    p.add_argument("--release", type=non_negative, default=15.0,
                   help="s to watch the release")  # fmt: skip
    p.add_argument("-o", "--output", type=Path, default=Path("grasp.png"), help="the plot")
    _add_safety_arguments(p, "300")
    add_verbose(p)
    _add_control_arguments(p, grasp=True)
    add_bus_arguments(p)
    p.set_defaults(handler=_grasp)


def _grasp(args: argparse.Namespace) -> int:
    from ..bus.session import open_session
    from ..services.controller import run_grasp
    from ..services.signals import stop_on_signals
    from ..viz.plots import plot_control

    setup_logging(args.verbose, args)
    args.pouch = args.pouch or ["gripper-L", "gripper-R"]
    target = args.target_volume
    controllers = _controllers(args, None)  # the sequence sets the target, once the bus is up
    for c in controllers:
        c.check_target(target)
    with stop_on_signals() as stop, open_session(bus_options(args)) as session:
        traces, phases = run_grasp(session, controllers, target, stop, hold_s=args.hold,
                                   close_timeout_s=args.close_timeout, release_s=args.release,
                                   actuator=_safety(args, "control"))  # fmt: skip
    if not any(t.states for t in traces.values()):
        print("error: no estimates arrived: is the estimator running?", file=sys.stderr)
        return 1
    title = f"grasp: {', '.join(traces)} to {target:g} µL, held {args.hold:g} s ({args.controller})"
    print(plot_control(traces, args.output, phases=phases, title=title))
    return 0


def _prefix(text: str) -> str:
    return name(f"{text}0")[:-1]  # the names it makes must be valid


def _volume(text: str) -> float | None:
    return None if text == "release" else non_negative(text)


def add_target(sub: Sub) -> None:
    p = sub.add_parser(
        "target",
        help="set the target volume of running controllers (a Target on lpm/<pouch>/target)",
        description="Publish a Target to each pouch's controller and print its answer (the "
        "target taken, or refused and why). VOLUME in µL, or `release` (heater off).",
    )
    p.add_argument("volume", type=_volume, help="µL, or release")
    p.add_argument("--pouch", action="append", type=name, required=True, metavar="ID",
                   help="(repeatable)")  # fmt: skip
    p.add_argument("--wait", type=non_negative, default=3.0,
                   help="s to wait for a controller")  # fmt: skip
    add_bus_arguments(p)
    p.set_defaults(handler=_target)


def _target(args: argparse.Namespace) -> int:
    from ..bus.session import open_session
    from ..services.controller import send_target

    volume = args.volume
    failed = 0
    with open_session(bus_options(args)) as session:
        for p in args.pouch:
            answer = send_target(session, p, volume, args.wait)
            if answer is None or answer.startswith("refused"):
                failed += 1
            print(f"{p}: {answer or 'no controller answered'}")
    return 1 if failed else 0
