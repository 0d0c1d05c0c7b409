"""Excitations for a control model: named schedules within the paper's limits, recorded with
their names, and a model that says what it was trained on and for."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from rt_estimator.bus.messages import HeaterCommand, decode
from rt_estimator.offline.training import purpose
from rt_estimator.plant.actuator import Actuator
from rt_estimator.plant.schedule import (
    EXCITATIONS,
    MAX_HEATING_S,
    DutyChirp,
    Prbs,
    RandomDuty,
    Schedule,
    ScheduleSource,
    excitation,
)


def stretches(src, until_s: float = 3000.0) -> np.ndarray:
    """(start, length, duty, cycle) of every stretch of a source up to ``until_s``."""
    t, out = 0.0, []
    while t < until_s:
        d = src.decide(t)
        if d is None:
            break
        nxt = src.next_change(t)
        out.append((t, nxt - t, d.duty, d.cycle))
        t = nxt
    return np.array(out)


@pytest.mark.parametrize("name", list(EXCITATIONS))
def test_every_excitation_is_seeded_named_and_within_the_papers_heating_limit(name):
    src = excitation(name, 1, "p")
    assert stretches(excitation(name, 1, "p"), 600).tolist() == stretches(src, 600).tolist()
    assert stretches(excitation(name, 2, "p"), 600).tolist() != stretches(src, 600).tolist()
    d = src.decide(0.0)
    assert d.source == "excitation" and d.schedule == name
    s = stretches(src)
    _, length, duty, cycle = s.T
    assert np.all((duty >= 0) & (duty <= 1)) and np.all(length > 0)
    # no run of heating longer than the paper's longest pulse (40 s) without an off stretch
    run, longest = 0.0, 0.0
    for ln, du in zip(length, duty, strict=True):
        run = run + ln if du > 0 else 0.0
        longest = max(longest, run)
    assert longest <= MAX_HEATING_S + 1e-9
    assert np.all(np.diff(cycle) >= 0) and cycle[-1] >= 3  # cycles to cut segments at


def test_random_duty_holds_partial_levels_and_prbs_two():
    duty = stretches(RandomDuty(1, "p"))[:, 2]
    assert np.mean((duty > 0) & (duty < 1)) > 0.3 and np.mean(duty == 0) > 0.15
    assert np.all((duty == 0) | (duty >= 0.55))
    prbs = stretches(Prbs(1, "p", bit_s=3.0))
    assert set(np.unique(prbs[:, 2])) == {0.0, 1.0}
    chirp = stretches(DutyChirp(1, "p"))[:, 2]
    on = chirp[chirp > 0]  # never off but for the limit's 5 s after 40 s of heating
    assert 0.15 < on.min() < 0.3 and 0.9 < on.max() <= 1.0 and len(np.unique(on)) > 20


def test_the_actuator_names_the_schedule_on_every_command():
    for src, want in ((RandomDuty(0, "p"), "random-duty"),
                      (ScheduleSource(Schedule.random(0, "p")), "paper"),
                      (ScheduleSource(Schedule.parse("3:2")), None)):  # fmt: skip
        act = Actuator("p", src)
        cmds = [c for t in np.arange(0, 20, 0.25) for c in act.poll(float(t))]
        assert cmds and {c.schedule for c in cmds} == {want}
        assert decode(HeaterCommand, __import__("msgspec").json.encode(cmds[0])).schedule == want


def test_a_model_is_for_control_when_a_fifth_of_its_frames_are_excitation():
    assert purpose({"paper": 1000}) == "estimation"
    assert purpose({"paper": 1000, "random-duty": 300}) == "control"
    assert purpose({"prbs": 10}) == "control" and purpose({}) == "estimation"
    assert purpose({"unnamed": 1000, "chirp": 100}) == "estimation"


def test_the_cli_takes_an_excitation_by_name_and_refuses_an_unknown_one():
    from rt_estimator.cli.common import schedule_of

    args = argparse.Namespace(schedule="random-duty", schedule_file=None, seed=3, pairs=10,
                              repeats=5, pause=7.5)  # fmt: skip
    assert isinstance(schedule_of(args, "p"), RandomDuty)
    args.schedule = "paper"
    assert schedule_of(args, "p").source == "schedule"
    args.schedule = "random"
    with pytest.raises(ValueError, match="one of the names paper, random-duty, prbs, chirp"):
        schedule_of(args, "p")
