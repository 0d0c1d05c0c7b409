"""Offline runs of the twin, recorded as the live system would record them.

:func:`record_offline` drives each pouch with the commands its actuator would publish
(schedule or any decision source, heartbeats and safety included) and writes markers,
heater (and truth) on their keys, log time = capture time, as fast as the CPU allows;
:func:`record_variant` does the same for a plant variant (:mod:`..plant.variants`). Both
take a heater wiring (:class:`..plant.wiring.Wiring`): the commands are recorded on their
keys as the actuator sent them, and each pouch is heated by whatever its wiring says. With a
``drawing`` (the recorder's, :func:`..services.recorder.foxglove_drawing`), the file gets
the Foxglove 3D channels a live recording of the same run would.
"""

from __future__ import annotations

import time
from pathlib import Path

import msgspec
import numpy as np

from ..bus.keys import key
from ..bus.messages import HeaterCommand, encode
from ..ops.progress import Progress
from ..plant.actuator import Actuator
from ..plant.capture_model import CaptureParams, marker_frame
from ..plant.drift import DRIFTS, Drift, simulate_drifting
from ..plant.schedule import DecisionSource, Schedule, ScheduleSource
from ..plant.twin import Run, draw_pouch, save_runs, simulate_offline, truth_message
from ..plant.variants import VARIANTS, Variant, VariantRun, simulate_variant
from ..plant.wiring import Wiring
from ..recording.writer import Drawing, RecordingWriter

__all__ = ["record_offline", "record_variant"]


def _commands(actuator: Actuator, duration_s: float) -> list[HeaterCommand]:
    """What the actuator would publish over ``duration_s``, in simulated time."""
    out, t = [], 0.0
    while t < duration_s and not actuator.finished:
        out += actuator.poll(t)
        t = actuator.next_due(t)
    return [*out, actuator.stop(min(t, duration_s))]


def _heater_inputs(
    pouches: list[str],
    schedules: dict[str, Schedule | DecisionSource] | None,
    seed: int,
    t0_ns: int,
    duration_s: float,
    capture: CaptureParams,
) -> tuple[dict[str, list[HeaterCommand]], dict[str, np.ndarray]]:
    """Each pouch's actuator commands over ``duration_s``, and the duty in force at each
    nominal frame time (the heater the simulation follows)."""
    n = round(duration_s * capture.rate_hz)
    frame_ns = t0_ns + np.round(np.arange(n) * (1e9 / capture.rate_hz)).astype(np.int64)
    cmds, heater = {}, {}
    for p in pouches:
        sched = (schedules or {}).get(p) or Schedule.random(seed, p)
        source = ScheduleSource(sched) if isinstance(sched, Schedule) else sched
        cmds[p] = _commands(Actuator(p, source, t0_ns=t0_ns), duration_s)
        t_cmd = np.array([c.t_ns for c in cmds[p]])
        duty = np.array([c.duty if c.on else 0.0 for c in cmds[p]])
        heater[p] = duty[np.searchsorted(t_cmd, frame_ns, side="right") - 1]
    return cmds, heater


def _wired(heater: dict[str, np.ndarray], wiring: Wiring | None) -> dict[str, np.ndarray]:
    """The duty heating each pouch, from the duty on each key and the wiring."""
    if wiring is None:
        return heater
    wiring.check(list(heater))
    off = np.zeros_like(next(iter(heater.values())))
    return {p: heater[d] if (d := wiring.driver(p)) else off for p in heater}


def _write(
    path: Path,
    meta: dict[str, str],
    cmds: dict[str, list[HeaterCommand]],
    runs: dict[str, Run],
    truth: bool,
    progress: Progress | None = None,
    drawing: Drawing | None = None,
) -> None:
    """Heater commands, markers (and truth) of ``runs`` in log-time order, log time = capture
    time; frames a variant's capture never delivered are not written."""
    events = []  # (log time, order, pouch, kind, index): heater first at equal times
    for p, r in runs.items():
        events += [(c.t_ns, 0, p, "heater", i) for i, c in enumerate(cmds[p])]
        sent = getattr(r, "delivered", None)
        frames = range(len(r.t_ns)) if sent is None else np.flatnonzero(sent).tolist()
        events += [(int(r.t_ns[i]), 1, p, "markers", i) for i in frames]
    events.sort()
    keys = {(p, t): key(p, t) for p in runs for t in ("heater", "markers", "truth")}
    with RecordingWriter(path, metadata=meta, drawing=drawing) as w:
        for n, (t_ns, _, p, kind, i) in enumerate(events):
            if progress is not None and progress.due():
                progress.show(f"writing {path.name}: {n} of {len(events)} events", n / len(events))
            if kind == "heater":
                w.write(keys[p, kind], encode(cmds[p][i]), t_ns)
                continue
            r = runs[p]
            w.write(keys[p, kind], encode(marker_frame(p, i, t_ns, r.markers[i])), t_ns)
            if truth:
                row = (r.height_mm[i], r.volume_ul[i], r.plate_c[i], r.liquid_c[i], r.vapour_ul[i])
                msg = truth_message(p, i, t_ns, r.true_markers[i], float(r.heater[i]),
                                    *map(float, row))  # fmt: skip
                w.write(keys[p, "truth"], encode(msg), t_ns)


def record_offline(
    path: str | Path,
    pouches: list[str],
    duration_s: float,
    *,
    seed: int = 0,
    schedules: dict[str, Schedule | DecisionSource] | None = None,
    capture: CaptureParams | None = None,
    truth: bool = True,
    t0_ns: int | None = None,
    progress: Progress | None = None,
    drawing: Drawing | None = None,
    wiring: Wiring | None = None,
    drift: Drift | str | None = None,
) -> dict[str, Run]:
    """Simulate a schedule run of ``pouches`` and record it as the live system would.

    Each pouch follows its schedule, or any decision source (e.g. random duty levels to
    train a model for control). The heater follows the commands the actuator would
    publish (heartbeats and safety included); ``.mcap`` gets markers, heater (and truth)
    on their key expressions with log time = capture time; ``.npz`` gets the arrays
    (:func:`save_runs`). ``drift``: the pouches' parameters change over the run
    (:mod:`..plant.drift`).
    """
    path = Path(path)
    if path.suffix not in (".mcap", ".npz"):
        raise ValueError(f"{path}: write a .mcap recording or a .npz of arrays")
    t0_ns = time.time_ns() if t0_ns is None else t0_ns
    capture = capture or CaptureParams()
    cmds, heater = _heater_inputs(pouches, schedules, seed, t0_ns, duration_s, capture)
    heater = _wired(heater, wiring)
    runs = {}
    for p in pouches:
        if drift is None:
            runs[p] = simulate_offline(draw_pouch(seed, p), heater[p], capture=capture,
                                       seed=seed, pouch=p, t0_ns=t0_ns)  # fmt: skip
        else:
            runs[p] = simulate_drifting(draw_pouch(seed, p), heater[p], drift, capture=capture,
                                        seed=seed, pouch=p, t0_ns=t0_ns)  # fmt: skip
        if progress is not None and progress.due():
            progress.show(f"simulated {len(runs)} of {len(pouches)} pouches")
    if path.suffix == ".npz":
        save_runs(path, runs)
        return runs
    meta = {
        "source": "twin",
        "seed": str(seed),
        "pouches": ",".join(pouches),
        "duration_s": str(duration_s),
        "capture": msgspec.json.encode(capture).decode(),
    }
    if wiring is not None and wiring.faulty:
        meta["wiring"] = msgspec.json.encode(wiring).decode()
    if drift is not None:
        d = DRIFTS[drift] if isinstance(drift, str) else drift
        meta["drift"] = msgspec.json.encode(d).decode()
    _write(path, meta, cmds, runs, truth, progress, drawing)
    return runs


def record_variant(
    path: str | Path,
    variant: Variant | str,
    pouches: list[str],
    duration_s: float,
    seed: int = 0,
    *,
    schedules: dict[str, Schedule | DecisionSource] | None = None,
    capture: CaptureParams | None = None,
    truth: bool = True,
    t0_ns: int | None = None,
    drawing: Drawing | None = None,
    wiring: Wiring | None = None,
) -> dict[str, VariantRun]:
    """Simulate ``pouches`` of ``variant`` on their schedules; record them as the live system would.

    As :func:`record_offline`: each pouch follows its schedule (default: the paper's
    random one of ``(seed, pouch)``), the heater follows the actuator's commands, and the
    MCAP file gets markers, heater and truth on their key expressions with log time =
    capture time; frames the capture dropped are not written (their sequence numbers
    are skipped, as a capture system's are).
    """
    v = VARIANTS[variant] if isinstance(variant, str) else variant
    path = Path(path)
    if path.suffix != ".mcap":
        raise ValueError(f"{path}: a variant records a .mcap file")
    t0_ns = time.time_ns() if t0_ns is None else t0_ns
    capture = capture or CaptureParams()
    cmds, heater = _heater_inputs(pouches, schedules, seed, t0_ns, duration_s, capture)
    heater = _wired(heater, wiring)
    runs = {p: simulate_variant(v, heater[p], seed=seed, pouch=p, capture=capture, t0_ns=t0_ns)
            for p in pouches}  # fmt: skip
    meta = {
        "source": "twin-variant",
        "variant": msgspec.json.encode(v).decode(),
        "seed": str(seed),
        "pouches": ",".join(pouches),
        "duration_s": str(duration_s),
        "capture": msgspec.json.encode(capture).decode(),
    }
    if wiring is not None and wiring.faulty:
        meta["wiring"] = msgspec.json.encode(wiring).decode()
    _write(path, meta, cmds, runs, truth, drawing=drawing)
    return runs
