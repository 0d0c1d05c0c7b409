"""``status``, ``topics``, ``echo``: what is on the bus, like ``ros2 node`` and ``ros2 topic``."""

from __future__ import annotations

import argparse
import sys

from .common import Sub, add_bus_arguments, bus_options, non_negative, positive, positive_int


def add_status(sub: Sub) -> None:
    p = sub.add_parser(
        "status",
        help="every estimator, recorder, bridge and controller on the bus, and its state",
        description="Find the services by their liveliness tokens (lpm/@estimator/<name>, "
        "lpm/@recorder/<name>, lpm/@bridge/<name>, lpm/@heater/<name>, "
        "lpm/@controller/<pouch>) and show what each last published: Health, RecorderStatus, "
        "BridgeStatus, HeaterBridgeStatus, ControlState. STATE is ok, "
        "degraded (it reports a problem), silent (alive, said nothing yet) or gone (heard, "
        "but its token is gone). Exit 1 when nothing matches or anything is not ok.",
    )
    p.add_argument("name", nargs="?", default="*",
                   help="only these: a name or shell glob, or KIND/NAME (estimator/*)")  # fmt: skip
    p.add_argument("--wait", type=non_negative, default=1.5, metavar="S",
                   help="listen at most this long for their once-a-second status")  # fmt: skip
    p.add_argument("--json", action="store_true", help="one JSON object per service")
    add_bus_arguments(p)
    p.set_defaults(handler=_status)


def _status(args: argparse.Namespace) -> int:
    import msgspec

    from ..bus.session import bus_name, open_session
    from ..ops.introspect import survey, wait_connected

    with open_session(bus_options(args)) as session:
        bus = bus_name(session) or "(no name)"
        connected = wait_connected(session)
        found = survey(session, wait_s=args.wait, pattern=args.name)
    if args.json:
        for s in found:
            print(msgspec.json.encode(s.to_builtins()).decode())
    elif found:
        rows = [("KIND", "NAME", "STATE", "STATUS")]
        rows += [(s.kind.kind, s.name, s.state, s.line) for s in found]
        widths = [max(len(r[i]) for r in rows) for i in range(3)]
        print(f"bus {bus}: {len(found)} service{'s' if len(found) != 1 else ''}")
        for r in rows:
            print("  ".join([*(r[i].ljust(widths[i]) for i in range(3)), r[3]]))
    if not found:
        where = "" if connected else " (no peer or router reached: is --connect right?)"
        what = "services" if args.name == "*" else f"services matching {args.name!r}"
        print(f"no {what} on bus {bus}{where}", file=sys.stderr)
        return 1
    return 0 if all(s.state == "ok" for s in found) else 1


def add_echo(sub: Sub) -> None:
    p = sub.add_parser(
        "echo",
        help="print the messages on a key as they come, decoded, one per line",
        description="Subscribe to KEY (a key expression; lpm/** also covers the service "
        "topics) and print each message decoded and validated by its key's message type: "
        "KEY TYPE {fields} (floats to 6 digits), or with --json one object per line "
        '{"key", "type", "bytes", "message"} (or "error"). A key with no known type shows '
        "its payload size. Until interrupted, --count N or --once.",
    )
    p.add_argument("key", help="key expression, e.g. lpm/p1/estimate or 'lpm/*/heater'")
    n = p.add_mutually_exclusive_group()
    n.add_argument("--once", action="store_true", help="the first message, then exit")
    n.add_argument("--count", type=positive_int, metavar="N", help="N messages, then exit")
    p.add_argument("--timeout", type=positive, metavar="S",
                   help="give up after S s (exit 1 if fewer than asked arrived; "
                   "default: wait until interrupted)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="one JSON object per line (full floats)")
    add_bus_arguments(p)
    p.set_defaults(handler=_echo)


def _echo(args: argparse.Namespace) -> int:
    import msgspec

    from ..bus.keys import subscription_keys, typed
    from ..bus.session import open_session
    from ..ops.introspect import echo, readable
    from ..services.signals import stop_on_signals

    count = 1 if args.once else args.count
    subscription_keys(args.key)  # a bad key expression: one `error:` line (cli.main), no bus
    if not typed(args.key):
        print(f"note: no message type is known for {args.key} (the key table: README.md); "
              "showing payload sizes", file=sys.stderr)  # fmt: skip
    n = 0
    with stop_on_signals() as stop, open_session(bus_options(args)) as session:
        for d in echo(session, args.key, stop, count=count, timeout_s=args.timeout):
            n += 1
            line = msgspec.json.encode(d.to_builtins()).decode() if args.json else readable(d)
            print(line, flush=True)  # `| head -3`: a BrokenPipeError, quiet (cli.main)
    if count is not None and n < count:
        print(f"{n} of {count} messages on {args.key} within {args.timeout:g} s", file=sys.stderr)
        return 1
    return 0


def add_topics(sub: Sub) -> None:
    p = sub.add_parser(
        "topics",
        help="the keys on the bus with their message type, count, rate and size",
        description="Listen to --key for --seconds and print every key heard: its message "
        "type (? when none is known), messages, rate (between the first and the last), mean "
        "payload size; like `ros2 topic list -v` and `ros2 topic hz` at once. Exit 1 when "
        "nothing was heard.",
    )
    p.add_argument("--key", default="lpm/**", help="key expression to listen to")
    p.add_argument("--seconds", type=positive, default=2.0, metavar="S", help="how long to listen")
    p.add_argument("--json", action="store_true", help="one JSON object per key")
    add_bus_arguments(p)
    p.set_defaults(handler=_topics)


def _topics(args: argparse.Namespace) -> int:
    import msgspec

    from ..bus.keys import subscription_keys
    from ..bus.session import open_session
    from ..ops.introspect import listen_topics, wait_connected
    from ..services.signals import stop_on_signals

    subscription_keys(args.key)  # a bad key expression: one `error:` line (cli.main), no bus
    with stop_on_signals() as stop, open_session(bus_options(args)) as session:
        connected = wait_connected(session)
        seen = listen_topics(session, args.key, args.seconds, stop)
    if args.json:
        for t in seen:
            print(msgspec.json.encode(t.to_builtins()).decode())
    elif seen:
        width = max(len(t.key) for t in seen)
        kinds = max(len(t.type or "?") for t in seen)
        print(f"{'KEY':<{width}}  {'TYPE':<{kinds}}  {'COUNT':>7}  {'HZ':>8}  {'BYTES':>7}")
        for t in seen:
            hz = f"{t.hz:.1f}" if t.hz is not None else "-"
            print(f"{t.key:<{width}}  {t.type or '?':<{kinds}}  {t.count:>7}  {hz:>8}  "
                  f"{t.mean_bytes:>7.0f}")  # fmt: skip
    if not seen:
        where = "" if connected else " (no peer or router reached: is --connect right?)"
        print(f"nothing heard on {args.key} in {args.seconds:g} s{where}", file=sys.stderr)
        return 1
    return 0
