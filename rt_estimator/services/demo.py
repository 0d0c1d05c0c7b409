"""``rt-estimator demo`` (``make demo``): the whole system on this machine for about a minute.

Real processes on a private loopback bus (:mod:`.launch`): the estimator serving the
shipped model with recording on, the twin of a two-pouch gripper, the actuator on the
paper's random schedule (seed :data:`SEED`: both pouches inflate from about 10 s). A
status line while it runs; then everything stops in order (heaters off first, the
estimator last so its recording is complete) and a summary says how fast and how
accurate the live estimates were against the twin's truth, beside persistence.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np

from ..bus.messages import Estimate, Health, RigFrame, Truth, decode
from ..core.metrics import abs_volume_error, nrmse
from .launch import Launcher

__all__ = ["POUCHES", "SEED", "Accuracy", "accuracy", "report", "run_demo"]

POUCHES = ("gripper-L", "gripper-R")
SEED = 14
"""Seeds the pouches and the schedules; seed 14 inflates both pouches within the first 15 s."""
NAME = "demo"
STATUS_PERIOD_S = 0.5


@dataclass
class _Pouch:
    """What arrived for one pouch: frames counted, estimates and truth kept by sequence."""

    frames: int = 0
    seq: list[int] = field(default_factory=list)
    warming: list[bool] = field(default_factory=list)
    height: list[float] = field(default_factory=list)
    volume: list[float] = field(default_factory=list)
    pred_height: list[list[float]] = field(default_factory=list)
    pred_volume: list[list[float]] = field(default_factory=list)
    truth: dict[int, tuple[float, float]] = field(default_factory=dict)
    """seq → (height mm, volume µL) of the twin's truth."""


class _Live:
    """Everything the demo hears on the bus; a thread stamps estimates as they arrive."""

    def __init__(self, session, zenoh) -> None:
        ring = zenoh.handlers.RingChannel
        self._zenoh = zenoh
        self._est = session.declare_subscriber("lpm/*/estimate", ring(1 << 14))
        self._truth = session.declare_subscriber("lpm/*/truth", ring(1 << 14))
        self._frames = session.declare_subscriber("lpm/*/markers", ring(1 << 14))
        self._rigs = session.declare_subscriber("lpm/rig/*/markers", ring(1 << 12))
        self._health = session.declare_subscriber(f"lpm/@estimator/{NAME}/health", ring(1))
        self.pouches: dict[str, _Pouch] = {p: _Pouch() for p in POUCHES}
        self.latency_ns: list[int] = []
        self.window_ns: list[int] = []
        self.health: Health | None = None
        self.horizons: tuple[float, ...] = ()
        self._arrived: list[tuple[int, bytes]] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._receive, name="estimates", daemon=True).start()

    def _receive(self) -> None:
        while True:
            try:
                sample = self._est.recv()
            except self._zenoh.ZError:
                return
            t = time.time_ns()
            with self._lock:
                self._arrived.append((t, sample.payload.to_bytes()))

    def poll(self) -> None:
        """Take in what arrived since the last call (in the main thread)."""
        with self._lock:
            arrived, self._arrived = self._arrived, []
        for t, payload in arrived:
            e = decode(Estimate, payload)
            p = self.pouches.setdefault(e.pouch, _Pouch())
            p.seq.append(e.seq)
            p.warming.append(e.flags.warming_up)
            p.height.append(e.height_mm)
            p.volume.append(e.volume_ul)
            p.pred_height.append([q.height_mm for q in e.predictions])
            p.pred_volume.append([q.volume_ul for q in e.predictions])
            self.horizons = tuple(q.horizon_s for q in e.predictions)
            self.latency_ns.append(t - e.t_ns)
            self.window_ns.append(t - e.t_ns)
        while (s := self._truth.try_recv()) is not None:
            tr = decode(Truth, s.payload.to_bytes())
            self.pouches.setdefault(tr.pouch, _Pouch()).truth[tr.seq] = (tr.height_mm, tr.volume_ul)
        while (s := self._frames.try_recv()) is not None:
            self.pouches.setdefault(str(s.key_expr).split("/")[1], _Pouch()).frames += 1
        while (s := self._rigs.try_recv()) is not None:
            for pouch in decode(RigFrame, s.payload.to_bytes()).pouches:
                self.pouches.setdefault(pouch.pouch, _Pouch()).frames += 1
        if (s := self._health.try_recv()) is not None:
            self.health = decode(Health, s.payload.to_bytes())

    def frames_from_all(self) -> bool:
        return all(p.frames for p in self.pouches.values())

    def status(self, elapsed_s: float) -> str:
        """One line: counts, latency over the last window, volumes now and ahead."""
        window, self.window_ns = self.window_ns, []
        frames = sum(p.frames for p in self.pouches.values())
        estimates = sum(len(p.seq) for p in self.pouches.values())
        line = f"{elapsed_s:5.1f} s | frames {frames:6d} | estimates {estimates:6d}"
        if window:
            p50, p99 = np.percentile(window, [50, 99]) / 1e6
            line += f" | latency p50 {p50:.2f} ms p99 {p99:.2f} ms"
        for name, p in self.pouches.items():
            if p.seq and p.warming[-1]:  # the reservoir's washout: its predictions mean nothing
                line += f" | {name.removeprefix('gripper-')}: warming up"
            elif p.seq and p.volume[-1] is None:  # its height sign is not decided yet
                line += f" | {name.removeprefix('gripper-')}: learning its sign"
            elif p.seq:
                ahead = f"{self.horizons[-1]:g} s" if self.horizons else "?"
                line += (f" | {name.removeprefix('gripper-')}: {p.volume[-1]:5.0f} µL, "
                         f"in {ahead} {p.pred_volume[-1][-1]:5.0f} µL")  # fmt: skip
        return line


class Accuracy(msgspec.Struct):
    """Live estimates against the twin's truth, one row per horizon (H = 0: the measurement)."""

    horizon_frames: int
    horizon_s: float
    frames: int
    height_nrmse: float | None
    """NRMSE of the predicted height vs the true height at t + H (None: the truth is flat)."""
    persistence_height_nrmse: float | None
    """The same for the measured height at t."""
    volume_mae_ul: float
    persistence_volume_mae_ul: float


def accuracy(pouches: dict[str, _Pouch], horizons_frames: tuple[int, ...], fps: float
             ) -> list[Accuracy]:  # fmt: skip
    """Per horizon, pooled over the pouches, estimates after warm-up only."""
    rows = []
    for i, h in enumerate((0, *horizons_frames)):
        true_h, true_v, est_h, est_v, now_h, now_v = [], [], [], [], [], []
        for p in pouches.values():
            for j, seq in enumerate(p.seq):
                target = p.truth.get(seq + h)
                if p.warming[j] or target is None or p.height[j] is None:
                    continue
                true_h.append(target[0])
                true_v.append(target[1])
                now_h.append(p.height[j])
                now_v.append(p.volume[j])
                est_h.append(p.pred_height[j][i - 1] if i else p.height[j])
                est_v.append(p.pred_volume[j][i - 1] if i else p.volume[j])
        if not true_h:
            continue
        flat = np.var(true_h) == 0  # nothing inflated yet: NRMSE is undefined
        rows.append(Accuracy(
            horizon_frames=h,
            horizon_s=h / fps,
            frames=len(true_h),
            height_nrmse=None if flat else float(nrmse(true_h, est_h)),
            persistence_height_nrmse=None if flat else float(nrmse(true_h, now_h)),
            volume_mae_ul=float(np.mean(abs_volume_error(true_v, est_v))),
            persistence_volume_mae_ul=float(np.mean(abs_volume_error(true_v, now_v))),
        ))  # fmt: skip
    return rows


def run_demo(
    model: Path,
    out: Path,
    seconds: float = 60.0,
    seed: int = SEED,
    *,
    plot: bool = True,
    stop: threading.Event | None = None,
    status=print,
) -> dict:
    """Run the demo into the directory ``out``; return the summary (also ``out/summary.json``).

    ``stop`` ends it early (the command sets it on SIGINT/SIGTERM). Raises
    :class:`.launch.ChildDied` if a process dies, after stopping the others.
    """
    import zenoh

    from ..core.model import load_model

    m = load_model(model)  # a clear ModelError now, not a dead daemon later
    stop = stop or threading.Event()
    out.mkdir(parents=True, exist_ok=True)
    pouch_args = [a for p in POUCHES for a in ("--pouch", p)]
    started = time.monotonic()
    with Launcher(out / "logs") as run:
        live = _Live(run.session, zenoh)
        # The run's own calibration file: each demo learns its signs and rests afresh.
        calibration = out / "calibration.json"
        calibration.unlink(missing_ok=True)
        run.start("estimator", "run", "--model", str(model), "--name", NAME,
                  "--record", str(out / "rec"), "--calibration", str(calibration))  # fmt: skip
        status(f"bus {run.hub}: starting the estimator (model {m.model_id}, "
               f"N = {m.spec.n_units}) …")  # fmt: skip
        # Compiling the kernels on a fresh machine takes a while: each waits for the one before.
        run.wait_for(lambda: stop.is_set() or run.alive(f"lpm/@estimator/{NAME}"),
                     "the estimator to come up", 180)  # fmt: skip
        if not stop.is_set():
            run.start("twin", "simulate", *pouch_args, "--truth", "--seed", str(seed),
                      "--jitter-ms", "0")  # fmt: skip
            status("starting the twin …")
            run.wait_for(lambda: stop.is_set() or live.poll() or live.frames_from_all(),
                         "the twin's first frames", 180)  # fmt: skip
        if not stop.is_set():
            run.start("actuator", "actuate", *pouch_args, "--seed", str(seed))
        t0, next_status = time.monotonic(), 0.0
        while not stop.is_set() and (elapsed := time.monotonic() - t0) < seconds:
            run.check()
            live.poll()
            if elapsed >= next_status:
                status(live.status(elapsed))
                next_status += STATUS_PERIOD_S
            stop.wait(0.05)
        ran_s = time.monotonic() - t0
        # In this order: heaters OFF, no more frames, the estimator drains and finishes the file.
        for child in reversed(run.children):
            run.stop(child, signal.SIGTERM if child.name == "estimator" else signal.SIGINT)
            time.sleep(0.3 if child.name == "twin" else 0.0)  # the last estimates
        time.sleep(0.2)
        live.poll()
    files = sorted((out / "rec").glob("*.mcap"))
    summary = _summary(live, m, ran_s, time.monotonic() - started, files, stop.is_set())
    summary["bus"] = run.hub
    summary["calibration"] = _calibration(calibration)
    if plot and files:
        from ..viz.plots import plot_live

        summary["plot"] = str(plot_live(files, out / "demo.png"))
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _summary(live: _Live, model, ran_s: float, wall_s: float, files: list[Path],
             interrupted: bool) -> dict:  # fmt: skip
    lat = np.asarray(live.latency_ns, dtype=np.float64) / 1e3
    pouches = {
        name: {"frames": p.frames, "estimates": len(p.seq), "warming_up": int(sum(p.warming))}
        for name, p in live.pouches.items()
    }
    latency = {"n": int(lat.size)}
    if lat.size:
        p50, p90, p99 = np.percentile(lat, [50, 90, 99])
        latency |= {"p50": p50, "p90": p90, "p99": p99, "max": lat.max()}
    rows = accuracy(live.pouches, model.horizons, model.fps)
    return {
        "model_id": model.model_id,
        "seconds": ran_s,
        "wall_seconds": wall_s,
        "interrupted": interrupted,
        "pouches": pouches,
        "latency_us": {k: float(v) for k, v in latency.items()},
        "estimator": msgspec.to_builtins(live.health) if live.health else None,
        "accuracy": [msgspec.to_builtins(a) for a in rows],
        "files": [str(f) for f in files],
    }


def _calibration(path: Path) -> dict:
    """What the estimator learnt of each pouch (its sign, and by what) and kept in ``path``."""
    from ..estimation.calibration import CalibrationError, load_calibration

    try:
        cal = load_calibration(path)
    except (CalibrationError, OSError) as e:
        return {"file": str(path), "error": str(e), "pouches": {}}
    pouches = {p: {"orientation": c.orientation, "decided_by": c.decided_by}
               for p, c in cal.pouches.items()}  # fmt: skip
    return {"file": str(path), "pouches": pouches}


def report(s: dict, out: Path) -> str:
    """The summary for a person."""
    early = " (stopped early)" if s["interrupted"] else ""
    lines = ["", f"rt-estimator demo: {s['seconds']:.0f} s, model {s['model_id']}{early}"]
    for name, p in s["pouches"].items():
        lines.append(
            f"  {name}: {p['frames']} frames, {p['estimates']} estimates "
            f"({p['warming_up']} of them while warming up)"
        )
    lat = {k: v / 1e3 for k, v in s["latency_us"].items() if k != "n"}
    if lat:
        lines.append(
            f"latency, capture → estimate received by this process: p50 {lat['p50']:.2f} ms, "
            f"p90 {lat['p90']:.2f} ms, p99 {lat['p99']:.2f} ms, max {lat['max']:.2f} ms "
            f"({s['latency_us']['n']:.0f} estimates)"
        )
    if h := s["estimator"]:
        rejected = ", ".join(f"{k} {v}" for k, v in h["rejected"].items()) or "none"
        lines.append(
            f"estimator: {h['frames_in']} frames in, {h['estimates_out']} estimates out; "
            f"rejected: {rejected}; missing {h['missing']}; late {h['late']}"
        )
    if s["accuracy"]:
        lines += [
            "accuracy against the twin's truth, after warm-up: the prediction made at t for",
            "t + H against the truth at t + H; persistence = the measured value at t:",
            f"  {'horizon':<16}{'frames':>7}{'height NRMSE':>14}{'persistence':>13}"
            f"{'|ΔV| µL':>10}{'persistence':>13}",
        ]
        for a in s["accuracy"]:
            h_fr = a["horizon_frames"]
            what = f"{h_fr} fr ({a['horizon_s']:.2f} s)" if h_fr else "measured, now"
            model, persistence = (
                "–" if v is None else f"{v:.3f}"
                for v in (a["height_nrmse"], a["persistence_height_nrmse"])
            )
            lines.append(
                f"  {what:<16}{a['frames']:>7}{model:>14}{persistence:>13}"
                f"{a['volume_mae_ul']:>10.1f}{a['persistence_volume_mae_ul']:>13.1f}"
            )
    if cal := s.get("calibration"):
        learnt = ", ".join(f"{p} {c['orientation']:+d} (by the {c['decided_by']})"
                           for p, c in cal["pouches"].items())  # fmt: skip
        lines.append(f"height signs learnt and kept: {learnt or 'none yet'}"
                     + (f" ({cal['error']})" if cal.get("error") else ""))  # fmt: skip
    lines.append("files written:")
    lines += [f"  {f} ({Path(f).stat().st_size / 2**20:.1f} MiB)" for f in s["files"]]
    if cal and cal["pouches"]:
        lines.append(f"  {cal['file']}")
    if s.get("plot"):
        lines.append(f"  {s['plot']}")
    lines.append(f"  {out / 'summary.json'} (logs in {out / 'logs'})")
    return "\n".join(lines)
