"""Honest evaluation: the causal protocol (DESIGN §6) with its baselines on the same frames.

Over each segment every model runs forward in time and predicts frame t + H from frames
≤ t; the first ``washout`` frames after each restart are left out, as the daemon flags
them. Beside every model: persistence, the ARX baseline (a ridge regression on the
recent past: a reservoir must beat it to earn its cost), and on twin data the noise
floor (truth and measurement scored against each other). Scores: NRMSE of the centre
height and of every coordinate (Eq. 9), volume errors (Eq. 10) over frames above a floor.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from tqdm import tqdm

from ..core.geometry import PouchGeometry, heights, volume
from ..core.metrics import DEFAULT_VOLUME_FLOOR_UL, abs_volume_error, nrmse, summary, volume_ape
from ..core.model import Model
from ..core.readout import DEFAULT_HORIZONS, N_COORDS, RidgeAccumulator, targets
from .segments import Segment, encode_segment, read_segments
from .training import DEFAULT_BETAS, Split, choose_beta

__all__ = [
    "Arx",
    "ArxFit",
    "Report",
    "Score",
    "SegmentTrace",
    "evaluate",
    "fit_arx",
    "format_table",
    "predict",
    "skill",
]

PERSISTENCE = "persistence"


ARX = "ARX"


NOISE_FLOOR = "noise floor"


REFERENCES = ("measured", "truth")


def predict(
    model: Model, segment: Segment, chunk_frames: int = 8192
) -> tuple[np.ndarray, np.ndarray]:
    """A model's predictions for every frame of a segment, its reservoir from x0 at the start.

    Returns displacements from the pouch's rest pose (T, n_h, 15) in its local
    frame (mm) and centre heights above its rest height (T, n_h).
    """
    u, _ = encode_segment(segment, model.encoding)
    res, n_h, t = model.reservoir, len(model.horizons), len(segment)
    states = res.new_states(1)
    x = np.empty((min(chunk_frames, max(t, 1)), res.n_units))
    y = np.empty((t, model.w_out.shape[1]))
    for a in range(0, t, chunk_frames):
        b = min(a + chunk_frames, t)
        states_ab = res.run(u[a:b], states, 0, out=x[: b - a])
        y[a:b] = model.predict(states_ab, u[a:b] if model.direct_input else None)
    disp = y.reshape(t, n_h, N_COORDS) * np.asarray(model.encoding.scale[:N_COORDS])
    local = disp + segment.calibration.rest_local.reshape(N_COORDS)
    h = heights(local.reshape(t, n_h, 5, 3)) - segment.calibration.rest_height_mm
    return disp, h


ARX_LAGS = ((10, 1), (10, 6), (10, 12))
"""(lags k, stride s) tried: the last 10 frames (83 ms), or 10 frames over 0.5 s or 1 s."""


def _arx_inputs(segment: Segment) -> np.ndarray:
    """(T, 16): coordinates from the pouch's rest pose (mm, local frame), then the heater."""
    rest = segment.calibration.rest_local.reshape(N_COORDS)
    return np.hstack([segment.local.reshape(-1, N_COORDS) - rest, segment.heater[:, None]])


def _arx_features(u: np.ndarray, lags: int, stride: int) -> np.ndarray:
    """Row t: u(t), u(t − s), …, u(t − (k − 1) s); before the first frame, the first frame."""
    t = len(u)
    out = np.empty((t, lags * u.shape[1]))
    for j in range(lags):
        back = min(j * stride, t)
        block = out[:, j * u.shape[1] : (j + 1) * u.shape[1]]
        block[back:] = u[: t - back]
        block[:back] = u[0]
    return out


@dataclass
class Arx:
    """ARX baseline: ŷ(t + H) = [u(t), u(t − s), …, u(t − (k − 1) s), 1] · W, ridge, causal.

    u is the 15 coordinates (from the pouch's rest pose, mm) and the heater. Why it is
    there: a linear model of the recent past is the cheapest predictor that can follow a
    trend, so a reservoir must beat it, not only persistence, to earn its cost.
    """

    horizons: tuple[int, ...]
    lags: int
    stride: int
    w: np.ndarray
    """(16·k + 1, 15·n_h), bias last."""
    beta: list[float]
    fitted_on: dict[str, Any]

    def predict(self, segment: Segment) -> tuple[np.ndarray, np.ndarray]:
        """As :func:`predict`: displacements (T, n_h, 15) and centre heights (T, n_h)."""
        t, n_h = len(segment), len(self.horizons)
        f = _arx_features(_arx_inputs(segment), self.lags, self.stride)
        disp = (f @ self.w[:-1] + self.w[-1]).reshape(t, n_h, N_COORDS)
        local = disp + segment.calibration.rest_local.reshape(N_COORDS)
        h = heights(local.reshape(t, n_h, 5, 3)) - segment.calibration.rest_height_mm
        return disp, h

    def describe(self) -> dict[str, Any]:
        return {"lags": self.lags, "stride": self.stride, "horizons": list(self.horizons),
                "beta_per_output": self.beta, **self.fitted_on}  # fmt: skip


class ArxFit:
    """Accumulates training and validation segments; :meth:`result` chooses (k, s) and β.

    ``add`` takes each segment with its role, so ``train`` can feed it the very frames
    its candidates see (``observe=``); the first ``washout`` frames of a segment are
    left out, as for the reservoirs.
    """

    def __init__(
        self,
        horizons: Sequence[int] = DEFAULT_HORIZONS,
        washout: int = 100,
        options: Sequence[tuple[int, int]] = ARX_LAGS,
        betas: Sequence[float] = DEFAULT_BETAS,
    ) -> None:
        self.horizons = tuple(int(h) for h in horizons)
        self.washout, self.options, self.betas = washout, list(options), betas
        self.acc: dict[tuple[str, int], RidgeAccumulator] = {}
        self.frames = {"train": 0, "val": 0}

    def add(self, segment: Segment, role: str) -> None:
        """Add a segment as ``train`` or ``val`` (any other role is ignored)."""
        if role not in self.frames:
            return
        u = _arx_inputs(segment)
        stop = len(u) - max(self.horizons)
        if stop <= self.washout:
            return
        y = targets(u[:, :N_COORDS], self.horizons, self.washout, stop)
        for i, (k, s) in enumerate(self.options):
            f = _arx_features(u, k, s)[self.washout : stop]
            acc = self.acc.get((role, i))
            if acc is None:
                acc = self.acc[role, i] = RidgeAccumulator(f.shape[1], y.shape[1])
            acc.add(f, y)
        self.frames[role] += stop - self.washout

    def result(self, **fitted_on: Any) -> Arx:
        """The option with the lowest validation NRMSE of the centre height coordinate."""
        if not all(self.frames.values()):
            raise ValueError(f"ARX needs training and validation frames, got {self.frames}")
        best = None
        for i, (k, s) in enumerate(self.options):
            w, beta, score = choose_beta(self.acc["train", i], self.acc["val", i], self.betas,
                                          len(self.horizons))  # fmt: skip
            if best is None or score.mean() < best[0]:
                best = (score.mean(), k, s, w, beta)
        score, k, s, w, beta = best
        info = {"rows": dict(self.frames), "val_score": float(score), **fitted_on}
        return Arx(self.horizons, k, s, w, beta.tolist(), info)


def fit_arx(
    sources: Sequence[str | Path],
    *,
    split: Split | None = None,
    horizons: Sequence[int] = DEFAULT_HORIZONS,
    washout: int = 100,
    config: Any = None,
    fps: float = 120.0,
) -> Arx:
    """The ARX baseline on the training and validation segments of ``sources`` (by ``split``)."""
    split = split or Split()
    fit = ArxFit(horizons, washout)
    for src in sources:
        for seg in read_segments(src, config=config, fps=fps, cut=split.by):
            fit.add(seg, split.role(seg))
    return fit.result(recordings=[str(s) for s in sources], split=msgspec.to_builtins(split))


class Score(msgspec.Struct, kw_only=True):
    """One predictor against one reference at one horizon."""

    nrmse_height: float
    nrmse_coords: list[float]
    """Per coordinate: marker 0 x, y, z, …, marker 4 z (displacements in the pouch frame).
    Against the truth, a coordinate that hardly moves (a corner's z) has a tiny variance
    and a meaningless NRMSE: see ``rmse_coords_mm``."""
    rmse_coords_mm: list[float]
    volume_ape: dict[str, float]
    """|V̂ − V| / V in % over frames with V above the floor: median, mean, … (Eq. 10)."""
    abs_volume_error_ul: dict[str, float]


class HorizonResult(msgspec.Struct, kw_only=True):
    frames: int
    seconds: float
    scored: dict[str, int]
    """Frames scored against each reference."""
    scores: dict[str, dict[str, Score]]
    """reference → predictor → score."""
    skill: dict[str, float] = {}
    """predictor → skill against the measured heights, where truth gives a floor
    (:func:`skill`)."""


class Report(msgspec.Struct, kw_only=True):
    """What ``rt-estimator evaluate`` prints and writes as JSON."""

    frames: int
    segments: int
    sources: list[str]
    pouches: list[str]
    models: dict[str, dict[str, Any]]
    washout: int
    volume_floor_ul: float
    horizons: list[HorizonResult]
    baselines: dict[str, dict[str, Any]] = {}
    """Fitted baselines beside the models (ARX): how each was fitted."""
    per_segment: dict[str, dict[str, list[list[list[float]]]]] = {}
    """predictor → reference → per segment, per horizon, RMSE per coordinate in mm (Fig. 7)."""


@dataclass
class SegmentTrace:
    """One segment's series for the figures: the longest one evaluated."""

    name: str
    t_s: np.ndarray
    measured: np.ndarray
    """(T, 15) displacements."""
    truth: np.ndarray | None
    predicted: dict[str, np.ndarray]
    """predictor → (T, n_h, 15) displacements predicted for frame t + H, at row t."""
    horizons: tuple[int, ...]
    fps: float
    rest: np.ndarray
    """(15,) the pouch's rest pose in its local frame: displacements are from here."""
    washout: int


@dataclass
class _Scores:
    """Sums and series for one (reference, horizon): every predictor on the same frames."""

    n: int = 0
    sum_y: np.ndarray = field(default_factory=lambda: np.zeros(N_COORDS))
    sum_yy: np.ndarray = field(default_factory=lambda: np.zeros(N_COORDS))
    sse: dict[str, np.ndarray] = field(default_factory=dict)
    ref_h: list[np.ndarray] = field(default_factory=list)
    pred_h: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def add(self, y: np.ndarray, y_h: np.ndarray, preds: dict[str, tuple[np.ndarray, np.ndarray]]):
        self.n += len(y)
        self.sum_y += y.sum(axis=0)
        self.sum_yy += np.square(y).sum(axis=0)
        self.ref_h.append(y_h)
        for name, (p, p_h) in preds.items():
            self.sse[name] = self.sse.get(name, 0.0) + np.square(p - y).sum(axis=0)
            self.pred_h.setdefault(name, []).append(p_h)

    def scores(self, geometry: PouchGeometry, floor_ul: float) -> dict[str, Score]:
        if not self.n:
            return {}
        var = self.sum_yy / self.n - np.square(self.sum_y / self.n)
        ref_h = np.concatenate(self.ref_h)
        v_ref = volume(ref_h, geometry)
        out = {}
        for name, sse in self.sse.items():
            p_h = np.concatenate(self.pred_h[name])
            v = volume(p_h, geometry)
            with np.errstate(divide="ignore", invalid="ignore"):
                coords = np.sqrt(sse / self.n / var)
            out[name] = Score(
                nrmse_height=float(nrmse(ref_h, p_h)),
                nrmse_coords=[float(c) for c in coords],
                rmse_coords_mm=[float(c) for c in np.sqrt(sse / self.n)],
                volume_ape=summary(volume_ape(v_ref, v, floor_ul)),
                abs_volume_error_ul=summary(abs_volume_error(v_ref, v)),
            )
        return out


def evaluate(
    models: dict[str, Model],
    segments: Iterable[Segment],
    *,
    floor_ul: float = DEFAULT_VOLUME_FLOOR_UL,
    progress: bool = True,
    trace: bool = False,
    arx: Arx | None = None,
) -> Report | tuple[Report, SegmentTrace | None]:
    """The causal protocol for ``models`` (name → model; the first sets the horizons).

    Every model (and ``arx``, if given) must predict the first model's horizons;
    all are scored on the same frames (past the longest washout), beside
    persistence. With ``trace`` also returns the longest segment's series, for the
    figures.
    """
    if not models:
        raise ValueError("no model to evaluate")
    main = next(iter(models.values()))
    horizons = main.horizons
    cols = {}
    for name, m in models.items():
        missing = set(horizons) - set(m.horizons)
        if missing:
            raise ValueError(f"{name} does not predict horizons {sorted(missing)} frames")
        cols[name] = [m.horizons.index(h) for h in horizons]
    if arx is not None:
        missing = set(horizons) - set(arx.horizons)
        if missing:
            raise ValueError(f"the ARX baseline does not predict horizons {sorted(missing)}")
        arx_cols = [arx.horizons.index(h) for h in horizons]
    washout = max(m.washout for m in models.values())
    acc = {(r, k): _Scores() for r in REFERENCES for k in range(len(horizons))}
    per_segment: dict[str, dict[str, list]] = {}
    sources, pouches, frames, n_seg = [], [], 0, 0
    best: SegmentTrace | None = None
    with tqdm(unit="frame", unit_scale=True, disable=not progress, desc="evaluate") as bar:
        for seg in segments:
            n_seg += 1
            frames += len(seg)
            if seg.source not in sources:
                sources.append(seg.source)
            if seg.pouch not in pouches:
                pouches.append(seg.pouch)
            rest = seg.calibration.rest_local.reshape(N_COORDS)
            meas = seg.local.reshape(-1, N_COORDS) - rest
            truth = None if seg.true_local is None else seg.true_local.reshape(-1, N_COORDS) - rest
            preds = {}
            for name, m in models.items():
                d, h = predict(m, seg)
                preds[name] = (d[:, cols[name]], h[:, cols[name]])
            if arx is not None:
                d, h = arx.predict(seg)
                preds[ARX] = (d[:, arx_cols], h[:, arx_cols])
            _score_segment(seg, meas, truth, preds, horizons, washout, acc, per_segment)
            if trace and (best is None or len(seg) > len(best.t_s)):
                t_s = (seg.t_ns - seg.t_ns[0]) / 1e9
                pred = {n: p[0] for n, p in preds.items()}
                best = SegmentTrace(seg.name, t_s, meas, truth, pred, horizons, main.fps, rest,
                                    washout)  # fmt: skip
            bar.update(len(seg))
    results = []
    for k, h in enumerate(horizons):
        scores = {r: acc[r, k].scores(main.geometry, floor_ul) for r in REFERENCES}
        result = HorizonResult(
            frames=h,
            seconds=h / main.fps,
            scored={r: acc[r, k].n for r in REFERENCES},
            scores={r: s for r, s in scores.items() if s},
        )
        result.skill = skill(result)
        results.append(result)
    report = Report(
        frames=frames,
        segments=n_seg,
        sources=sources,
        pouches=pouches,
        models={name: _describe(m) for name, m in models.items()},
        baselines={} if arx is None else {ARX: arx.describe()},
        washout=washout,
        volume_floor_ul=floor_ul,
        horizons=results,
        per_segment=per_segment,
    )
    return (report, best) if trace else report


def _score_segment(seg, meas, truth, preds, horizons, washout, acc, per_segment) -> None:
    """Add one segment's scored frames to the sums of every (reference, horizon).

    The noise floor is the one reference scored as a prediction of the other: the
    measurement against the truth, and the truth against the measurement.
    """
    t, true_h = len(seg), seg.true_height_mm
    refs = {"measured": (meas, seg.height_mm)}
    if true_h is not None:  # a paper-shaped data set has true heights but no true markers
        refs["truth"] = (np.full_like(meas, np.nan) if truth is None else truth, true_h)
    mine = {}
    for k, h in enumerate(horizons):
        now, ahead = slice(washout, t - h), slice(washout + h, t)
        if t - h - washout < 2:
            continue
        guesses = {name: (d[now, k], hh[now, k]) for name, (d, hh) in preds.items()}
        guesses[PERSISTENCE] = (meas[now], seg.height_mm[now])
        ok = np.isfinite(true_h[ahead]) if true_h is not None else np.ones(t - h - washout, bool)
        for r, (y_all, y_h_all) in refs.items():
            y, y_h = y_all[ahead], y_h_all[ahead]
            g = dict(guesses)
            if true_h is not None:
                other = refs["truth" if r == "measured" else "measured"]
                g[NOISE_FLOOR] = (other[0][ahead], other[1][ahead])
            acc[r, k].add(y[ok], y_h[ok], {n: (p[ok], p_h[ok]) for n, (p, p_h) in g.items()})
            if ok.sum() < 2:
                continue
            for name, (p, _) in g.items():
                e = np.sqrt(np.mean(np.square(p[ok] - y[ok]), axis=0))
                mine.setdefault((name, r), np.full((len(horizons), N_COORDS), np.nan))[k] = e
    for (name, r), e in mine.items():
        per_segment.setdefault(name, {}).setdefault(r, []).append(e.tolist())


def _describe(m: Model) -> dict[str, Any]:
    return {
        "model_id": m.model_id,
        **msgspec.to_builtins(m.spec),
        "variant": m.spec.variant,
        "n_units": m.spec.n_units,
        "scale_mm": m.encoding.scale[0],
        "heater_scale": m.encoding.heater_scale,
        "heater": m.encoding.heater,
        "direct_input": m.direct_input,
        "horizons": list(m.horizons),
    }


def skill(h: HorizonResult) -> dict[str, float]:
    """Per model and baseline, the share of what persistence leaves above the noise floor
    that it removes: (persistence − model) / (persistence − floor), against the measured
    heights. 1 is as good as a noiseless measurement allows; 0 is persistence. Empty
    without truth (no floor to measure)."""
    s = h.scores.get("measured", {})
    if NOISE_FLOOR not in s or PERSISTENCE not in s:
        return {}
    p, f = s[PERSISTENCE].nrmse_height, s[NOISE_FLOOR].nrmse_height
    if not p > f:
        return {}
    return {c: (p - v.nrmse_height) / (p - f) for c, v in s.items()
            if c not in (PERSISTENCE, NOISE_FLOOR)}  # fmt: skip


def format_table(report: Report, title: str = "") -> str:
    """The terminal table: centre-height NRMSE per horizon, ratio to persistence, volumes."""
    names = [*report.models, *report.baselines, PERSISTENCE]
    lines = [title] if title else []
    lines.append(
        f"{report.frames} frames in {report.segments} segments of {len(report.pouches)} pouches; "
        f"washout {report.washout} frames; (×p) = ratio to persistence"
    )
    for ref in REFERENCES:
        if not any(ref in h.scores for h in report.horizons):
            continue
        floor = any(NOISE_FLOOR in h.scores.get(ref, {}) for h in report.horizons)
        cols = names + [NOISE_FLOOR] * floor
        lines.append(f"centre-height NRMSE vs {ref}:")
        lines.append("  horizon         " + "".join(f"{c:>20}" for c in cols))
        for h in report.horizons:
            s = h.scores.get(ref, {})
            if not s:
                continue
            base = s[PERSISTENCE].nrmse_height
            cells = []
            for c in cols:
                v = s[c].nrmse_height if c in s else float("nan")
                ratio = f" (×{v / base:.2f})" if c != PERSISTENCE else ""
                cells.append(f"{v:.4f}{ratio}")
            lines.append(
                f"  {h.frames:>4} {h.seconds:6.3f} s  " + "".join(f"{c:>20}" for c in cells)
            )
    rows = [(h, h.skill) for h in report.horizons]
    if any(k for _, k in rows):
        lines.append("skill vs measured, (persistence − model) / (persistence − noise floor):")
        lines.append("  horizon         " + "".join(f"{c:>20}" for c in names[:-1]))
        for h, k in rows:
            cells = [f"{k[c]:.2f}" if c in k else "" for c in names[:-1]]
            lines.append(
                f"  {h.frames:>4} {h.seconds:6.3f} s  " + "".join(f"{c:>20}" for c in cells)
            )
    lines.append(
        f"volume vs measured: median |ΔV|/V above {report.volume_floor_ul:g} µL (%), "
        "median |ΔV| (µL):"
    )
    lines.append("  horizon         " + "".join(f"{c:>20}" for c in names))
    for h in report.horizons:
        s = h.scores.get("measured", {})
        cells = [
            f"{s[c].volume_ape['median']:.1f}% {s[c].abs_volume_error_ul['median']:.1f}"
            for c in names
            if c in s
        ]
        lines.append(f"  {h.frames:>4} {h.seconds:6.3f} s  " + "".join(f"{c:>20}" for c in cells))
    return "\n".join(lines)
