"""Learning while serving in the daemon (``run --adapt``, docs/adapt.md): the background thread.

:class:`.estimation.adapt.Adaptation` does the work and decides; this module gives it a
thread and the files. Every half second the thread takes the pairs the frame path
completed into the sums; when a solve is due (``solve_s`` of frames) it fits and judges a
candidate there, off the frame path, and an adopted readout is first written as a model file
(its provenance: base and root model, pairs, window, scores), then swapped in under the
daemon's frame lock (a copy of the readout's arrays, nothing else). A restart serves the
latest file adapted from the configured model (:func:`latest_adapted`).
"""

from __future__ import annotations

import logging
import re
import threading
from pathlib import Path

from ..bus.messages import AdaptState
from ..core.model import Model, ModelError, load_model, save_model
from ..estimation.adapt import Adaptation
from ..estimation.config import AdaptConfig
from ..estimation.estimator import Estimator

__all__ = ["Learning", "adapted_dir", "latest_adapted"]

log = logging.getLogger("rt_estimator.adapt")

PULL_S = 0.5
"""Seconds between two takes of the frame path's pairs (its buffer holds far more)."""

_NAME = re.compile(r"^(?P<root>[0-9a-f]+)-(?P<gen>\d{5})-(?P<id>[0-9a-f]+)\.npz$")


def adapted_dir(config: AdaptConfig, model_path: str | Path) -> Path:
    """Where adopted readouts are kept: ``[adapt] dir``, else ``adapted/`` beside the model."""
    return Path(config.dir) if config.dir else Path(model_path).parent / "adapted"


def adapted_name(root_id: str, generation: int, model_id: str) -> str:
    return f"{root_id}-{generation:05d}-{model_id}.npz"


def latest_adapted(directory: Path, root: Model) -> tuple[Model, Path] | None:
    """The newest readout adapted from ``root`` in ``directory`` that loads and fits it
    (same reservoir, encoding and horizons), or None; files that do not are logged, skipped."""
    if not directory.is_dir():
        return None
    found = []
    for p in directory.iterdir():
        m = _NAME.match(p.name)
        if m and m["root"] == root.model_id:
            found.append((int(m["gen"]), p))
    for _, path in sorted(found, reverse=True):
        try:
            model = load_model(path)
        except (ModelError, OSError, ValueError) as exc:
            log.warning("adapted readout %s skipped: %s", path.name, exc)
            continue
        same = (
            model.spec == root.spec
            and model.encoding == root.encoding
            and model.horizons == root.horizons
            and model.w_out.shape == root.w_out.shape
        )
        if not same:
            log.warning("adapted readout %s skipped: not of model %s's reservoir", path.name,
                        root.model_id)  # fmt: skip
            continue
        return model, path
    return None


class Learning:
    """The adaptation of one daemon's estimator, in a background thread.

    ``lock`` is the daemon's frame lock: held to attach the tap (at start, after a reload)
    and for a swap, never for a solve.
    """

    def __init__(self, estimator: Estimator, config: AdaptConfig, directory: Path,
                 lock: threading.Lock, root: Model | None = None) -> None:  # fmt: skip
        self.estimator, self.config, self.dir, self.lock = estimator, config, directory, lock
        with lock:
            self.adaptation = Adaptation(estimator, config, root)
        self.error: str | None = None
        """The last failure to write an adopted readout (then it was not swapped in)."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="adapt", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(30)

    def state(self) -> AdaptState:
        return self.adaptation.state()

    def _loop(self) -> None:
        while not self._stop.wait(PULL_S):
            try:
                self.step()
            except Exception:  # a bug must not take the estimator down: said, and retried
                log.exception("adaptation step failed; serving goes on unchanged")

    def step(self) -> None:
        """Take the pairs; solve, judge and maybe swap when due (what the thread does)."""
        ad = self.adaptation
        if ad.stale:  # the daemon reloaded a model: start again from it
            with self.lock:
                ad.attach(root_from_serving=True)
            log.info("adaptation restarts from model %s", ad.root_id)
            return
        ad.pull()
        if not ad.due():
            return
        j = ad.solve()
        log.info("adaptation solve %d: %s", ad.solves, j.reason)
        if not j.adopt:
            return
        model = ad.candidate(j)
        prepared = self.estimator.prepare_readout(model)
        gen = int(model.provenance["adapted"]["generation"])
        path = self.dir / adapted_name(ad.root_id, gen, model.model_id)
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            save_model(path, model)
        except OSError as exc:  # not kept, not served: a restart could not pick it up
            self.error = f"{type(exc).__name__}: {exc.strerror or exc}"
            log.error("adopted readout not written (%s); the serving one stays", self.error)
            return
        with self.lock:
            if ad.stale:
                return
            ad.adopt(model, prepared, path.name)
        log.info("adopted readout %s (%s), kept as %s", model.model_id, j.reason, path.name)
