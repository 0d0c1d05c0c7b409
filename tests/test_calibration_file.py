"""The calibration file across restarts, with real processes: the estimator learns each
pouch's sign from its first heating and keeps it; restarted, it serves signed heights from
the first frame; a file it cannot use is set aside (never overwritten) and said in one line."""

import json
import signal
import time

import zenoh

from rt_estimator.estimation.calibration import load_calibration

from .harness import drain, estimates, start_daemon, status_of, wait_alive, wait_for

POUCHES = ("g-L", "g-R")


def _twin(procs, hub, *, heat: bool = True):
    """The twin of two pouches, and the actuator heating them from cold (20 s on, 15 s off)."""
    pouches = [a for p in POUCHES for a in ("--pouch", p)]
    started = [procs.start("simulate", *pouches, "--connect", hub)]
    if heat:
        started.append(procs.start("actuate", *pouches, "--schedule", "20:15", "--connect", hub))
    return started


def test_signs_are_learnt_kept_and_served_from_the_first_frame_after_a_restart(
    sessions, hub, procs, model_file, tmp_path
):
    bus = sessions(listen=True)
    cal = tmp_path / "rig.calibration.json"
    d = start_daemon(procs, hub, model_file, "--calibration", str(cal))
    assert wait_alive(bus, timeout=120)  # a clean checkout compiles the kernels first
    ests = bus.declare_subscriber("lpm/*/estimate", zenoh.handlers.FifoChannel(50_000))
    children = _twin(procs, hub)
    # the twin answers its heater after 5–12 s: the first heating decides both signs
    decided = lambda: status_of(bus).calibration.sources.get("heating") == 2  # noqa: E731
    assert wait_for(decided, timeout=40, interval=0.5)
    state = status_of(bus).calibration
    assert not state.pending and state.file == cal.name
    for p in reversed(children):
        procs.stop(p)
    first = estimates(drain(ests))
    assert any(e.height_mm is None and e.flags.orientation_pending for e in first)
    assert all((e.height_mm is None) == e.flags.orientation_pending for e in first)
    assert procs.stop(d, signal.SIGTERM) == 0
    kept = load_calibration(cal, "est")
    assert set(kept.pouches) == set(POUCHES)
    assert {c.decided_by for c in kept.pouches.values()} == {"heating"}

    # restarted, the twin at rest and no heating: the file gives every sign from the first frame
    d = start_daemon(procs, hub, model_file, "--calibration", str(cal))
    assert wait_alive(bus, timeout=120)  # a clean checkout compiles the kernels first
    drain(ests)
    children = _twin(procs, hub, heat=False)
    time.sleep(5)
    assert status_of(bus).calibration.sources.get("file") == 2
    for p in reversed(children):
        procs.stop(p)
    served = estimates(drain(ests))
    assert {e.pouch for e in served} == set(POUCHES)
    assert not any(e.flags.orientation_pending or e.flags.rest_pending for e in served)
    assert all(e.height_mm is not None for e in served)
    for pouch in POUCHES:  # at rest: zero within the capture noise
        h = [e.height_mm for e in served if e.pouch == pouch]
        assert abs(sum(h) / len(h)) < 0.1
    assert procs.stop(d, signal.SIGTERM) == 0


def test_a_file_it_cannot_use_is_set_aside_and_every_pouch_learnt(
    sessions, hub, procs, model_file, tmp_path
):
    bus = sessions(listen=True)
    cal = tmp_path / "rig.calibration.json"
    cal.write_text('{"format": "rt-estimator calibration", "version": 1, "name": "est", ')
    d = start_daemon(procs, hub, model_file, "--calibration", str(cal))
    assert wait_alive(bus, timeout=120)  # a clean checkout compiles the kernels first
    state = status_of(bus).calibration
    assert state.error and "\n" not in state.error and cal.name in state.error
    children = _twin(procs, hub)
    decided = lambda: status_of(bus).calibration.sources.get("heating") == 2  # noqa: E731
    assert wait_for(decided, timeout=40, interval=0.5)
    for p in reversed(children):
        procs.stop(p)
    assert procs.stop(d, signal.SIGTERM) == 0
    rejected = cal.with_name(cal.name + ".rejected")
    assert rejected.read_text().endswith('"name": "est", ')  # what was there, untouched
    assert set(json.loads(cal.read_text())["pouches"]) == set(POUCHES)
