"""Pictures of a run: heater, centre height, volume and markers over time.

Reads a recording (``.mcap``, through :func:`rt_estimator.replay.read_messages`)
or a twin run file (``.npz``, :func:`rt_estimator.twin.save_runs`). The measured
height and volume come from the captured markers through the project's geometry,
with the rest value taken from the first second (a run starts at rest); the
twin's truth, when the run has it, is drawn beside them. Markers are shown in the
pouch's own frame (:func:`rt_estimator.geometry.pouch_frame`), as displacements
from rest: the centre rises, the corners are drawn in.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .geometry import heights, pouch_frame, to_local, volume
from .messages import CORNERS

__all__ = ["Trace", "load_trace", "plot_run"]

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
        from .twin import load_runs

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
    from .replay import read_messages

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
