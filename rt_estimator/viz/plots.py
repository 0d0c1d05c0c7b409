"""Pictures: a run (heater, height, volume, markers), an evaluation (the paper's Fig. 4, 5, 7),
the live demo, closed-loop control. Heights and volumes come from the markers through the
project's geometry, the twin's truth beside them when a run has it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..bus.messages import CORNERS
from ..core.geometry import heights, pouch_frame, to_local, volume
from ..plant.twin import load_runs
from ..recording.reader import read_messages

__all__ = ["Trace", "load_trace", "plot_control", "plot_evaluation", "plot_live", "plot_run"]

REST_S = 1.0
SMOOTH_FRAMES = 30


@dataclass
class Trace:
    """One pouch's run as arrays; times in seconds from the first frame."""

    pouch: str
    t_s: np.ndarray
    markers: np.ndarray
    """(T, 5, 3), NaN where occluded."""
    heater_t_s: np.ndarray
    heater: np.ndarray
    """Heater duty from each time in ``heater_t_s`` on (a step function)."""
    true_height_mm: np.ndarray | None = None
    true_volume_ul: np.ndarray | None = None
    plate_c: np.ndarray | None = None
    liquid_c: np.ndarray | None = None


def load_trace(path: str | Path, pouch: str | None = None) -> Trace:
    """The run of ``pouch`` (default: the first one found) in an ``.mcap`` or ``.npz`` file."""
    path = Path(path)
    if path.suffix == ".npz":
        runs = load_runs(path)
        pouch = pouch or next(iter(runs))
        if pouch not in runs:
            raise ValueError(f"{path}: no pouch {pouch!r} (has {', '.join(runs)})")
        r = runs[pouch]
        t = (r.t_ns - r.t_ns[0]) / 1e9
        return Trace(pouch, t, r.markers, t, r.heater, r.height_mm, r.volume_ul,
                     r.plate_c, r.liquid_c)  # fmt: skip
    if path.suffix != ".mcap":
        raise ValueError(f"{path}: expected a .mcap recording or a .npz twin run")
    return _trace_from_mcap(path, pouch)


def _trace_from_mcap(path: Path, pouch: str | None) -> Trace:
    frames, heat, truth = [], [], {}
    for topic, msg, _ in read_messages(path, f"lpm/{pouch or '*'}/*"):
        kind = topic.rsplit("/", 1)[1]
        if pouch is None and kind == "markers":
            pouch = msg.pouch
        if msg.pouch != pouch:
            continue
        if kind == "markers":
            frames.append(msg)
        elif kind == "heater":
            heat.append((msg.t_ns, (msg.duty or 1.0) if msg.on else 0.0))
        elif kind == "truth":
            truth[msg.seq] = msg
    if not frames:
        raise ValueError(f"{path}: no marker frames" + (f" of {pouch!r}" if pouch else ""))
    t0 = frames[0].t_ns
    nan3 = (np.nan,) * 3
    markers = np.array([[m if m is not None else nan3 for m in f.markers] for f in frames])
    trace = Trace(
        pouch,
        np.array([f.t_ns - t0 for f in frames]) / 1e9,
        markers,
        np.array([t - t0 for t, _ in heat]) / 1e9,
        np.array([d for _, d in heat]),
    )
    if truth:
        rows = [truth.get(f.seq) for f in frames]
        for name, attr in (("true_height_mm", "height_mm"), ("true_volume_ul", "volume_ul"),
                           ("plate_c", "plate_c"), ("liquid_c", "liquid_c")):  # fmt: skip
            setattr(trace, name, np.array([getattr(r, attr) if r else np.nan for r in rows]))
    return trace


def _moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Centred mean over ``n`` frames, ignoring NaN."""
    ok = np.isfinite(x)
    k = np.ones(n)
    total = np.convolve(np.where(ok, x, 0.0), k, "same")
    count = np.convolve(ok.astype(float), k, "same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return total / count


def _robust_limits(y: np.ndarray) -> tuple[float, float]:
    lo, hi = np.nanpercentile(y, [0.5, 99.5])
    pad = 0.15 * (hi - lo) or 1.0
    return float(lo - pad), float(hi + pad)


def plot_run(path: str | Path, out: str | Path, pouch: str | None = None) -> Path:
    """Draw the run of ``pouch`` in ``path`` to the image ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = load_trace(path, pouch)
    rest = tr.t_s < tr.t_s[0] + REST_S
    clean = rest & np.all(np.isfinite(tr.markers), axis=(1, 2))
    if not clean.any():
        raise ValueError("no complete frame in the first second: cannot find the rest pose")
    h = heights(tr.markers)
    h -= np.nanmedian(h[clean])
    rot, origin = pouch_frame(tr.markers[clean])
    local = to_local(tr.markers, rot, origin)
    at_rest = np.nanmedian(local[clean], axis=0)
    local -= at_rest
    corners = list(CORNERS)
    # Draw-in along each in-plane axis: displacement towards the centre, averaged over x, y.
    inward = -(local[:, corners, :2] * np.sign(at_rest[corners, :2])).mean(axis=2)

    fig, ax = plt.subplots(5, 1, figsize=(11, 11), sharex=True, constrained_layout=True)
    ax[0].step(tr.heater_t_s, tr.heater, where="post", color="tab:red")
    ax[0].set_ylabel("heater duty")
    ax[0].set_title(f"{tr.pouch}  ({Path(path).name})")
    if tr.plate_c is not None:
        tw = ax[0].twinx()
        tw.plot(tr.t_s, tr.plate_c, color="tab:orange", lw=0.8, label="plate")
        tw.plot(tr.t_s, tr.liquid_c, color="tab:purple", lw=0.8, label="liquid")
        tw.set_ylabel("°C (truth)")
        tw.legend(loc="upper right", fontsize=8)
    n = SMOOTH_FRAMES
    mean = f"{n}-frame mean"
    smooth = _moving_mean(h, n)
    ax[1].plot(tr.t_s, h, color="0.8", lw=0.4, label="measured (markers)")
    ax[1].plot(tr.t_s, smooth, color="tab:blue", lw=0.8, label=mean)
    ax[2].plot(tr.t_s, volume(h), color="0.8", lw=0.4, label="measured (Eq. 8)")
    ax[2].plot(tr.t_s, volume(smooth), color="tab:blue", lw=0.8, label=mean)
    if tr.true_height_mm is not None:
        ax[1].plot(tr.t_s, tr.true_height_mm, color="k", lw=1.0, label="truth")
        ax[2].plot(tr.t_s, tr.true_volume_ul, color="k", lw=1.0, label="truth")
    ax[1].set_ylabel("centre height (mm)")
    ax[2].set_ylabel("volume (µL)")
    dz = np.stack([_moving_mean(local[:, m, 2], n) for m in range(5)], axis=1)
    draw = np.stack([_moving_mean(inward[:, i], n) for i in range(4)], axis=1)
    for m in range(5):
        ax[3].plot(tr.t_s, dz[:, m], lw=0.7, label=f"marker {m}")
    for i, m in enumerate(CORNERS):
        ax[4].plot(tr.t_s, draw[:, i], lw=0.7, label=f"marker {m}")
    ax[3].set_ylabel(f"Δz, pouch frame (mm)\n{mean}")
    ax[4].set_ylabel(f"corner draw-in (mm)\n{mean}")
    ax[4].set_xlabel("time (s)")
    for a, y in ((ax[1], h), (ax[2], volume(h)), (ax[3], dz), (ax[4], draw)):
        a.set_ylim(*_robust_limits(y))  # label swaps throw markers ~20 mm: keep them off-scale
        a.legend(loc="upper right", fontsize=8, ncol=5)
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


# --- evaluation figures (like the paper's Fig. 4, 5 and 7) ----------------------------------

AXES = "xyz"
WINDOW_S = 120.0
"""Figures 4 and 5 show this much of the longest segment, around its largest inflation."""
_COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:purple")


def plot_evaluation(report, trace, out_dir: str | Path) -> list[Path]:
    """Fig. 4-, 5- and 7-like PNGs of an evaluation (``offline.evaluation.evaluate``)."""
    import matplotlib

    matplotlib.use("Agg")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    k = _plot_horizon([h.seconds for h in report.horizons])
    paths = []
    if trace is not None and len(trace.t_s) > trace.washout + trace.horizons[k]:
        paths += [_fig4(trace, k, out_dir / "fig4_estimates.png"),
                  _fig5(trace, k, out_dir / "fig5_space.png")]  # fmt: skip
    paths.append(_fig7(report, k, out_dir / "fig7_errors.png"))
    return paths


def _plot_horizon(seconds: list[float]) -> int:
    """The first horizon of at least 0.25 s (the shortest the target counts), else the last."""
    return next((i for i, s in enumerate(seconds) if s >= 0.25), len(seconds) - 1)


def _window(trace, k: int) -> tuple[slice, slice]:
    """Rows of the predictions (t) and of their targets (t + H) in the window shown."""
    h, t = trace.horizons[k], len(trace.t_s)
    n = min(t - h - trace.washout, round(WINDOW_S * trace.fps))
    peak = int(np.nanargmax(_moving_mean(trace.measured[:, 3 * 2 + 2], SMOOTH_FRAMES)))
    a = min(max(trace.washout, peak - n // 2), t - h - n)
    return slice(a, a + n), slice(a + h, a + h + n)


def _fig4(trace, k: int, out: Path) -> Path:
    import matplotlib.pyplot as plt

    now, ahead = _window(trace, k)
    t = trace.t_s[ahead]
    fig, ax = plt.subplots(5, 3, figsize=(14, 12), sharex=True, constrained_layout=True)
    for m in range(5):
        for a in range(3):
            c = 3 * m + a
            axis = ax[m, a]
            axis.plot(t, trace.measured[ahead, c], color="0.75", lw=0.4, label="measured")
            if trace.truth is not None:
                axis.plot(t, trace.truth[ahead, c], color="k", lw=0.9, label="truth")
            for i, (name, p) in enumerate(trace.predicted.items()):
                axis.plot(t, p[now, k, c], color=_COLOURS[i % 4], lw=0.8, label=name)
            axis.set_ylim(*_robust_limits(trace.measured[ahead, c]))
            axis.set_title(f"marker {m}{' (centre)' if m == 2 else ''} {AXES[a]}", fontsize=9)
        ax[m, 0].set_ylabel("displacement (mm)")
    for a in range(3):
        ax[-1, a].set_xlabel("time (s)")
    ax[0, 0].legend(loc="upper left", fontsize=8)
    h = trace.horizons[k]
    fig.suptitle(f"{trace.name}: each frame predicted {h} frames ({h / trace.fps:.2f} s) ahead")
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _fig5(trace, k: int, out: Path) -> Path:
    import matplotlib.pyplot as plt

    now, ahead = _window(trace, k)
    ref = trace.truth if trace.truth is not None else trace.measured
    pos = (ref[ahead] + trace.rest).reshape(-1, 5, 3)
    name, p = next(iter(trace.predicted.items()))
    est = (p[now, k] + trace.rest).reshape(-1, 5, 3)
    fig = plt.figure(figsize=(15, 5), constrained_layout=True)
    label = "truth" if trace.truth is not None else "measured"
    for i, (title, rows) in enumerate((("initial state", [0]),
                                       ("states over time", range(0, len(pos), 12)),
                                       ("final state", [len(pos) - 1]))):  # fmt: skip
        axis = fig.add_subplot(1, 3, i + 1, projection="3d")
        rows = list(rows)
        # Grey (early) to blue (late), as in the paper's figure.
        shade = np.repeat(np.linspace(0.2, 1.0, len(rows)), 5)[:, None]
        colour = np.hstack([0.5 * (1 - shade), 0.5 * (1 - shade), shade])
        axis.scatter(*pos[rows].reshape(-1, 3).T, marker="o", s=18, c=colour, label=label)
        axis.scatter(*est[rows].reshape(-1, 3).T, marker="^", s=18, color="tab:red", alpha=0.6,
                     label=f"{name} estimate")  # fmt: skip
        axis.set_title(title)
        axis.set_xlabel("x (mm)")
        axis.set_ylabel("y (mm)")
        axis.set_zlabel("z (mm)")
        axis.legend(loc="upper left", fontsize=8)
    fig.suptitle(f"{trace.name}: the markers in the pouch frame (z exaggerated by the axes)")
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _fig7(report, k: int, out: Path) -> Path:
    import matplotlib.pyplot as plt

    ref = "truth" if any("truth" in r for r in report.per_segment.values()) else "measured"
    names = [n for n in report.per_segment if ref in report.per_segment[n]]
    names = [n for n in names if n != "noise floor"] + [n for n in names if n == "noise floor"]
    fig, axis = plt.subplots(figsize=(14, 5), constrained_layout=True)
    width = 0.8 / max(1, len(names))
    for i, name in enumerate(names):
        e = np.array(report.per_segment[name][ref], dtype=np.float64)[:, k, :]
        mu, sd = np.nanmean(e, axis=0), np.nanstd(e, axis=0)
        colour = "0.6" if name in ("persistence", "noise floor") else _COLOURS[i % 4]
        axis.bar(np.arange(15) + i * width, mu, width, yerr=sd, capsize=2, label=name,
                 color=colour, hatch="//" if name == "noise floor" else None)  # fmt: skip
    axis.set_xticks(np.arange(15) + 0.4 - width / 2)
    axis.set_xticklabels([f"m{m} {a}" for m in range(5) for a in AXES])
    axis.set_ylabel(f"RMSE vs {ref}, mm (mean ± std over segments)")
    h = report.horizons[k]
    axis.set_title(f"error per marker and axis, {h.frames} frames ({h.seconds:.2f} s) ahead, "
                   f"{report.segments} segments")  # fmt: skip
    axis.legend(fontsize=8)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


# --- live estimates (the demo) ------------------------------------------------------------------


def plot_live(paths, out: str | Path) -> Path:
    """Every pouch of a live recording: heater, truth, measured and predicted volume (PNG).

    The prediction for the longest horizon H is drawn at the time it is *for* (its
    frame's capture time + H), so where it meets the truth it was right H ahead.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_kind: dict[str, dict[str, list]] = {"estimate": {}, "truth": {}, "heater": {}}
    for topic, msg, _ in read_messages(paths, [f"lpm/*/{kind}" for kind in by_kind]):
        by_kind[topic.rsplit("/", 1)[1]].setdefault(msg.pouch, []).append(msg)
    est, truth, heat = by_kind.values()
    pouches = sorted(est)
    if not pouches:
        raise ValueError("no estimates in the recording: nothing to plot")
    t0 = min(min(m.t_ns for m in est[p]) for p in pouches)
    fig, axes = plt.subplots(len(pouches), 1, figsize=(11, 3.6 * len(pouches)), sharex=True,
                             squeeze=False, constrained_layout=True)  # fmt: skip
    for ax, pouch in zip(axes[:, 0], pouches, strict=True):
        e = est[pouch]
        k = len(e[-1].predictions) - 1
        ahead_s = e[-1].predictions[k].horizon_s
        t = (np.array([m.t_ns for m in e]) - t0) / 1e9
        nan = float("nan")  # a volume not known yet (null: the sign or rest pending) is a gap
        ax.plot(t, [nan if m.volume_ul is None else m.volume_ul for m in e], color="0.75", lw=0.5,
                label="measured")  # fmt: skip
        if pouch in truth:
            tt = (np.array([m.t_ns for m in truth[pouch]]) - t0) / 1e9
            ax.plot(tt, [m.volume_ul for m in truth[pouch]], color="k", lw=1.2, label="truth")
        ready = np.array([not m.flags.warming_up for m in e])
        pred = np.array([nan if m.predictions[k].volume_ul is None else m.predictions[k].volume_ul
                         for m in e])  # fmt: skip
        ax.plot(t[ready] + ahead_s, pred[ready], color="tab:red", lw=0.9,
                label=f"predicted {ahead_s:g} s ahead")  # fmt: skip
        for on, off in _on_spans(heat.get(pouch, []), e[-1].t_ns):
            ax.axvspan((on - t0) / 1e9, (off - t0) / 1e9, color="tab:orange", alpha=0.15, lw=0)
        ax.set_ylabel("volume (µL)")
        ax.set_title(f"{pouch} (orange: heater on)", fontsize=10)
        ax.legend(loc="upper left", fontsize=8)
    axes[-1, 0].set_xlabel("time (s)")
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _on_spans(commands: list, end_ns: int) -> list[tuple[int, int]]:
    """(on, off) times of the heater from its commands (heartbeats repeat the state)."""
    spans, since = [], None
    for cmd in sorted(commands, key=lambda c: c.t_ns):
        if cmd.on and since is None:
            since = cmd.t_ns
        elif not cmd.on and since is not None:
            spans.append((since, cmd.t_ns))
            since = None
    return spans + ([(since, end_ns)] if since is not None else [])


# --- closed-loop control (services.controller) ----------------------------------------------------


def plot_control(traces, out: str | Path, *, phases=(), title: str | None = None) -> Path:
    """Volume (target, reference, predicted, measured, truth) and heater duty per pouch.

    ``traces`` maps pouch → :class:`rt_estimator.services.controller.ControlTrace`; ``phases`` are
    :class:`rt_estimator.services.controller.Phase` spans (close, hold, release), shaded.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    traces = {p: t for p, t in traces.items() if t.states}
    if not traces:
        raise ValueError("no controller states to plot")
    t0 = min(t.states[0].t_ns for t in traces.values())
    fig, ax = plt.subplots(2 * len(traces), 1, figsize=(11, 4.2 * len(traces)), sharex=True,
                           gridspec_kw={"height_ratios": [3, 1] * len(traces)},
                           constrained_layout=True)  # fmt: skip
    shade = {"close": "tab:blue", "hold": "tab:green", "release": "tab:orange"}
    for i, (pouch, tr) in enumerate(traces.items()):
        vol, heat = ax[2 * i], ax[2 * i + 1]
        t = (np.array([s.t_ns for s in tr.states]) - t0) / 1e9
        names = ("target_ul", "reference_ul", "measured_ul", "predicted_ul", "duty")
        col = {k: np.array([getattr(s, k) for s in tr.states], dtype=np.float64) for k in names}
        horizon = max(s.horizon_s for s in tr.states)
        vol.plot(t, col["measured_ul"], color="0.8", lw=0.4, label="measured (markers)")
        vol.plot(t, col["predicted_ul"], color="tab:blue", lw=0.9,
                 label=f"predicted {horizon:g} s ahead" if horizon else "decided on")  # fmt: skip
        if tr.truth:
            tt, tv = np.array(tr.truth, dtype=np.float64).T
            vol.plot((tt - t0) / 1e9, tv, color="k", lw=1.1, label="truth (twin)")
        vol.step(t, col["target_ul"], where="post", color="tab:red", ls="--", label="target")
        if np.isfinite(col["reference_ul"]).any() and horizon:
            vol.plot(t, col["reference_ul"], color="tab:red", lw=0.7, ls=":", label="reference")
        vol.set_ylabel("volume (µL)")
        vol.set_ylim(*_robust_limits(np.r_[col["measured_ul"], 0.0]))
        vol.set_title(f"{pouch} ({tr.states[0].controller})", fontsize=10)
        vol.legend(loc="upper right", fontsize=8, ncol=3)
        heat.step(t, col["duty"], where="post", color="tab:red", lw=0.8)
        heat.set_ylim(-0.05, 1.05)
        heat.set_ylabel("heater duty")
        for a in (vol, heat):
            for ph in phases:
                a.axvspan((ph.start_ns - t0) / 1e9, (ph.end_ns - t0) / 1e9, alpha=0.08,
                          color=shade.get(ph.name, "0.5"), lw=0)  # fmt: skip
        for ph in phases:
            at = (ph.start_ns - t0) / 1e9
            vol.text(at, 1.0, f" {ph.name}", va="top", fontsize=8, color=shade.get(ph.name, "0.3"),
                     transform=vol.get_xaxis_transform())  # fmt: skip
    ax[-1].set_xlabel("time (s)")
    if title:
        fig.suptitle(title)
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
