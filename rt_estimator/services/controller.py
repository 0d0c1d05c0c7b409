"""Volume controllers on the bus: estimates and targets in, heater commands and states out.

Each pouch's estimates (``lpm/<pouch>/estimate``) and targets (``lpm/<pouch>/target``) are
received in their own threads from ring channels (never in a Zenoh callback); the
heaters are driven by :func:`.actuator.run_actuators` with the controllers as decision
sources, so the safety and the final OFF are the schedule mode's.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import zenoh

from ..bus.keys import controller_key, key
from ..bus.messages import ControlState, Estimate, MessageError, Target, Truth, decode, encode
from ..plant.actuator import Actuator
from ..plant.control import Controller
from .actuator import run_actuators

__all__ = ["ControlTrace", "Phase", "grasp_sequence", "run_control", "run_grasp", "send_target"]

log = logging.getLogger(__name__)


@dataclass
class ControlTrace:
    """What a live controller saw and did, for plots: its states, and the twin's truth if any."""

    states: list[ControlState] = field(default_factory=list)
    truth: list[tuple[int, float]] = field(default_factory=list)
    """(t_ns, true volume µL) from ``lpm/<pouch>/truth``."""


def _receive(sub, handle: Callable[[bytes], None]) -> None:
    """Hand every sample's payload to ``handle`` until the session closes."""
    for sample in sub:
        try:
            handle(sample.payload.to_bytes())
        except Exception:  # a bad message or a bug must not stop the heater's safety
            log.exception("handling a message on %s failed", sample.key_expr)


def run_control(
    session: zenoh.Session,
    controllers: Sequence[Controller],
    stop: threading.Event,
    *,
    actuator: dict | None = None,
    traces: dict[str, ControlTrace] | None = None,
) -> None:
    """Run ``controllers`` live until ``stop``: estimates and targets in, heater and state out.

    Each pouch's estimates (``lpm/<pouch>/estimate``) and targets (``lpm/<pouch>/target``)
    are received in their own threads from ring channels (never in a Zenoh callback);
    each estimate updates the controller and publishes its :class:`ControlState` on
    ``lpm/<pouch>/control``. The heaters are driven by :func:`run_actuators` with the
    controllers as decision sources, so the safety and the final OFF are the schedule
    mode's. ``traces``, if given, collects states (and truth) per pouch for a plot.
    """
    t0 = time.monotonic()

    def clock() -> float:
        return time.monotonic() - t0

    def on_estimate(c: Controller, pub, trace: ControlTrace | None) -> Callable[[bytes], None]:
        def handle(payload: bytes) -> None:
            est = decode(Estimate, payload)
            if est.pouch != c.pouch:
                raise MessageError(f"estimate of {est.pouch!r} on {c.pouch!r}'s key")
            state = c.observe(est, clock())
            pub.put(encode(state))
            if trace is not None:
                trace.states.append(state)

        return handle

    def on_target(c: Controller, pub) -> Callable[[bytes], None]:
        def handle(payload: bytes) -> None:
            try:
                target = decode(Target, payload)
                if target.pouch != c.pouch:
                    raise MessageError(f"target for {target.pouch!r} on {c.pouch!r}'s key")
                c.set_target(target.volume_ul)
            except ValueError as exc:  # MessageError is one
                log.warning("refused target: %s", exc)
                pub.put(encode(c.refused(time.time_ns(), str(exc))))
                return
            log.info(
                "%s: target %s",
                c.pouch,
                f"{target.volume_ul:g} µL" if target.volume_ul is not None else "released",
            )

        return handle

    def on_truth(trace: ControlTrace) -> Callable[[bytes], None]:
        def handle(payload: bytes) -> None:
            t = decode(Truth, payload)
            trace.truth.append((t.t_ns, t.volume_ul))

        return handle

    ring = zenoh.handlers.RingChannel
    jobs = []
    for c in controllers:
        pub = session.declare_publisher(key(c.pouch, "control"))
        trace = traces.setdefault(c.pouch, ControlTrace()) if traces is not None else None
        jobs.append(
            (
                session.declare_subscriber(key(c.pouch, "estimate"), ring(16)),
                on_estimate(c, pub, trace),
            )
        )
        jobs.append(
            (session.declare_subscriber(key(c.pouch, "target"), ring(16)), on_target(c, pub))
        )
        if trace is not None:
            jobs.append(
                (session.declare_subscriber(key(c.pouch, "truth"), ring(256)), on_truth(trace))
            )
    for sub, handle in jobs:
        threading.Thread(target=_receive, args=(sub, handle), daemon=True).start()
    # One token per pouch (`rt-estimator status` lists them), once its subscriptions are in.
    tokens = [session.liveliness().declare_token(controller_key(c.pouch)) for c in controllers]
    actuators = [
        Actuator(c.pouch, c, t0_ns=time.time_ns(), **(actuator or {})) for c in controllers
    ]
    try:
        run_actuators(session, actuators, stop, clock)
    finally:
        for token in tokens:
            with contextlib.suppress(zenoh.ZError):
                token.undeclare()


class Phase(NamedTuple):
    """A stretch of a grasp: ``close``, ``hold`` or ``release``, in wall-clock ns."""

    name: str
    start_ns: int
    end_ns: int


def grasp_sequence(
    controllers: Sequence[Controller],
    target_ul: float,
    stop: threading.Event,
    *,
    hold_s: float,
    close_timeout_s: float = 90.0,
    release_s: float = 15.0,
    tolerance: float = 0.10,
) -> list[Phase]:
    """Close every finger on ``target_ul``, hold ``hold_s``, release; then set ``stop``.

    The hold starts when every finger has finished its ramp and its predicted volume is
    within ``tolerance`` of the target (or after ``close_timeout_s``, with a warning):
    the object is gripped when both fingers are there, not when the command was given.
    """
    phases: list[Phase] = []

    def closed() -> bool:
        states = [c.state for c in controllers]
        return all(
            s is not None
            and s.status == "tracking"
            and s.reference_ul == target_ul
            and abs(s.error_ul) <= tolerance * target_ul
            for s in states
        )

    try:
        for c in controllers:
            c.set_target(target_ul)
        start = time.time_ns()
        deadline = time.monotonic() + close_timeout_s
        while not closed() and time.monotonic() < deadline and not stop.wait(0.1):
            pass
        if stop.is_set():
            return phases
        if not closed():
            log.warning(
                "the fingers did not reach %g µL in %g s: holding anyway",
                target_ul,
                close_timeout_s,
            )
        phases.append(Phase("close", start, start := time.time_ns()))
        if stop.wait(hold_s):
            return phases
        phases.append(Phase("hold", start, start := time.time_ns()))
        for c in controllers:
            c.set_target(None)
        stop.wait(release_s)
        phases.append(Phase("release", start, time.time_ns()))
        return phases
    finally:
        stop.set()


def send_target(session: zenoh.Session, pouch: str, volume_ul: float | None,
                wait_s: float = 3.0) -> str | None:  # fmt: skip
    """Send one pouch's controller a Target; its answer (``refused: …`` or the state taken).

    None when no controller answered within ``wait_s`` (+ 2 s for the answer).
    """
    pub = session.declare_publisher(key(pouch, "target"))
    answers = session.declare_subscriber(key(pouch, "control"), zenoh.handlers.RingChannel(64))
    deadline = time.monotonic() + wait_s
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.05)
    sent = time.time_ns()
    pub.put(encode(Target(pouch=pouch, t_ns=sent, volume_ul=volume_ul)))
    while time.monotonic() < deadline + 2.0:
        sample = answers.try_recv()
        if sample is None:
            time.sleep(0.02)
            continue
        state = decode(ControlState, sample.payload.to_bytes())
        if state.status == "refused" and state.t_ns >= sent:
            return f"refused: {state.note}"
        if state.target_ul == volume_ul and state.status != "refused":
            target = "released" if volume_ul is None else f"{volume_ul:g} µL"
            return f"{state.status}, target {target}"
    return None


def run_grasp(
    session: zenoh.Session,
    controllers: Sequence[Controller],
    target_ul: float,
    stop: threading.Event,
    *,
    hold_s: float,
    close_timeout_s: float = 90.0,
    release_s: float = 15.0,
    actuator: dict | None = None,
) -> tuple[dict[str, ControlTrace], list[Phase]]:
    """:func:`grasp_sequence` beside :func:`run_control`: what each finger did, and the phases."""
    traces: dict[str, ControlTrace] = {}
    phases: list[Phase] = []

    def sequence() -> None:
        phases.extend(
            grasp_sequence(controllers, target_ul, stop, hold_s=hold_s,
                           close_timeout_s=close_timeout_s, release_s=release_s)
        )  # fmt: skip

    worker = threading.Thread(target=sequence, daemon=True)
    worker.start()
    run_control(session, controllers, stop, actuator=actuator, traces=traces)
    worker.join(5)
    return traces, phases
