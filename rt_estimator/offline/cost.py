"""What a model costs to serve: µs per pouch-frame, batched as the daemon serves a rig.

Two figures per model:

- **measured** (:func:`measure_us`): ``StreamingModel.update_many`` with P pouches per
  call (:data:`SERVING_P`), one thread, in the precision the daemon would serve; the
  models' calls interleaved round by round, the median call. It is this machine's
  figure, and it moves with the machine's load.
- **modelled** (:func:`model_us`): the same predicted from the model's shapes: per
  pouch-frame, a fixed part, the reservoir step per unit (by variant), the ESN's gathers
  and the readout's padded multiply-adds (by arithmetic), each times a cost per operation
  (:data:`CALIBRATION`, fitted to measurements on the reference machine by
  :func:`calibrate`: ``python -m rt_estimator.offline.cost`` measures a set of model
  shapes here and prints the fit).

``train`` chooses by the modelled figure (:func:`..training.choose`). A measurement
repeated on a shared machine can reorder two models that cost about the same (two hybrids
of one size always do), and a choice that flips between runs would make the model written
depend on the load, and differ between a single process and a cluster; the model's
shapes give the same figure on every run and machine. Both figures are printed and kept
in the model file, so a machine where the model is off shows it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..core.fma import tile_width
from ..core.model import Model
from ..core.readout import N_COORDS
from ..core.streaming import StreamingModel

__all__ = [
    "CALIBRATION",
    "SERVING_P",
    "Scene",
    "calibrate",
    "counts",
    "measure_us",
    "model_us",
    "served_precision",
]

SERVING_P = 200
"""Pouches per ``update_many`` call: a rig of 200 pouches, one frame each per tick
(issue 25's capacity runs). Per pouch-frame cost hardly changes above P ≈ 100 (the
readout's weights are read once per batch)."""


_ARITH = {"float32": "float32", "mixed": "float64", "float64": "float64"}
"""The readout's arithmetic of each served precision (StreamingModel: mixed sums in float64)."""


CALIBRATION = {
    "machine": "AMD EPYC (2 cores), numba 0.68.1, 2026-12-24, load 2–4",
    "ns": {
        "frame": 1400.0,
        "unit/physres": 4.05,
        "unit/leaky-physres": 4.15,
        "unit/esn": 4.6,
        "gather": 0.93,
        "readout/float64": 0.021,
        "readout/float32": 0.0105,
    },
}
"""Nanoseconds per operation of each kind in :func:`counts` (one pouch-frame, one thread),
fitted by :func:`calibrate` on the reference machine."""


def served_precision(model: Model) -> str:
    """The readout precision the daemon serves ``model`` in (``StreamingModel``'s "auto")."""
    return StreamingModel(model, 1).precision


def counts(model: Model, precision: str | None = None) -> dict[str, float]:
    """Operations per pouch-frame by kind, as the model is served (``precision``: its own).

    ``frame``: 1 (encode, decode, heights, the call); ``unit/<variant>``: the reservoir's
    units (the drive of its 15–16 inputs, the nonlinearity, the leak); ``gather``: the
    ESN's recurrent inputs (degree × N); ``readout/<arith>``: multiply-adds of the
    readout as the kernel runs it, padded to its register tiles (full: F × K; rank r:
    F × (r + 1) + (r + 1) × K).
    """
    precision = precision or served_precision(model)
    arith = _ARITH[precision]
    width = tile_width(np.dtype(arith))
    n, f, k = model.spec.n_units, *model.w_out.shape
    k_pad = -(-k // width) * width
    if model.readout_rank:
        m_pad = -(-(model.readout_rank + 1) // width) * width
        macs = f * m_pad + m_pad * k_pad
    else:
        macs = f * k_pad
    out = {"frame": 1.0, f"unit/{model.spec.variant}": float(n), f"readout/{arith}": float(macs)}
    if model.spec.variant == "esn":
        out["gather"] = float(model.spec.degree * n)
    return out


def model_us(model: Model, precision: str | None = None, calibration: dict | None = None) -> float:
    """µs per pouch-frame :func:`counts` predicts with ``calibration`` (default the reference's)."""
    ns = (calibration or CALIBRATION)["ns"]
    return sum(c * ns[k] for k, c in counts(model, precision).items()) / 1e3


@dataclass(frozen=True)
class Scene:
    """Frames to serve: one pouch's markers in its local frame, which every slot replays
    from its own offset (so the batch is not one frame P times)."""

    local: np.ndarray
    """(T, 5, 3) markers, local frame, mm."""
    heater: np.ndarray
    """(T,) heater level."""
    rest_local: np.ndarray
    """(15,) the pouch's rest markers."""
    rest_height_mm: float = 0.0

    @classmethod
    def synthetic(cls, frames: int = 2400, fps: float = 120.0, seed: int = 0) -> Scene:
        """A pouch heated for 10 s in every 20 that lifts its centre by up to 3 mm, with
        0.2 mm noise: inputs of a rig's size, when no recording is at hand."""
        rng = np.random.default_rng(seed)
        rest = np.zeros((5, 3))
        rest[[1, 0, 3, 4], :2] = [(-10, 10), (10, 10), (10, -10), (-10, -10)]
        rest[2, 2] = 0.5
        t = np.arange(frames) / fps
        heater = ((t % 20.0) < 10.0).astype(np.float64)
        lift = np.convolve(heater, np.ones(int(3 * fps)) / (3 * fps))[:frames] * 3.0
        local = np.broadcast_to(rest, (frames, 5, 3)).copy()
        local[:, 2, 2] += lift
        local += rng.normal(0.0, 0.2, local.shape)
        return cls(local, heater, rest.reshape(N_COORDS), 0.5)


def measure_us(
    models: Sequence[Model],
    scene: Scene | None = None,
    *,
    pouches: int = SERVING_P,
    rounds: int = 7,
    calls: int = 10,
    precision: str | None = None,
) -> list[float]:
    """Measured µs per pouch-frame of each model: ``update_many`` of ``pouches`` frames per
    call, one thread, served as the daemon would (``precision``: each model's own).

    The models' calls are interleaved round by round (a slow spell hits them all alike),
    after a warm-up; the figure is the median call over all rounds, divided by P. Calls
    are timed in this thread's CPU time: on a loaded machine a wall clock charges a call
    for the other processes that preempt it, the more the longer the call (a 3 ms call
    read 30× its cost at load 12, a 1 ms one 2×); CPU time keeps only what the
    neighbours take from the caches.
    """
    scene = scene or Scene.synthetic()
    t = len(scene.local)
    if t < 2:
        raise ValueError("a scene needs at least 2 frames")
    offsets = np.random.default_rng(0).integers(0, t, pouches)
    slots = np.arange(pouches, dtype=np.int64)
    n_calls = rounds * calls + calls  # the first `calls` warm up
    idx = (np.arange(n_calls)[:, None] + offsets) % t
    markers = np.ascontiguousarray(scene.local[idx])
    heater = np.ascontiguousarray(scene.heater[idx])
    served = []
    for m in models:
        stream = StreamingModel(m, pouches, precision or "auto", threads=1)
        stream.warm()
        rest = scene.rest_local.reshape(5, 3)
        for s in range(pouches):
            stream.reset(s, rest_height_mm=scene.rest_height_mm, rest_local=rest)
        for i in range(calls):
            stream.update_many(slots, markers[i], heater[i])
        served.append(stream)
    times = [[] for _ in models]
    clock = time.thread_time_ns  # CPU time: a call preempted meanwhile is not charged the wait
    for r in range(rounds):
        for k, stream in enumerate(served):
            for i in range(calls * (r + 1), calls * (r + 2)):
                t0 = clock()
                stream.update_many(slots, markers[i], heater[i])
                times[k].append(clock() - t0)
    return [float(np.median(ts)) / 1e3 / pouches for ts in times]


def calibrate(
    models: Sequence[Model],
    measured_us: Sequence[float],
    precisions: Sequence[str],
    machine: str = "",
) -> dict:
    """Costs per operation (ns) that fit ``measured_us`` of ``models`` served in
    ``precisions`` best, in relative error (least squares on counts / measured).

    Returns a :data:`CALIBRATION`-shaped dict, with each model's fitted and measured µs.
    The models must vary every kind (variants, N, degree, rank, arithmetic); a kind no
    model has is left out.
    """
    rows = [counts(m, p) for m, p in zip(models, precisions, strict=True)]
    kinds = sorted({k for r in rows for k in r})
    a = np.array([[r.get(k, 0.0) for k in kinds] for r in rows])
    y = np.asarray(measured_us, dtype=np.float64) * 1e3
    w = 1.0 / y
    coef, *_ = np.linalg.lstsq(a * w[:, None], y * w, rcond=None)
    fitted = a @ coef / 1e3
    return {"machine": machine, "ns": dict(zip(kinds, map(float, coef), strict=True)),
            "fit": [{"measured_us": float(m), "model_us": float(f)}
                    for m, f in zip(measured_us, fitted, strict=True)]}  # fmt: skip


def calibration_models() -> tuple[list[Model], list[str]]:
    """Models of every kind :func:`counts` has (each variant, two sizes, the ESN of two
    degrees, full and rank-11 readouts, both arithmetics), with random weights: shapes are
    what cost."""
    from ..core.readout import InputEncoding, readout_rows
    from ..core.reservoir import ReservoirSpec, input_weights

    rng = np.random.default_rng(0)
    models, precisions = [], []
    specs = [ReservoirSpec(variant=v, n_units=n) for v in ("physres", "leaky-physres", "esn")
             for n in (300, 1000)]  # fmt: skip
    specs += [ReservoirSpec(variant="esn", n_units=n, degree=30) for n in (300, 1000)]  # gathers
    for spec in specs:
        n = spec.n_units
        for rank in (0, 11):
            enc = InputEncoding(rest=(0.0,) * N_COORDS, scale=(30.0,) * N_COORDS, heater=True)
            f, k = readout_rows(n, enc.n_inputs, False), 4 * N_COORDS
            w_out = rng.normal(0, 1e-3, (f, k))
            if rank:  # a readout of that rank, as --rank leaves it
                w_out = rng.normal(0, 1e-3, (f, rank)) @ rng.normal(0, 1, (rank, k))
            m = Model(spec=spec, w_in=input_weights(spec, enc.n_inputs), encoding=enc,
                      horizons=(1, 30, 60, 120), w_out=w_out, readout_rank=rank)  # fmt: skip
            for precision in ("float64", "float32"):
                models.append(m)
                precisions.append(precision)
    return models, precisions


def _main() -> None:
    """Measure :func:`calibration_models` here (one measurement per precision, every model
    interleaved) and print the fitted :data:`CALIBRATION`, as JSON."""
    import json
    import os
    import platform

    models, precisions = calibration_models()
    measured = [0.0] * len(models)
    for p in ("float64", "float32"):
        idx = [i for i, q in enumerate(precisions) if q == p]
        for i, us in zip(idx, measure_us([models[i] for i in idx], precision=p), strict=True):
            measured[i] = us
    fit = calibrate(
        models, measured, precisions, machine=f"{platform.machine()}, {os.cpu_count()} cores"
    )
    print(json.dumps(fit, indent=1))


if __name__ == "__main__":
    _main()
