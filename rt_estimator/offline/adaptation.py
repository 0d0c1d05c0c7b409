"""Learning while serving, offline: the live adaptation's own code over simulated or recorded
frames, as fast as the CPU allows (offline = live).

:func:`run_feed` turns simulated runs (:mod:`..plant.twin`, :mod:`..plant.drift`,
:mod:`..plant.variants`) into the estimator's batches, one per capture tick with every pouch
of the rig; :func:`recording_feed` does the same for an MCAP recording, message by message in
log-time order, as the daemon would have received them. Either feeds
:meth:`..estimation.adapt.Adaptation.run_offline`, or an estimator alone (a baseline served
without adaptation, on the very same frames).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import numpy as np

from ..bus.messages import HeaterCommand, MessageError, decode
from ..estimation.estimator import Estimator, Stepped
from ..estimation.intake import Rejected
from ..plant.twin import Run
from ..recording.reader import read_raw

__all__ = ["Sink", "recording_feed", "run_feed"]

Sink = Callable[[Stepped], None]
"""What sees each estimated batch (e.g. to score its predictions)."""


def run_feed(
    estimator: Estimator,
    runs: Mapping[str, Run],
    *,
    start: int = 0,
    stop: int | None = None,
    sink: Sink | None = None,
) -> Iterator[Callable[[], None]]:
    """One work item per capture tick ``start`` … ``stop`` of ``runs`` (pouch → run, of equal
    length): the heater commands in force, then every pouch's frame as one batch (a rig's
    tick). Frames a variant's capture never delivered are left out."""
    pouches = list(runs)
    rs = [runs[p] for p in pouches]
    n = min(len(r.t_ns) for r in rs)
    stop = n if stop is None else min(stop, n)
    markers = np.stack([r.markers[:n] for r in rs], axis=1)  # (T, P, 5, 3)
    t_ns = np.stack([r.t_ns[:n] for r in rs], axis=1)
    heater = np.stack([r.heater[:n] for r in rs], axis=1)
    sent = np.stack([getattr(r, "delivered", np.ones(n, dtype=bool))[:n] for r in rs], axis=1)
    changed = np.ones_like(heater, dtype=bool)
    changed[1:] = heater[1:] != heater[:-1]
    track, intake = estimator.heater, estimator.intake

    for i in range(start, stop):

        def work(i: int = i) -> None:
            for k in np.flatnonzero(changed[i]).tolist():
                track.add(pouches[k], int(t_ns[i, k]), float(heater[i, k]))
            rows = np.flatnonzero(sent[i])
            if not len(rows):
                return
            ps = pouches if len(rows) == len(pouches) else [pouches[k] for k in rows.tolist()]
            batch = intake.judge_frames(ps, [i] * len(rows), t_ns[i, rows].tolist(),
                                        markers[i, rows].tolist())  # fmt: skip
            st = estimator.step(batch)
            if sink is not None:
                sink(st)

        yield work


def recording_feed(
    estimator: Estimator, source: str | Path, *, sink: Sink | None = None
) -> Iterator[Callable[[], None]]:
    """One work item per marker message of a recording (a file or a directory), heater
    commands taken as they come, in log-time order: what the daemon received."""
    topics = ["lpm/*/markers", "lpm/rig/*/markers", "lpm/*/heater"]
    intake, track = estimator.intake, estimator.heater
    for topic, payload, _, _ in read_raw(str(source), topics):
        if topic.endswith("/heater"):
            try:
                cmd = decode(HeaterCommand, payload)
            except MessageError:
                continue
            track.add(cmd.pouch, cmd.t_ns, cmd.level)
            continue

        def work(topic: str = topic, payload: bytes = payload) -> None:
            rig = topic.startswith("lpm/rig/")
            batch = (intake.judge_rig if rig else intake.judge_one)(topic, payload)
            if isinstance(batch, Rejected):
                return
            st = estimator.step(batch)
            if sink is not None:
                sink(st)

        yield work
