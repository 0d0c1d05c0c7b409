"""Is the data enough? What ``train`` saw per pouch, persistence on the validation frames, and
the warnings it prints and keeps in the model file.

A model is only as good as the heatings it was trained on and as trustworthy as the
frames it was chosen on. :class:`DataSummary` counts, per pouch, the heater cycles and
heatings seen and how long they were; :class:`Persistence` scores "the next frame is
this one" on exactly the validation rows the candidates are scored on (the same
washout, horizons and targets), so every validation NRMSE has its baseline beside it;
:func:`warnings` says, in words, when the recording is short (and how much to record)
or a model is worse than persistence.

How much to record (:data:`RECOMMENDED_CYCLES`, :data:`MIN_CYCLES_PER_POUCH`): the split
deals each pouch's heater cycles in blocks of ten (7 train, 1 validation, 2 test), so a
pouch of fewer than ten has no complete block and may get no validation or test cycle;
and the readout must have seen heatings across the schedule's t_on range (the paper's
random schedule draws t_on from 1–40 s). With 40 cycles in all, 28 train: a t_on range
cut in eighths has each eighth among them with probability 1 − (7/8)²⁸ ≥ 97 %, and
validation rests on 4 cycles, not 1. docs/real-rig.md's ``actuate --pairs 40`` (≈ 1.7 h,
every pouch at once) gives a rig of any size at least that.

Every candidate above 1 on validation (worse than the validation targets' own mean) is a
different failure from a short recording: the heater did not move the pouch above the
capture noise (:meth:`DataSummary.to_dict`'s ``height_std_mm`` against ``noise_mm``), or
too few heatings to learn a response from. :func:`warnings` says which the numbers show.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..bus.messages import CENTRE
from .segments import Segment

__all__ = [
    "MIN_CYCLES_PER_POUCH",
    "RECOMMENDED_CYCLES",
    "RECOMMENDED_HOURS",
    "DataSummary",
    "Persistence",
    "warnings",
]

RECOMMENDED_CYCLES = 40
"""Heater cycles in all (every pouch's together) that ``train`` asks for: see the module."""


MIN_CYCLES_PER_POUCH = 10
"""A pouch with fewer has no complete block of the split (7 train, 1 validation, 2 test)."""


PAPER_CYCLE_S = 5 * (20.5 + 10.0) + 7.5
"""The mean length of one of the paper's random cycles (t_on 1–40 s, t_off 5–15 s, five
times, then 7.5 s off): how long a cycle takes where a recording shows none."""


RECOMMENDED_HOURS = 1.7
"""What docs/real-rig.md asks a rig to record (``actuate --pairs 40``), quoted by the warning."""


_MOVES = 1.5
"""A pouch whose centre height spreads less than this many times its frame-to-frame noise
is "not moved by its heater" in the every-candidate-above-1 warning: a spread of 1.5× the
noise is a movement of 1.1× the noise (√(1.5² − 1)); a dead heater reads 1.0, the 90 s
two-pouch test recording's weaker pouch 2.9, 14 min of the paper's schedule 4.9."""


_LONGER = 1.25
"""Held-out heatings this much longer than the longest training one are extrapolation."""


@dataclass
class _Pouch:
    frames: Counter = field(default_factory=Counter)
    """Frames per role."""
    cycles: dict[tuple[str, int], set[str]] = field(default_factory=dict)
    """(recording, cycle) → the roles of its segments."""
    heatings: Counter = field(default_factory=Counter)
    """Heatings (stretches of the heater on) per role."""
    longest_s: dict[str, float] = field(default_factory=dict)
    """The longest heating per role, s."""
    shortest_s: float = float("inf")
    height: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Finite measured centre heights: count, sum, sum of squares."""
    steps: np.ndarray = field(default_factory=lambda: np.zeros(2))
    """Frame-to-frame changes of the height within segments: count, sum of squares."""

    def height_std_mm(self) -> float:
        n, s, ss = self.height
        return float(np.sqrt(max(ss / n - (s / n) ** 2, 0.0))) if n else float("nan")

    def noise_mm(self) -> float:
        """The capture noise on the height: the frame-to-frame change's RMS over √2 (at
        120 Hz a pouch moves far less than its noise from one frame to the next)."""
        n, ss = self.steps
        return float(np.sqrt(ss / n / 2)) if n else float("nan")


class DataSummary:
    """What the recordings hold, per pouch: frames, heater cycles and heatings, by role.

    Fed every segment with its role (``train``'s ``observe``); :meth:`to_dict` is what the
    model's provenance keeps under ``data``.
    """

    def __init__(self, fps: float = 120.0) -> None:
        self.fps = fps
        self.pouches: dict[str, _Pouch] = {}

    def add(self, segment: Segment, role: str) -> None:
        p = self.pouches.setdefault(segment.pouch, _Pouch())
        p.frames[role] += len(segment)
        if segment.cycle is not None:
            p.cycles.setdefault((segment.source, segment.cycle), set()).add(role)
        for length in _on_runs(segment.heater):
            s = float(length) / self.fps
            p.heatings[role] += 1
            p.longest_s[role] = max(p.longest_s.get(role, 0.0), s)
            p.shortest_s = min(p.shortest_s, s)
        if segment.height_mm is None:
            return
        h = np.asarray(segment.height_mm, dtype=np.float64)
        ok = np.isfinite(h)
        p.height += (ok.sum(), h[ok].sum(), np.square(h[ok]).sum())
        d = np.diff(h)
        d = d[np.isfinite(d)]
        p.steps += (len(d), np.square(d).sum())

    def merge(self, other: DataSummary) -> DataSummary:
        """Add ``other``'s segments (a later shard's, :mod:`.shards`); return self."""
        for name, o in other.pouches.items():
            p = self.pouches.setdefault(name, _Pouch())
            p.frames.update(o.frames)
            for key, roles in o.cycles.items():
                p.cycles.setdefault(key, set()).update(roles)
            p.heatings.update(o.heatings)
            for role, s in o.longest_s.items():
                p.longest_s[role] = max(p.longest_s.get(role, 0.0), s)
            p.shortest_s = min(p.shortest_s, o.shortest_s)
            p.height = p.height + o.height
            p.steps = p.steps + o.steps
        return self

    def state(self) -> dict[str, Any]:
        """Every count as JSON-ready data, for another process: :meth:`from_state`."""
        return {name: {"frames": dict(p.frames), "heatings": dict(p.heatings),
                       "cycles": [[src, c, sorted(r)] for (src, c), r in p.cycles.items()],
                       "longest_s": p.longest_s,
                       "shortest_s": None if p.shortest_s == float("inf") else p.shortest_s,
                       "height": p.height.tolist(), "steps": p.steps.tolist()}
                for name, p in self.pouches.items()}  # fmt: skip

    @classmethod
    def from_state(cls, state: dict[str, Any], fps: float = 120.0) -> DataSummary:
        out = cls(fps)
        for name, d in state.items():
            out.pouches[name] = _Pouch(
                frames=Counter(d["frames"]),
                cycles={(src, c): set(r) for src, c, r in d["cycles"]},
                heatings=Counter(d["heatings"]),
                longest_s=dict(d["longest_s"]),
                shortest_s=float("inf") if d["shortest_s"] is None else d["shortest_s"],
                height=np.array(d["height"], dtype=np.float64),
                steps=np.array(d["steps"], dtype=np.float64),
            )
        return out

    def cycles(self) -> dict[str, int]:
        """Heater cycles seen per pouch (a cycle cut by a gap counts once)."""
        return {name: len(p.cycles) for name, p in self.pouches.items()}

    def minutes(self) -> dict[str, float]:
        return {name: sum(p.frames.values()) / self.fps / 60 for name, p in self.pouches.items()}

    def cycle_s(self) -> float:
        """Seconds per cycle in these recordings (the paper's where none shows a cycle)."""
        cycles = sum(self.cycles().values())
        if not cycles:
            return PAPER_CYCLE_S
        return sum(self.minutes().values()) * 60 / cycles

    def to_dict(self) -> dict[str, Any]:
        out = {}
        for name, p in self.pouches.items():
            roles = Counter(r for rs in p.cycles.values() for r in rs)
            out[name] = {
                "minutes": round(sum(p.frames.values()) / self.fps / 60, 2),
                "frames": dict(p.frames),
                "cycles": len(p.cycles),
                "cycles_by_role": dict(roles),
                "heatings": dict(p.heatings),
                "heating_s": [round(p.shortest_s, 2) if p.heatings else None,
                              round(max(p.longest_s.values()), 2) if p.heatings else None],
                "longest_heating_s": {r: round(s, 2) for r, s in p.longest_s.items()},
                "height_std_mm": round(p.height_std_mm(), 4),
                "noise_mm": round(p.noise_mm(), 4),
            }  # fmt: skip
        return out

    def table(self) -> str:
        """One line per pouch: minutes, cycles, heatings and their range, frames by role."""
        lines = [f"  {'pouch':<16}{'minutes':>8}{'cycles':>8}{'heatings':>10}  "
                 f"{'heating s':>11}  frames train/val/test"]  # fmt: skip
        for name, d in self.to_dict().items():
            lo, hi = d["heating_s"]
            span = f"{lo:.0f}–{hi:.0f}" if hi is not None else "–"
            f = d["frames"]
            lines.append(
                f"  {name:<16}{d['minutes']:>8.1f}{d['cycles']:>8}"
                f"{sum(d['heatings'].values()):>10}  {span:>11}  "
                f"{f.get('train', 0)}/{f.get('val', 0)}/{f.get('test', 0)}"
            )
        return "\n".join(lines)


def _on_runs(heater: np.ndarray) -> np.ndarray:
    """Lengths (frames) of the stretches where the heater is on."""
    on = np.concatenate([[False], np.asarray(heater) > 0, [False]])
    edges = np.flatnonzero(np.diff(on.astype(np.int8)))
    return edges[1::2] - edges[::2]


_CENTRE_Z = (CENTRE, 2)


class Persistence:
    """Persistence (ŷ(t + H) = y(t)) on the validation rows, for the centre height coordinate.

    The rows are those :func:`..core.readout.accumulate` scores the candidates on: frames
    ``washout`` … T − max(H) of each validation segment, the target at t + H. NRMSE is
    RMSE over the targets' standard deviation there (scale-free, so the candidates'
    encoded units and these millimetres compare).
    """

    def __init__(self, horizons: tuple[int, ...], washout: int) -> None:
        self.horizons, self.washout = tuple(horizons), washout
        k = len(self.horizons)
        self.n = 0
        self._sum, self._sum_sq, self._sse = np.zeros(k), np.zeros(k), np.zeros(k)

    def add(self, segment: Segment, role: str) -> None:
        if role != "val":
            return
        z = segment.local[:, _CENTRE_Z[0], _CENTRE_Z[1]]
        stop = len(z) - max(self.horizons)
        if stop <= self.washout:
            return
        now = z[self.washout : stop]
        for k, h in enumerate(self.horizons):
            ahead = z[self.washout + h : stop + h]
            self._sum[k] += ahead.sum()
            self._sum_sq[k] += np.square(ahead).sum()
            self._sse[k] += np.square(ahead - now).sum()
        self.n += len(now)

    def merge(self, other: Persistence) -> Persistence:
        """Add ``other``'s rows (another worker's segments); return self."""
        self.n += other.n
        self._sum += other._sum
        self._sum_sq += other._sum_sq
        self._sse += other._sse
        return self

    def state(self) -> dict[str, np.ndarray]:
        """The sums as plain arrays, for another process: :meth:`from_state`."""
        return {"n": np.array([self.n], dtype=np.int64), "sum": self._sum,
                "sum_sq": self._sum_sq, "sse": self._sse}  # fmt: skip

    @classmethod
    def from_state(
        cls, state: dict[str, np.ndarray], horizons: tuple[int, ...], washout: int
    ) -> Persistence:
        out = cls(horizons, washout)
        out.n = int(state["n"][0])
        out._sum, out._sum_sq, out._sse = (np.array(state[k], dtype=np.float64)
                                           for k in ("sum", "sum_sq", "sse"))  # fmt: skip
        return out

    def std_mm(self) -> np.ndarray:
        """The targets' standard deviation per horizon, mm: what NRMSE divides by."""
        if not self.n:
            return np.full(len(self.horizons), np.nan)
        mean = self._sum / self.n
        return np.sqrt(np.maximum(self._sum_sq / self.n - mean * mean, 0.0))

    def nrmse(self) -> np.ndarray:
        """Persistence's NRMSE per horizon (NaN without validation rows)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.sqrt(self._sse / max(self.n, 1)) / self.std_mm()


def warnings(
    data: DataSummary,
    val_nrmse: np.ndarray,
    persistence: np.ndarray,
    horizons_s: tuple[float, ...],
    all_worse: bool,
    best_score: float | None = None,
    target_std_mm: float | None = None,
) -> list[str]:
    """What ``train`` must say about its data and its model, one sentence each (may be none).

    ``val_nrmse``: the chosen model's validation NRMSE per horizon; ``persistence``:
    persistence's on the same rows; ``all_worse``: every candidate's mean was above
    persistence's; ``best_score``: the best candidate's mean (above 1: no candidate beats
    the validation targets' mean); ``target_std_mm``: those targets' spread, mm.
    """
    out = []
    cycles = data.cycles()
    total = sum(cycles.values())
    few = sorted(p for p, n in cycles.items() if n < MIN_CYCLES_PER_POUCH)
    if total < RECOMMENDED_CYCLES or few:
        out.append(_short(data, cycles, total, few))
    d = data.to_dict()
    longest_train = max((v["longest_heating_s"].get("train", 0.0) for v in d.values()), default=0)
    longest_held = max((max(v["longest_heating_s"].get(r, 0.0) for r in ("val", "test"))
                        for v in d.values()), default=0)  # fmt: skip
    if longest_held > _LONGER * longest_train:
        seen = (f"the longest training heating is {longest_train:.0f} s" if longest_train
                else "no training frame has the heater on")  # fmt: skip
        out.append(
            f"{seen}, but held-out heatings last up to {longest_held:.0f} s: the model has "
            f"not seen a pouch heated that long, and is judged on it (record more cycles)"
        )
    if best_score is not None and best_score > 1:
        out.append(_above_one(data, best_score, target_std_mm))
    worse = [f"{h * 1e3:.0f} ms" if h < 1 else f"{h:g} s"
             for h, m, p in zip(horizons_s, val_nrmse, persistence, strict=True)
             if not m < p]  # fmt: skip
    if all_worse:
        out.append(
            f"every candidate is worse than persistence on validation (best "
            f"{float(np.mean(val_nrmse)):.4f}, persistence {float(np.mean(persistence)):.4f}): "
            f"this model predicts worse than holding the last frame; it is written anyway "
            f"and marked so in its provenance ('warnings')"
        )
    elif worse:
        out.append(
            f"the chosen model is worse than persistence on validation at {', '.join(worse)}"
        )
    return out


def _above_one(data: DataSummary, best: float, std_mm: float | None) -> str:
    """The every-candidate-above-1 warning, with the numbers that say why."""
    d = data.to_dict()
    still = [p for p, v in d.items() if not v["height_std_mm"] > _MOVES * v["noise_mm"]]
    moves = ", ".join(f"{p} {v['height_std_mm']:.3f} mm vs noise {v['noise_mm']:.3f} mm"
                      for p, v in list(d.items())[:4])  # fmt: skip
    heat = {r: sum(v["heatings"].get(r, 0) for v in d.values()) for r in ("train", "val")}
    spread = f" (they spread {std_mm:.3f} mm)" if std_mm is not None else ""
    why = []
    if still:
        who = "any pouch" if len(still) == len(d) else "pouch " + ", ".join(still)
        why.append(f"the heater does not move {who} above the capture noise (check each "
                   f"heater's wiring and power, and that it is the pouch's own)")  # fmt: skip
    if heat["train"] < 10 or heat["val"] < 2:
        why.append("too few heatings to learn a response from")
    why.append("too little excitation or too short a recording (record longer, with the "
               "paper's schedule: rt-estimator actuate --pairs 40)")  # fmt: skip
    return (
        f"every candidate's validation NRMSE is above 1 (best {best:.4f}): none predicts the "
        f"centre's height better than the validation targets' own mean{spread}. Measured: "
        f"{heat['train']} heatings to train on, {heat['val']} to validate on; the centre's "
        f"height spreads (std) {moves}{', …' if len(d) > 4 else ''}. Likely: " + "; or ".join(why)
    )


def _short(data: DataSummary, cycles: dict[str, int], total: int, few: list[str]) -> str:
    """The short-recording warning: what there is, what to record, and why."""
    n = len(cycles)
    per_pouch = max(MIN_CYCLES_PER_POUCH, -(-RECOMMENDED_CYCLES // max(n, 1)))
    seen = min(cycles.values()) if cycles else 0
    more_s = max(per_pouch - seen, 0) * data.cycle_s()
    span = ", ".join(f"{p} {cycles[p]}" for p in (few or list(cycles))[:4])
    what = f"{total} heater cycles in all ({span}{', …' if len(few or cycles) > 4 else ''})"
    if not total:
        what = "no heater cycles (no schedule's cycle numbers in the heater commands)"
    minutes = data.minutes()
    longest = max(minutes.values(), default=0.0)
    return (
        f"short recording: {longest:.0f} min of frames per pouch at most, {what}; record "
        f"about {more_s / 3600:.1f} h more "
        f"({per_pouch} cycles per pouch for these {n} pouches, ≈ {data.cycle_s():.0f} s a "
        f"cycle): the split deals each pouch's cycles in blocks of ten (7 train, 1 "
        f"validation, 2 test), and the readout needs heatings across the schedule's t_on "
        f"range (the paper's 1–40 s: {RECOMMENDED_CYCLES} cycles leave 28 to train on, which "
        f"see every eighth of that range with ≥ 97 % probability; docs/real-rig.md's "
        f"actuate --pairs 40 is ≈ {RECOMMENDED_HOURS} h)"
    )
