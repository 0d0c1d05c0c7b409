"""Volume controllers on the bus: estimates and targets in, heater commands and states out.

Each pouch's estimates (``lpm/<pouch>/estimate``) and targets (``lpm/<pouch>/target``) are
received in their own threads from ring channels (never in a Zenoh callback); the
heaters are driven by :func:`.actuator.run_actuators` with the controllers as decision
sources, so the safety and the final OFF are the schedule mode's.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import zenoh

from ..bus.keys import controller_key, key
from ..bus.messages import (
    NAME_PATTERN,
    ControlState,
    Estimate,
    HeaterCommand,
    MessageError,
    Target,
    Truth,
    decode,
    encode,
)
from ..core.geometry import volume_per_mm
from ..core.model import Model
from ..estimation.calibration import RigCalibration
from ..estimation.config import EstimatorConfig
from ..estimation.estimator import Estimator
from ..estimation.intake import Rejected
from ..plant.actuator import Actuator
from ..plant.control import CONTROLLERS, MPC, ControlConfig, Controller
from .actuator import run_actuators

__all__ = [
    "ControlTrace",
    "Phase",
    "config_for",
    "grasp_sequence",
    "make_controllers",
    "read_targets",
    "run_control",
    "run_grasp",
    "send_target",
]

log = logging.getLogger(__name__)


def config_for(pouch: str, calibration: RigCalibration | None, **overrides) -> ControlConfig:
    """A pouch's controller configuration from its calibration (largest volume, delay, gain;
    the twin's where none was measured) and the command line's ``overrides``."""
    pc = calibration.pouches.get(pouch) if calibration is not None else None
    if pc is None:
        return ControlConfig.tuned(**overrides)
    gain = None
    if pc.gain_mm_per_s is not None:
        # rise rate in µL/s: mm/s × µL per mm (the paper pouch's geometry; Eq. 7 is linear)
        gain = pc.gain_mm_per_s * volume_per_mm()
    return ControlConfig.tuned(pc.max_volume_ul, delay_s=pc.delay_s, gain_ul_per_s=gain,
                               **overrides)  # fmt: skip


def make_controllers(
    kind: str,
    targets: dict[str, float | None],
    calibration: RigCalibration | None = None,
    *,
    model: Model | None = None,
    **overrides,
) -> list[Controller]:
    """One controller of ``kind`` per pouch of ``targets`` (None: no target yet), each
    configured from its calibration (:func:`config_for`). ``mpc`` needs the ``model``.
    ValueError for a target out of a pouch's range (saying which and why)."""
    out = []
    for pouch, target in targets.items():
        config = config_for(pouch, calibration, **overrides)
        if kind == "mpc":
            if model is None:
                raise ValueError("--controller mpc needs --model (the control model)")
            out.append(MPC(pouch, config, target, planner=MPC.planner_for(model, config)))
        else:
            out.append(CONTROLLERS[kind](pouch, config, target))
    return out


def read_targets(path: Path) -> dict[str, float | None]:
    """Per-pouch targets from a file: a JSON object {"pouch": µL or null}, or lines
    ``POUCH=UL`` (``#`` starts a comment). ValueError naming the file and the line."""
    text = path.read_text()
    if text.lstrip().startswith("{"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not JSON: {exc}") from None
        items = list(data.items())
    else:
        items = []
        for n, line in enumerate(text.splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            pouch, eq, value = line.partition("=")
            if not eq:
                raise ValueError(f"{path}:{n}: expected POUCH=UL, got {line!r}")
            items.append((pouch.strip(), value.strip()))
    out: dict[str, float | None] = {}
    for pouch, value in items:
        if not re.fullmatch(NAME_PATTERN, str(pouch)):
            raise ValueError(f"{path}: {pouch!r} is not a pouch name")
        try:
            v = None if value in (None, "release") else float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: {pouch}: {value!r} is not a volume in µL") from None
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{path}: {pouch}: {value!r} is not a volume in µL")
        out[pouch] = v
    if not out:
        raise ValueError(f"{path}: no targets in it")
    return out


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


class _OwnEstimator:
    """The MPC's estimator, in the controller's process: the markers and heater commands of
    its pouches in, estimates out, and each pouch's reservoir state for the planner.

    The estimator on the bus publishes predictions, not its reservoir state (N floats a
    frame per pouch, and a model change would swap it under the controller's feet); one
    more estimator per controlled pouch costs what the daemon spends on it (docs/control.md).
    """

    def __init__(self, model: Model, config: EstimatorConfig, mpcs: dict[str, MPC]) -> None:
        self.est = Estimator(model, config)
        self.est.warm()
        self.mpcs = mpcs
        self.lock = threading.Lock()
        for pouch, c in mpcs.items():
            c.bind(self._state(pouch))
            if c.planner is not None:
                c.planner.warm()

    def _state(self, pouch: str) -> Callable[[], object | None]:
        return lambda: self.est.pouch_state(pouch)

    def frames(self, key_expr: str, payload: bytes) -> list[Estimate]:
        """Estimates of the controlled pouches in one frame (per-pouch or a rig's)."""
        with self.lock:
            if key_expr.startswith("lpm/rig/"):
                st = self.est.process_rig(key_expr, payload, time.time_ns())
                if isinstance(st, Rejected):
                    return []
                return [e for e in self.est.estimates(st) if e.pouch in self.mpcs]
            out = self.est.process(key_expr, payload, time.time_ns())
            return [out] if isinstance(out, Estimate) else []

    def heater(self, payload: bytes) -> None:
        cmd = decode(HeaterCommand, payload)
        with self.lock:
            self.est.heater.add(cmd.pouch, cmd.t_ns, cmd.level)


def _receive_samples(sub, handle: Callable[[object], None]) -> None:
    """Hand every sample to ``handle`` until the session closes."""
    for sample in sub:
        try:
            handle(sample)
        except Exception:  # a bad frame or a bug must not stop the heater's safety
            log.exception("handling a message on %s failed", sample.key_expr)


def run_control(
    session: zenoh.Session,
    controllers: Sequence[Controller],
    stop: threading.Event,
    *,
    actuator: dict | None = None,
    traces: dict[str, ControlTrace] | None = None,
    model: Model | None = None,
    estimator: EstimatorConfig | None = None,
) -> None:
    """Run ``controllers`` live until ``stop``: estimates and targets in, heater and state out.

    Each pouch's estimates (``lpm/<pouch>/estimate``) and targets (``lpm/<pouch>/target``)
    are received in their own threads from ring channels (never in a Zenoh callback);
    each estimate updates the controller and publishes its :class:`ControlState` on
    ``lpm/<pouch>/control``. The heaters are driven by :func:`run_actuators` with the
    controllers as decision sources, so the safety and the final OFF are the schedule
    mode's. ``traces``, if given, collects states (and truth) per pouch for a plot.

    An :class:`..plant.control.MPC` needs its pouch's reservoir state: its estimates come
    from an estimator of ``model`` in this process (``estimator``: its configuration),
    fed the pouch's markers (``lpm/<pouch>/markers`` and ``lpm/rig/*/markers``) and
    heater commands, not from ``lpm/<pouch>/estimate``.
    """
    t0 = time.monotonic()

    def clock() -> float:
        return time.monotonic() - t0

    mpcs = {c.pouch: c for c in controllers if isinstance(c, MPC)}
    own = None
    if mpcs:
        if model is None:
            raise ValueError("the MPC needs the control model (--model)")
        own = _OwnEstimator(model, estimator or EstimatorConfig(), mpcs)
    pubs: dict[str, zenoh.Publisher] = {}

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

    def on_frames() -> Callable:
        def handle(sample) -> None:
            for est in own.frames(str(sample.key_expr), sample.payload.to_bytes()):
                c = mpcs[est.pouch]
                state = c.observe(est, clock())
                pubs[c.pouch].put(encode(state))
                if traces is not None:
                    traces[c.pouch].states.append(state)

        return handle

    ring = zenoh.handlers.RingChannel
    jobs = []
    for c in controllers:
        pub = pubs[c.pouch] = session.declare_publisher(key(c.pouch, "control"))
        trace = traces.setdefault(c.pouch, ControlTrace()) if traces is not None else None
        if c.pouch in mpcs:
            jobs.append((session.declare_subscriber(key(c.pouch, "heater"), ring(64)),
                         own.heater))  # fmt: skip
        else:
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
    if own is not None:
        frames = on_frames()
        for expr in [key(p, "markers") for p in mpcs] + ["lpm/rig/*/markers"]:
            sub = session.declare_subscriber(expr, ring(256))
            threading.Thread(target=_receive_samples, args=(sub, frames), daemon=True).start()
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
    model: Model | None = None,
    estimator: EstimatorConfig | None = None,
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
    run_control(session, controllers, stop, actuator=actuator, traces=traces, model=model,
                estimator=estimator)  # fmt: skip
    worker.join(5)
    return traces, phases
