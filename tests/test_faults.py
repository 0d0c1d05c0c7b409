"""Faults: a killed recorder, every process restarted, a full disk (RELIABILITY.md)."""

from __future__ import annotations

import pytest

from .scenarios import (
    Rig,
    disk_full,
    recorder_kills,
)


@pytest.mark.slow
def test_kill9_of_the_daemons_recorder_loses_about_a_second_and_recording_resumes(
    sessions, hub, procs, model_file, tmp_path
):
    bus = sessions(listen=True)
    rounds, answered, sender = recorder_kills(bus, procs, hub, model_file, tmp_path, rounds=1)
    print("kill -9 of the recorder child:", rounds)
    assert all(r["lost_s"] <= 1.2 for r in rounds)
    assert all(r["gap_s"] < 10 for r in rounds)  # the daemon started a new recorder
    assert answered == list(range(len(sender.sent_at)))  # estimating never stopped


@pytest.fixture
def rig(procs, model_file, request):
    r = Rig(procs, model_file, mode=request.param)
    yield r
    r.close()


@pytest.mark.slow
@pytest.mark.parametrize(
    ("rig", "roles"),
    [("peer", ("twin", "actuator", "estimator")), ("router", ("router",))],
    indirect=["rig"],
)
def test_each_process_restarts_alone_and_estimates_resume(rig, roles):
    for role in roles:
        got = rig.restart(role)
        print(rig.mode, role, {k: round(v, 3) for k, v in got.items()})
        assert got["resume_s"] <= 2.0, (role, got)
        if role == "actuator":  # while it was gone, the twin's dead-man turned the heater off
            assert got["heater_off_s"] <= 3.5 and got["heater_back_s"] < 5.0


@pytest.mark.slow
@pytest.mark.parametrize("tiny_disk", ["1m"], indirect=True)
def test_a_full_disk_is_reported_estimating_goes_on_and_recording_resumes(
    sessions, hub, procs, model_file, tiny_disk, tmp_path
):
    print(disk_full(sessions(listen=True), procs, hub, model_file, tiny_disk, tmp_path))
