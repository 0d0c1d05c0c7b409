"""Training: recordings → segments → streaming ridge readouts → the best model on validation.

One pass over the recordings runs every training and validation segment through the
reservoir of every *candidate* (a reservoir spec with an input encoding) into that
candidate's ridge accumulators: memory is constant in the recording length. Per
candidate, every ridge β is solved from one eigendecomposition, each output keeps the β
with the least validation error, and the candidate with the lowest validation NRMSE of
the centre height wins. The split is by segment, never by frame (:class:`Split`). Test
segments are never looked at here: ``rt-estimator train`` scores them afterwards.
"""

from __future__ import annotations

import dataclasses
import datetime
import itertools
import os
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

import msgspec
import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from ..bus.messages import CENTRE
from ..core.lowrank import Rank, factors, fit_rank, output_weights
from ..core.model import Model
from ..core.readout import (
    DEFAULT_BETAS,
    DEFAULT_HORIZONS,
    N_COORDS,
    InputEncoding,
    RidgeAccumulator,
    select_beta,
)
from ..core.reservoir import Reservoir, ReservoirSpec, input_weights
from ..core.seeds import derive_rng
from ..estimation.config import EstimatorConfig
from . import shards
from .cost import SERVING_P, Scene, measure_us, model_us, served_precision
from .grid import COST_BAND, TOLERANCE, Grid
from .segments import Segment, read_segments
from .shards import SHARD_S
from .sufficiency import DataSummary, warnings

__all__ = [
    "COST_BAND",
    "DEFAULT_BETAS",
    "TOLERANCE",
    "VARIANTS",
    "Candidate",
    "Split",
    "TooFewSegments",
    "TrainResult",
    "candidate_grid",
    "choose",
    "choose_beta",
    "format_search",
    "train",
]

ROLES = ("train", "val", "test")


_BLOCK = 10
"""Segments dealt out per shuffled block of the split."""


_CENTRE_Z = 3 * CENTRE + 2
"""Index of the centre marker's local z, the height coordinate, in a 15-block."""


class Split(msgspec.Struct, kw_only=True, frozen=True):
    """Which segments are held out: by a seeded deal of each block of ten segments.

    ``by`` is where training segments are cut: at each heater cycle, or at each heating
    (its repeats too), for a recording of too few cycles to split. Cutting at every
    heating restarts the reservoir there and never trains on a heating's first second
    (the washout), which costs accuracy on the daemon's uncut stream: a fallback only.
    """

    seed: int = 0
    test: float = 0.2
    val: float = 0.1
    by: Literal["cycle", "heating"] = "cycle"

    def __post_init__(self) -> None:
        n_test, n_val = round(_BLOCK * self.test), round(_BLOCK * self.val)
        if not (n_test >= 0 and n_val > 0 and n_test + n_val < _BLOCK):
            raise ValueError(
                f"test and validation fractions {self.test}, {self.val} must leave both "
                f"validation and training segments (in tenths)"
            )

    def role(self, segment: Segment) -> str:
        """``train``, ``val`` or ``test``: the same for a segment in every pass and process."""
        block, slot = divmod(segment.index, _BLOCK)
        order = derive_rng(self.seed, "split", Path(segment.source).name, segment.pouch, block)
        rank = int(np.argsort(order.permutation(_BLOCK))[slot])
        n_test, n_val = round(_BLOCK * self.test), round(_BLOCK * self.val)
        return "test" if rank < n_test else "val" if rank < n_test + n_val else "train"


class Candidate(NamedTuple):
    """One choice of reservoir and input encoding, scored on validation."""

    spec: ReservoirSpec
    scale_mm: float = 1.0
    heater: bool = True
    direct_input: bool = False
    heater_scale: float = 1.0
    """The heater level is divided by this before it enters the reservoir."""

    def encoding(self) -> InputEncoding:
        """The encoding, with the default rest pose (each pouch brings its own)."""
        scale = (self.scale_mm,) * N_COORDS
        if self.heater and self.heater_scale != 1.0:
            scale += (self.heater_scale,)
        return InputEncoding(rest=(0.0,) * N_COORDS, scale=scale, heater=self.heater)

    def describe(self) -> dict[str, Any]:
        return {"variant": self.spec.variant, **msgspec.to_builtins(self.spec),
                "scale_mm": self.scale_mm,
                "heater": self.heater, "heater_scale": self.heater_scale,
                "direct_input": self.direct_input}  # fmt: skip


@dataclass
class _Fit:
    candidate: Candidate
    reservoir: Reservoir
    encoding: InputEncoding
    acc: dict[str, RidgeAccumulator | None]


@dataclass
class TrainResult:
    model: Model
    """The chosen candidate's model (its metrics are filled in by the evaluation)."""
    search: list[dict[str, Any]]
    """Every candidate with its validation NRMSE of the centre height coordinate, per horizon,
    its serving cost (modelled, and measured here) and whether it was chosen."""
    segments: list[dict[str, Any]]
    """Every segment read: source, pouch, index, cycle, frames, role."""
    persistence: list[float] = dataclasses.field(default_factory=list)
    """Persistence's validation NRMSE per horizon, on the candidates' rows."""
    data: DataSummary | None = None
    """Per pouch: frames, heater cycles and heatings, by role."""
    warnings: list[str] = dataclasses.field(default_factory=list)
    """What the data or the model lacks (:func:`.sufficiency.warnings`), also in provenance."""
    chosen: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Why the chosen candidate won (:func:`choose`)."""


@dataclass
class _Tried:
    """A candidate scored on validation, kept while it may still be chosen."""

    row: dict[str, Any]
    fit: _Fit
    w_out: np.ndarray
    beta: np.ndarray
    rows: dict[str, int]
    rank: int
    pair: tuple[np.ndarray, np.ndarray] | None


def train(
    sources: Sequence[str | Path],
    candidates: Sequence[Candidate],
    *,
    horizons: Sequence[int] = DEFAULT_HORIZONS,
    washout: int = 100,
    betas: Sequence[float] = DEFAULT_BETAS,
    split: Split | None = None,
    config: EstimatorConfig | None = None,
    fps: float = 120.0,
    progress: bool = True,
    role: Callable[[Segment], str] | None = None,
    budget_s: float | None = None,
    observe: Callable[[Segment, str], None] | None = None,
    rank: Rank = 0,
    truth: bool = True,
    tolerance: float = TOLERANCE,
    measure: bool = True,
    arx: Any = None,
    shard_s: float | None = SHARD_S,
    cluster: Any = None,
) -> TrainResult:
    """Fit the readout of every candidate on the training segments; choose one on validation.

    ``role`` overrides the split (``paper-eval`` uses the paper's own). Without a
    ``budget_s`` every candidate runs in one pass over the recordings. With one, the
    search is bounded: a first pass tries the first round of candidates (one per
    variant, as :func:`candidate_grid` orders them), and each further pass takes
    as many of the next ones as the time left allows, by the cost per candidate and
    of reading measured so far. At least one candidate is always tried; the ones left
    are recorded as skipped. Only training and validation segments are run.
    ``observe(segment, role)`` sees every segment of the first pass (the ARX baseline
    fits on the same frames this way). ``rank``: a reduced-rank readout
    (:func:`..core.lowrank.fit_rank`), for every candidate, before it is scored.
    ``truth=False``: the segments ``observe`` sees carry no twin truth (the fits never
    use it; its decoding is a third of the reading). ``tolerance``: validation scores
    within it of the best are tied, and the cheapest to serve wins (:func:`choose`; 0:
    the best score alone). ``measure``: also time each candidate as served here
    (:func:`.cost.measure_us`; reported, never chosen by). ``arx``: an
    :class:`.evaluation.ArxFit` fitted on the first pass's frames, shard by shard as the
    candidates are. ``shard_s``: seconds of recording per shard window (:mod:`.shards`);
    the model depends on it, not on where the shards run. ``cluster``: a
    :class:`.distributed.Cluster` to run the passes on (the split's roles only, no
    ``observe``); without one, this process runs them. The first pass also sums
    persistence, the data per pouch and the scene costs are measured on, shard by
    shard, so a cluster's warnings and choice are one process's.
    """
    if not candidates:
        raise ValueError("no candidates to train")
    if budget_s is not None and not budget_s > 0:
        raise ValueError(f"budget must be > 0 seconds, got {budget_s}")
    if not 0 <= tolerance < 1:
        raise ValueError(f"tolerance must be in [0, 1), got {tolerance}")
    split = split or Split()
    if cluster is not None and (role is not None or observe is not None):
        raise ValueError("a cluster runs the split's roles and no observe callback")
    role = role or split.role
    horizons = tuple(int(h) for h in horizons)
    started = time.monotonic()
    n_variants = len({c.spec.variant for c in candidates})
    batch = len(candidates) if budget_s is None else n_variants
    done, passes, search, tried, first = 0, [], [], [], None
    summary = None  # the first pass's: persistence, the data per pouch, the cost's scene
    while done < len(candidates) and batch > 0:
        t_pass = time.monotonic()
        fits = [_new_fit(c) for c in candidates[done : done + batch]]
        desc = f"pass {len(passes) + 1}: {done + 1}–{done + len(fits)} of {len(candidates)}"
        seen, rests, rest_heights, counts, cost, summed = _pass(
            sources, fits, horizons, washout, config, fps, role, progress,
            observe if first is None else None, desc, split, truth,
            arx if first is None else None, shard_s, cluster, summary=first is None,
        )  # fmt: skip
        if first is None:
            first, summary = (seen, rests, rest_heights, counts), summed
        scored = []
        for fit, seconds in zip(fits, cost, strict=True):
            w_out, beta, score = choose_beta(fit.acc["train"], fit.acc["val"], betas,
                                              len(horizons))  # fmt: skip
            k, pair, reduced = 0, None, {}
            if rank:
                weights = output_weights(fit.encoding.scale, len(horizons))
                k, w_out = fit_rank(w_out, fit.acc["train"], fit.acc["val"], weights, rank)
                if k:  # scored as served: the product of the factors the model keeps
                    pair = factors(w_out, k)
                    w_out = pair[0] @ pair[1]
                reduced = {"readout_rank": k, "val_nrmse_full_rank": score.tolist()}
                score = centre_nrmse(w_out, fit.acc["val"], len(horizons))
            row = {**fit.candidate.describe(), "val_nrmse_centre_z": score.tolist(),
                   "score": float(score.mean()), "pass": len(passes) + 1,
                   "seconds": round(seconds, 3), **reduced}  # fmt: skip
            rows = {r: fit.acc[r].n_rows for r in ("train", "val")}
            scored.append(_Tried(row, fit, w_out, beta, rows, k, pair))
            search.append(row)
            fit.acc = {}  # the next pass needs the memory, not these sums
        scene = summary[2]
        _cost(scored, fps, washout, horizons, scene if measure else None)
        tried += scored
        best = min(t.row["score"] for t in tried)
        tried = [t for t in tried if t.row["score"] <= (1 + tolerance) * best]  # still choosable
        elapsed = time.monotonic() - t_pass
        passes.append({"candidates": len(fits), "seconds": round(elapsed, 3)})
        done += len(fits)
        if budget_s is not None:
            per_candidate = sum(cost) / len(cost)
            reading = max(elapsed - sum(cost), 0.0)
            left = budget_s - (time.monotonic() - started) - reading
            batch = int(left // per_candidate) if per_candidate > 0 else len(candidates)
    for c in candidates[done:]:
        search.append({**c.describe(), "skipped": "budget"})
    seen, rests, rest_heights, counts = first
    persistence, data, _ = summary
    pick, chosen = choose([t.row["score"] for t in tried],
                          [t.row["cost_model_us"] for t in tried], tolerance)  # fmt: skip
    best = tried[pick]
    best.row["chosen"] = True
    chosen["candidate"] = {k: best.row[k] for k in ("variant", "n_units", "score")}
    c, fit = best.fit.candidate, best.fit
    enc = msgspec.structs.replace(
        fit.encoding, rest=tuple(map(float, np.mean(rests, axis=0).ravel()))
    )
    frames = Counter()
    for s in seen:
        frames[s["role"]] += s["frames"]
    base = persistence.nrmse()
    scores = [r["score"] for r in search if "score" in r]
    notes = warnings(data, np.array(best.row["val_nrmse_centre_z"]), base,
                     tuple(h / fps for h in horizons),
                     bool(min(scores) >= base.mean()), min(scores),
                     float(np.mean(persistence.std_mm())))  # fmt: skip
    model = Model(
        spec=c.spec,
        w_in=fit.reservoir.w_in,
        encoding=enc,
        horizons=horizons,
        w_out=best.w_out,
        fps=fps,
        washout=washout,
        direct_input=c.direct_input,
        readout_rank=best.rank,
        readout_factors=best.pair,
        rest_height_mm=float(np.mean(rest_heights)),
        provenance={
            "recordings": [str(s) for s in sources],
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "frames": dict(frames),
            "rows": best.rows,
            "split": msgspec.to_builtins(split) if role == split.role else {"by": "caller"},
            "segments": seen,
            "intake": dict(counts),
            "beta_per_output": best.beta.tolist(),
            "search": search,
            "search_info": {
                "chosen_on": "validation segments (mean centre-height NRMSE over horizons); "
                "within the tolerance of the best, the cheapest to serve (modelled cost)",
                "tolerance": tolerance,
                "cost_band": COST_BAND,
                "chosen": chosen,
                "persistence_val_nrmse_centre_z": base.tolist(),
                "persistence_score": float(base.mean()),
                "val_target_std_mm": persistence.std_mm().tolist(),
                "candidates": len(candidates),
                "tried": done,
                "budget_s": budget_s,
                "seconds": round(time.monotonic() - started, 3),
                "passes": passes,
            },
            "data": data.to_dict(),
            "warnings": notes,
        },
    )
    return TrainResult(model, search, seen, base.tolist(), data, notes, chosen)


def _cost(tried: list[_Tried], fps: float, washout: int, horizons: tuple[int, ...],
          scene: Scene | None) -> None:  # fmt: skip
    """Each candidate's serving cost into its row: modelled, and measured on ``scene``
    (frames of the recordings) unless it is None."""
    served = []
    for t in tried:
        fit = t.fit
        m = Model(spec=fit.candidate.spec, w_in=fit.reservoir.w_in, encoding=fit.encoding,
                  horizons=horizons, w_out=t.w_out, fps=fps, washout=washout,
                  direct_input=fit.candidate.direct_input, readout_rank=t.rank,
                  readout_factors=t.pair)  # fmt: skip
        precision = served_precision(m)
        t.row.update(cost_model_us=round(model_us(m, precision), 3), cost_precision=precision)
        served.append(m)
    if scene is None:
        return
    for t, us in zip(tried, measure_us(served, scene), strict=True):
        t.row["cost_measured_us"] = round(us, 3)


def choose(
    scores: Sequence[float], costs: Sequence[float], tolerance: float = TOLERANCE
) -> tuple[int, dict[str, Any]]:
    """The candidate to keep, by validation score and serving cost, and why.

    Scores within ``tolerance`` (relative) of the best are tied; among those, costs within
    :data:`COST_BAND` of the cheapest count as equal, and the best score of them wins
    (then the earlier candidate). With ``tolerance`` 0 the best score wins outright.
    """
    best = min(range(len(scores)), key=lambda i: (scores[i], i))
    tied = [i for i, s in enumerate(scores) if s <= (1 + tolerance) * scores[best]]
    cheapest = min(costs[i] for i in tied)
    cheap = [i for i in tied if costs[i] <= (1 + COST_BAND) * cheapest]
    pick = min(cheap, key=lambda i: (scores[i], i))
    why = {"best_score": float(scores[best]), "tied": len(tied),
           "by": "validation score" if pick == best else "serving cost"}  # fmt: skip
    if pick != best:
        why |= {"behind_best": float(scores[pick] / scores[best] - 1),
                "cost_us": float(costs[pick]), "best_cost_us": float(costs[best])}  # fmt: skip
    return pick, why


def _new_fit(c: Candidate) -> _Fit:
    enc = c.encoding()
    res = Reservoir(c.spec, input_weights(c.spec, enc.n_inputs))
    return _Fit(c, res, enc, {"train": None, "val": None})


class TooFewSegments(ValueError):
    """The split left no training or no validation frames."""


def _pass(sources, fits, horizons, washout, config, fps, role, progress, observe, desc, split,
          truth, arx=None, shard_s=SHARD_S, cluster=None, summary=False):  # fmt: skip
    """One pass over the recordings: every training and validation segment through ``fits``.

    Shard by shard (:mod:`.shards`): each window's sums, merged as a fixed tree, in this
    process or on ``cluster``'s workers, to the same bits. Fills each fit's (and
    ``arx``'s) accumulators; returns the segments seen, the training pouches' rest poses
    and heights, the intake counts and the seconds spent on each fit (on a cluster, its
    workers' seconds over their number: what the budget spends), and with ``summary``
    persistence, the data per pouch and the scene (:func:`.shards.summary_of`), else
    None. The twin's truth is read only for ``observe`` (and not at all without ``truth``).
    """
    if cluster is None:
        root, counts, cost = _local_pass(sources, fits, horizons, washout, config, fps, role,
                                         progress, observe, desc, split.by, truth, arx,
                                         shard_s, summary)  # fmt: skip
    else:
        root, counts, worker_s, _ = cluster.run_pass(
            sources, [f.candidate for f in fits], horizons=horizons, washout=washout,
            split=split, config=config, fps=fps, cut=split.by, shard_s=shard_s, arx=arx,
            progress=progress, desc=desc, summary=summary,
        )  # fmt: skip
        cost = [s / cluster.n_workers for s in worker_s]
    accs = shards.accumulators(root)
    for i, fit in enumerate(fits):
        fit.acc = {r: accs.get(f"c{i}.{r}") for r in ("train", "val")}
    meta = msgspec.json.decode(root["meta"])
    if arx is not None:
        arx.acc = {(r, j): accs[f"a{j}.{r}"] for j in range(len(arx.options)) for r in
                   ("train", "val") if f"a{j}.{r}" in accs}  # fmt: skip
        arx.frames = {"train": 0, "val": 0, **meta.get("arx_frames", {})}
    seen = meta["seen"]
    rests = list(root["rests"])
    rest_heights = root["rest_heights"].tolist()
    for r in ("train", "val"):
        if not any(fit.acc[r] is not None and fit.acc[r].n_rows for fit in fits):
            pending = counts.get("sign_pending", 0)
            why = (
                (
                    f"; {pending} frames had no height sign yet: no heating from rest moved a "
                    "pouch (a dead or unplugged heater? `rt-estimator commission` finds it; or "
                    "state the sign: orientation in the config)"
                )
                if pending
                else ""
            )
            raise TooFewSegments(
                f"no {r} frames: {len(seen)} segments read "
                f"({dict(Counter(s['role'] for s in seen))}); "
                f"record longer, add recordings or change the split{why}"
            )
    summed = shards.summary_of(root, horizons, washout, fps) if summary else None
    return seen, rests, rest_heights, counts, cost, summed


def _local_pass(sources, fits, horizons, washout, config, fps, role, progress, observe, desc, cut,
                truth, arx, shard_s, summary):  # fmt: skip
    """This process's pass: each source read once, its segments summed window by window."""
    counts: Counter = Counter()
    cost: dict[int, float] = {}
    runners = {i: shards.Runner(f.reservoir, f.encoding, f.candidate.direct_input)
               for i, f in enumerate(fits)}  # fmt: skip
    roots = shards.DyadicTree(len(sources), shards.merge_sums)
    with (threadpool_limits(_blas_threads(), user_api="blas"),
          tqdm(unit="frame", unit_scale=True, disable=not progress, desc=desc) as bar):  # fmt: skip
        for s, src in enumerate(sources):
            sums = shards.WindowSums(str(src), shards.plan_windows(src, shard_s, fps), runners,
                                     horizons, washout, arx=arx, cost=cost,
                                     fps=fps if summary else None)  # fmt: skip
            read = read_segments(src, config=config, fps=fps, counts=counts, cut=cut,
                                 truth=truth and observe is not None)  # fmt: skip
            for seg in _read_ahead(read):
                r = role(seg)
                if observe is not None:
                    observe(seg, r)
                sums.add(seg, r)
                bar.update(len(seg))
            (root,) = sums.finish().values()
            roots.add(0, s, root)
    return roots.root(), counts, [cost.get(i, 0.0) for i in range(len(fits))]


def _blas_threads() -> int:
    """BLAS threads for a pass: every core but the one the reading thread keeps busy.

    On two cores one BLAS thread beside the reader beats two that the reader
    preempts (OpenBLAS threads spin while they wait for each other).
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, (cores or 1) - 1)


_READ_AHEAD = 4
"""Segments read ahead of the one being fitted."""


def _read_ahead(items: Iterable[Any], depth: int = _READ_AHEAD) -> Iterator[Any]:
    """``items`` in order, produced by a thread ``depth`` ahead of the consumer.

    Reading a recording (MCAP, JSON, the intake) is Python and holds the GIL; the
    reservoir kernels and the ridge sums (Numba, BLAS) release it. With the reading in
    its own thread the two overlap (on free cores a pass costs the larger, not the sum,
    of reading and fitting: ``bench/bench_train_pass.py``); the segments,
    and so every sum, are the same and in the same order. An error in the reading is
    raised here, at the item where it happened; leaving early stops the thread.
    """
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put((None, item)):
                    return
        except BaseException as exc:  # handed to the consumer, raised there
            put((exc, None))
            return
        put((None, done))

    thread = threading.Thread(target=produce, name="read-ahead", daemon=True)
    thread.start()
    try:
        while True:
            exc, item = q.get()
            if exc is not None:
                raise exc
            if item is done:
                return
            yield item
    finally:
        stop.set()
        thread.join()


def choose_beta(
    train_acc: RidgeAccumulator, val_acc: RidgeAccumulator, betas: Sequence[float], n_h: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """W_out with each output's β chosen on validation, those β, and the validation NRMSE of
    the centre marker's height coordinate per horizon (outputs are independent columns of a
    ridge readout, so each keeps its own β: :func:`..core.readout.select_beta`)."""
    w_out, beta, nrmse = select_beta(train_acc, val_acc, betas)
    return w_out, beta, nrmse.reshape(n_h, N_COORDS)[:, _CENTRE_Z]


def centre_nrmse(w_out: np.ndarray, val_acc: RidgeAccumulator, n_h: int) -> np.ndarray:
    """The validation NRMSE of the centre marker's height coordinate per horizon, from the sums."""
    sse = val_acc.errors(w_out)
    nrmse = np.sqrt(sse / val_acc.n_rows / np.maximum(val_acc.target_var, 1e-300))
    return nrmse.reshape(n_h, N_COORDS)[:, _CENTRE_Z]


VARIANTS = ("physres", "esn", "leaky-physres")
"""Every reservoir variant, in the order ``--variant all`` tries them."""


VARIANT_FIELDS = {
    "physres": ("alpha", "lam"),
    "esn": ("leak", "spectral_radius", "input_scaling", "degree", "bias"),
    "leaky-physres": ("alpha", "lam", "leak"),
}
"""The spec fields each variant reads (besides n_units and tau): only these multiply its grid."""


_ENCODING = ("scale_mm", "heater", "heater_scale", "direct_input")


MAX_CANDIDATES, MAX_BUDGETED = 32, 512
"""Grid sizes allowed without a time budget (each costs a training pass) and with one."""


def candidate_grid(grid: Grid, budgeted: bool = False) -> list[Candidate]:
    """Every combination of the grid's values, per variant (each variant's own fields only).

    Order: the first combination of each variant (all first values), then the rest of
    each grid in a seeded shuffle, the variants taking turns, so that a time budget
    samples every variant's grid evenly. At most :data:`MAX_CANDIDATES` (each costs a
    training pass), or :data:`MAX_BUDGETED` when the search is ``budgeted``.
    """
    names = VARIANTS if grid.variant.strip() == "all" else [
        v.strip() for v in grid.variant.split(",")
    ]  # fmt: skip
    for v in names:
        if v not in VARIANTS:
            raise ValueError(f"unknown variant {v!r}: one of {', '.join(VARIANTS)} or all")
    names = list(dict.fromkeys(names))
    flags = {"n_units": (grid.units, int), "tau": (grid.tau, int),
             "alpha": (grid.alpha, float), "lam": (grid.lam, int), "leak": (grid.leak, float),
             "spectral_radius": (grid.spectral_radius, float),
             "input_scaling": (grid.input_scaling, float), "degree": (grid.degree, int),
             "bias": (grid.bias, float), "scale_mm": (grid.scale, float),
             "heater": (grid.heater, bool), "heater_scale": (grid.heater_scale, float),
             "direct_input": (grid.direct_input, bool)}  # fmt: skip
    per_variant = []
    for v in names:
        keys = ["n_units", "tau", *VARIANT_FIELDS[v], *_ENCODING]
        values = {k: _values(flags[k][0], flags[k][1], v) for k in keys}
        combos = list(itertools.product(*values.values()))
        order = [0, *(1 + np.random.default_rng([grid.seed, len(per_variant)])
                      .permutation(len(combos) - 1))]  # fmt: skip
        out = []
        for i in order:
            kw = dict(zip(values, combos[i], strict=True))
            enc = {k: kw.pop(k) for k in _ENCODING}
            out.append(Candidate(ReservoirSpec(variant=v, seed=grid.seed, **kw), **enc))
        per_variant.append(out)
    cands = [c for row in itertools.zip_longest(*per_variant) for c in row if c is not None]
    limit = MAX_BUDGETED if budgeted else MAX_CANDIDATES
    if len(cands) > limit:
        raise ValueError(
            f"{len(cands)} candidates: at most {MAX_CANDIDATES} (each costs a training pass), "
            f"or {MAX_BUDGETED} with a time budget"
        )
    return cands


def _values(text: str, kind: type, variant: str) -> list:
    """The values of a flag for ``variant``: ``a,b`` for all, or ``esn:a,b/c`` per variant."""
    chosen = None
    for group in str(text).split("/"):
        name, sep, vals = group.rpartition(":")
        if sep and name.strip() == variant:
            chosen = vals
            break
        if not sep and chosen is None:
            chosen = group
    if chosen is None:
        raise ValueError(f"{text!r} gives no value for {variant}")
    out = []
    for v in chosen.split(","):
        v = v.strip().lower()
        out.append({"on": True, "off": False}[v] if kind is bool else kind(v))
    return out


_DESCRIBE = ("n_units", "scale_mm", "heater", "heater_scale", "direct_input", "leak",
             "spectral_radius", "input_scaling", "degree", "alpha", "lam", "tau",
             "readout_rank")  # fmt: skip


def _describe(row: dict) -> str:
    """A candidate in one line: its variant, then what differs from the spec's defaults."""
    short = {"n_units": "N", "scale_mm": "scale", "heater_scale": "heater/",
             "spectral_radius": "rho", "input_scaling": "s_in", "readout_rank": "rank"}  # fmt: skip
    skip = {"heater": True, "direct_input": False, "alpha": 1.0, "lam": 1, "tau": 1}
    if row["variant"] != "esn":
        skip |= {"spectral_radius": 0.9, "input_scaling": 0.1, "degree": 10}
    if row["variant"] == "physres":
        skip["leak"] = row.get("leak")
    parts = [row["variant"]]
    for k in _DESCRIBE:
        if k in row and skip.get(k, object()) != row[k]:
            v = row[k]
            parts.append(f"{short.get(k, k)}={v:.4g}" if isinstance(v, float) else
                         f"{short.get(k, k)}={v}")  # fmt: skip
    return " ".join(parts)


def format_search(result: TrainResult, arx_score: float | None = None) -> str:
    """What ``train`` prints before the test table: the data per pouch, every candidate's
    validation score beside persistence's (and ARX's) and its serving cost, and what was
    chosen, and why."""
    info = result.model.provenance["search_info"]
    base = info["persistence_score"]
    d = result.data
    n, minutes = len(d.pouches), sum(d.minutes().values())
    heatings = sum(sum(v["heatings"].values()) for v in d.to_dict().values())
    also = f", ARX {arx_score:.4f}" if arx_score is not None else ""
    lines = [
        f"data: {n} pouch{'es' * (n != 1)}, {minutes:.1f} min of frames, "
        f"{sum(d.cycles().values())} heater cycles, {heatings} heatings",
        d.table(),
        "candidates: validation NRMSE of the centre marker's height coordinate, mean over the "
        "horizons (RMSE over the spread of the validation targets, "
        f"{np.mean(info['val_target_std_mm']):.2f} mm: above 1 is worse than their mean); on "
        f"the same frames persistence {base:.4f}{also}; serving cost in µs per pouch-frame at "
        f"P = {SERVING_P}, one thread (modelled: what the choice uses; measured: here, now)",
        f"{info['tried']} of {info['candidates']} tried in {info['seconds']:.0f} s; within "
        f"{info['tolerance']:.0%} of the best score, the cheapest to serve wins",
        f"  {'':2}{'score':>7}{'×pers':>7}{'µs model':>10}{'measured':>10}  candidate",
    ]
    rows = sorted((r for r in result.search if "score" in r), key=lambda r: r["score"])
    for r in rows:
        measured = r.get("cost_measured_us", float("nan"))
        lines.append(
            f"  {'*' if r.get('chosen') else '':2}{r['score']:7.4f}{r['score'] / base:7.2f}"
            f"{r['cost_model_us']:10.2f}{measured:10.2f}  {_describe(r)}"
        )
    skipped = sum("skipped" in r for r in result.search)
    if skipped:
        lines.append(f"  ({skipped} not tried: out of time; --budget gives more)")
    win, best = next(r for r in rows if r.get("chosen")), rows[0]
    if win is best:
        lines.append(f"chosen: {_describe(win)}, the best on validation")
    else:
        us, best_us = win["cost_model_us"], best["cost_model_us"]
        lines.append(
            f"chosen: {_describe(win)}, {win['score'] / best['score'] - 1:.1%} behind the best "
            f"({best['variant']}, {best['score']:.4f}) and {best_us / us:.1f}× cheaper to serve "
            f"({us:.2f} vs {best_us:.2f} µs)"
        )
    cells = [f"{_seconds(h / result.model.fps)} {m:.4f} (×{m / p:.2f})"
             for h, m, p in zip(result.model.horizons, win["val_nrmse_centre_z"],
                                info["persistence_val_nrmse_centre_z"], strict=True)]  # fmt: skip
    lines.append("  per horizon, ×persistence on the same frames: " + "; ".join(cells))
    return "\n".join(lines)


def _seconds(s: float) -> str:
    return f"{s * 1e3:.0f} ms" if s < 1 else f"{s:g} s"
