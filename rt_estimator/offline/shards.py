"""Training's shards: recordings cut into windows whose ridge sums merge as one fixed tree.

A *window* is a range of positions in one source (log time for an MCAP recording, the
experiment for a paper-shaped .npy), of :data:`SHARD_S` seconds of recording; a segment
belongs to the window it opens in (:attr:`.segments.Segment.opened_at`). Each window's
training and validation segments run through every candidate into fresh ridge
accumulators (its *leaf* sums), and the leaves merge as a dyadic tree whose shape depends
on the number of windows alone: node ``(level, i)`` holds windows ``[i·2^level,
(i + 1)·2^level)``. A source's windows merge into its root, and the sources' roots merge
the same way. Whoever computes a node, this process in reading order or a Dask worker
(:mod:`.distributed`), computes it from the same two children by the same arithmetic,
so the sums and the model are bit for bit the same in one process and on any number of
workers. The windows depend on the recordings and ``shard_s`` only, never on the workers.

Everything here is plain data: a node's sums are a dict of float64 arrays and one
JSON document (:func:`merge_sums`), what crosses the wire between Dask's processes.
"""

from __future__ import annotations

import bisect
import itertools
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import msgspec
import numpy as np

from ..core.readout import InputEncoding, RidgeAccumulator, accumulate
from ..core.reservoir import Reservoir, input_weights
from ..recording.reader import recording_files, summary
from .cost import Scene
from .segments import END, Segment, encode_segment
from .sufficiency import DataSummary, Persistence

__all__ = [
    "SCENE_FRAMES",
    "SHARD_S",
    "DyadicTree",
    "Runner",
    "Sums",
    "WindowSums",
    "merge_sums",
    "plan_windows",
    "runner",
    "summary_of",
    "tree_nodes",
]

SHARD_S = 1800.0
"""Seconds of recording per window (``train --shard-minutes``): a task of a few minutes
per candidate at 20 pouches, few enough windows that merging them costs nothing."""

ROLES = ("train", "val")
"""The roles whose segments are run: test segments are never looked at in training."""

SCENE_FRAMES = 1200
"""Frames of one segment the serving cost is measured on (10 s at 120 Hz)."""

Sums = dict[str, Any]
"""A node's sums: ``c{i}.{role}.{field}`` arrays per candidate (``a{j}…`` for the ARX
baseline's options), ``rests`` and ``rest_heights`` of the training segments, and
``meta``, JSON bytes of the segments seen (in window order) and the ARX frame counts.
With the summary (training's first pass): ``p.{field}``, persistence's sums on the
validation rows, ``meta``'s ``data`` (:class:`.sufficiency.DataSummary`'s counts) and
``scene.{field}``, the frames the serving cost is measured on (:func:`summary_of`)."""


def plan_windows(
    source: str | Path, shard_s: float | None = SHARD_S, fps: float = 120.0
) -> list[tuple[int, int]]:
    """The windows ``(lo, hi)`` of a source, in order: the first from 0, the last to END.

    MCAP: ``shard_s`` of log time from the first message (from the files' summaries); a
    .npy: as many whole experiments as make ``shard_s`` at ``fps``. A source whose span
    cannot be read here is one window (its reader then says what is wrong with it).
    """
    path = Path(source)
    if shard_s is None:
        return [(0, END)]
    if not shard_s > 0:
        raise ValueError(f"shard length must be > 0 seconds, got {shard_s}")
    try:
        if path.suffix == ".npy":
            experiments, frames = np.load(path, mmap_mode="r", allow_pickle=False).shape[:2]
            step = max(1, round(shard_s * fps / max(frames, 1)))
            n = max(1, math.ceil(experiments / step))
        else:
            spans = [summary(f) for f in recording_files(path)]
            start = min(s.start_ns for s in spans)
            step = round(shard_s * 1e9)
            n = max(1, math.ceil((max(s.end_ns for s in spans) - start + 1) / step))
            return _windows([start + k * step for k in range(1, n)])
    except (OSError, ValueError):
        return [(0, END)]
    return _windows([k * step for k in range(1, n)])


def _windows(cuts: Sequence[int]) -> list[tuple[int, int]]:
    edges = [0, *cuts, END]
    return list(itertools.pairwise(edges))


class Runner(NamedTuple):
    """What a candidate runs: its reservoir and encoding (built once per process)."""

    reservoir: Reservoir
    encoding: InputEncoding
    direct_input: bool


def runner(candidate: Any) -> Runner:
    """The reservoir and encoding of a :class:`.training.Candidate`."""
    enc = candidate.encoding()
    res = Reservoir(candidate.spec, input_weights(candidate.spec, enc.n_inputs))
    return Runner(res, enc, candidate.direct_input)


class DyadicTree:
    """Sums merged as a dyadic tree of ``n`` leaves, whatever order the nodes come in.

    ``add(level, i, value)`` places a node; as soon as its sibling is there, the two
    merge (left first: the merge keeps the left one's centring) into their parent, and
    so on up. A node with no sibling (past the last leaf) stands for its parent. Nodes
    whose sibling is not (yet) there stay in :attr:`nodes`; with every leaf added, the
    root alone is left.
    """

    def __init__(self, n: int, merge: Callable[[Any, Any], Any]) -> None:
        if n < 1:
            raise ValueError(f"a tree needs a leaf, got {n}")
        self.n, self.merge = n, merge
        self.top = (n - 1).bit_length()
        self.nodes: dict[tuple[int, int], Any] = {}

    def add(self, level: int, i: int, value: Any) -> None:
        while level < self.top:
            sibling = i ^ 1
            if sibling << level >= self.n:
                level, i = level + 1, i >> 1
                continue
            other = self.nodes.pop((level, sibling), _MISSING)
            if other is _MISSING:
                self.nodes[level, i] = value
                return
            value = self.merge(value, other) if i % 2 == 0 else self.merge(other, value)
            level, i = level + 1, i >> 1
        self.nodes[level, i] = value

    def root(self) -> Any:
        return self.nodes[self.top, 0]


_MISSING = object()


def tree_nodes(n: int, first: int, stop: int) -> list[tuple[int, int]]:
    """The nodes a task holding leaves ``first..stop−1`` of an ``n``-leaf tree returns."""
    tree = DyadicTree(n, lambda a, b: None)
    for i in range(first, stop):
        tree.add(0, i, None)
    return sorted(tree.nodes)


class _Leaf:
    """One window's segments: each candidate's sums per role, and what training records."""

    def __init__(self, runners: dict[int, Runner], horizons, washout, arx, fps=None) -> None:
        self.runners, self.horizons, self.washout = runners, horizons, washout
        self.acc: dict[tuple[int, str], RidgeAccumulator] = {}
        self.seen: list[dict[str, Any]] = []
        self.rests: list[np.ndarray] = []
        self.heights: list[float] = []
        self.arx = arx
        self.summary = fps is not None
        if self.summary:
            self.persistence = Persistence(tuple(horizons), washout)
            self.data = DataSummary(fps)
            self.scene: Scene | None = None

    def add(self, source: str, seg: Segment, role: str, cost: dict[int, float] | None) -> None:
        self.seen.append({"source": source, "pouch": seg.pouch, "index": seg.index,
                          "cycle": seg.cycle, "frames": len(seg), "role": role})  # fmt: skip
        if self.arx is not None:
            self.arx.add(seg, role)
        if self.summary:
            self.persistence.add(seg, role)
            self.data.add(seg, role)
            shorter = self.scene is None or len(self.scene.local) < min(len(seg), SCENE_FRAMES)
            if role in ROLES and shorter:
                self.scene = _scene(seg)
        if role == "train":
            self.rests.append(seg.calibration.rest_local.ravel())
            self.heights.append(seg.calibration.rest_height_mm)
        if role not in ROLES:
            return  # test segments are never run here
        for i, run in self.runners.items():
            t0 = time.monotonic()
            u, z = encode_segment(seg, run.encoding)
            into = self.acc.get((i, role))
            self.acc[i, role] = accumulate(run.reservoir, [(u, z)], self.horizons,
                                           washout=self.washout, direct_input=run.direct_input,
                                           progress=False, into=into)  # fmt: skip
            if cost is not None:
                cost[i] = cost.get(i, 0.0) + time.monotonic() - t0

    def sums(self) -> Sums:
        out: Sums = {}
        for (i, role), acc in self.acc.items():
            _put(out, f"c{i}.{role}", acc)
        meta: dict[str, Any] = {"seen": self.seen}
        if self.arx is not None:
            for (role, j), acc in self.arx.acc.items():
                _put(out, f"a{j}.{role}", acc)
            meta["arx_frames"] = dict(self.arx.frames)
        if self.summary:
            meta["data"] = self.data.state()
            out.update({f"p.{k}": v for k, v in self.persistence.state().items()})
            if self.scene is not None:
                out.update(_scene_state(self.scene))
        out["meta"] = msgspec.json.encode(meta)
        out["rests"] = np.array(self.rests, dtype=np.float64).reshape(-1, 15)
        out["rest_heights"] = np.array(self.heights, dtype=np.float64)
        return out


def _scene(seg: Segment) -> Scene:
    """The first :data:`SCENE_FRAMES` of a segment, to serve when measuring costs."""
    cal, frames = seg.calibration, slice(0, SCENE_FRAMES)
    return Scene(seg.local[frames].copy(), seg.heater[frames].copy(), cal.rest_local.ravel(),
                 cal.rest_height_mm)  # fmt: skip


def _scene_state(scene: Scene) -> Sums:
    return {"scene.local": scene.local, "scene.heater": scene.heater,
            "scene.rest_local": scene.rest_local,
            "scene.rest_height_mm": np.array([scene.rest_height_mm])}  # fmt: skip


def summary_of(
    sums: Sums, horizons: tuple[int, ...], washout: int, fps: float
) -> tuple[Persistence, DataSummary, Scene | None]:
    """The first pass's summary in ``sums``: persistence on the validation rows, the data
    per pouch, and the scene to measure serving costs on (None without a long enough one)."""
    p = Persistence.from_state({k[2:]: v for k, v in sums.items() if k.startswith("p.")},
                               horizons, washout)  # fmt: skip
    data = DataSummary.from_state(msgspec.json.decode(sums["meta"])["data"], fps)
    scene = None
    if "scene.local" in sums:
        scene = Scene(sums["scene.local"], sums["scene.heater"], sums["scene.rest_local"],
                      float(sums["scene.rest_height_mm"][0]))  # fmt: skip
    return p, data, scene


def _put(out: Sums, prefix: str, acc: RidgeAccumulator) -> None:
    for name, a in acc.state().items():
        out[f"{prefix}.{name}"] = a


def accumulators(sums: Sums) -> dict[str, RidgeAccumulator]:
    """The accumulators in ``sums`` by prefix (``c0.train``, ``a2.val``, …): views, not copies."""
    fields: dict[str, dict[str, np.ndarray]] = {}
    for key, a in sums.items():
        prefix, sep, name = key.rpartition(".")
        if sep and key[0] in "ca":
            fields.setdefault(prefix, {})[name] = a
    return {p: RidgeAccumulator.from_state(f) for p, f in fields.items()}


def merge_sums(left: Sums, right: Sums) -> Sums:
    """The sums of ``left``'s windows then ``right``'s (neither is changed)."""
    a, b = accumulators(left), accumulators(right)
    out: Sums = {}
    for prefix in sorted(a.keys() | b.keys()):
        if prefix in a and prefix in b:
            _put(out, prefix, a[prefix] + b[prefix])
        else:
            _put(out, prefix, a[prefix] if prefix in a else b[prefix])
    ml, mr = msgspec.json.decode(left["meta"]), msgspec.json.decode(right["meta"])
    meta: dict[str, Any] = {"seen": ml["seen"] + mr["seen"]}
    if "arx_frames" in ml or "arx_frames" in mr:
        fl, fr = ml.get("arx_frames", {}), mr.get("arx_frames", {})
        meta["arx_frames"] = {r: fl.get(r, 0) + fr.get(r, 0) for r in fl.keys() | fr.keys()}
    if "data" in ml:  # the summary: in every node of a pass or in none
        fps = 120.0  # DataSummary's counts do not depend on it
        data = DataSummary.from_state(ml["data"], fps).merge(
            DataSummary.from_state(mr["data"], fps)
        )
        meta["data"] = data.state()
        out.update({f"p.{k}": left[f"p.{k}"] + right[f"p.{k}"] for k in ("n", "sum", "sum_sq",
                                                                           "sse")})  # fmt: skip
        # The first scene of the longest (up to SCENE_FRAMES), as one process picks it.
        lo = len(left["scene.local"]) if "scene.local" in left else -1
        hi = len(right["scene.local"]) if "scene.local" in right else -1
        pick = left if lo >= hi else right
        out.update({k: v for k, v in pick.items() if k.startswith("scene.")})
    out["meta"] = msgspec.json.encode(meta)
    out["rests"] = np.concatenate([left["rests"], right["rests"]])
    out["rest_heights"] = np.concatenate([left["rest_heights"], right["rest_heights"]])
    return out


class WindowSums:
    """One source's windows ``first..stop−1`` as its segments are read, in reading order.

    ``add`` puts a segment into the window it opened in; a window whose every segment
    has been read (:attr:`.segments.Segment.complete_before`) goes up the source's
    tree as a leaf. ``finish`` returns the nodes left: the source's root when it holds
    every window, else the nodes of its part of the tree (:func:`tree_nodes`).
    ``arx``: an :class:`.evaluation.ArxFit` to fit per window too (its options and
    horizons; it is not changed). ``fps``: also keep the summary at this frame rate
    (persistence, the data per pouch, the scene: :func:`summary_of`).
    """

    def __init__(
        self,
        source: str,
        windows: Sequence[tuple[int, int]],
        runners: dict[int, Runner],
        horizons: Sequence[int],
        washout: int,
        *,
        arx: Any = None,
        first: int = 0,
        stop: int | None = None,
        cost: dict[int, float] | None = None,
        fps: float | None = None,
    ) -> None:
        self.source, self.windows, self.runners = source, list(windows), runners
        self.horizons, self.washout, self.arx, self.cost = horizons, washout, arx, cost
        self.fps = fps
        self.los = [lo for lo, _ in self.windows]
        self.next, self.stop = first, len(self.windows) if stop is None else stop
        self.tree = DyadicTree(len(self.windows), merge_sums)
        self.open: dict[int, _Leaf] = {}

    def add(self, seg: Segment, role: str) -> None:
        k = bisect.bisect_right(self.los, seg.opened_at) - 1
        if not self.next <= k < self.stop:
            raise ValueError(f"{seg.name} opened at {seg.opened_at}, outside windows "
                             f"{self.next}–{self.stop - 1} of {self.source}")  # fmt: skip
        leaf = self.open.get(k)
        if leaf is None:
            leaf = self.open[k] = self._leaf()
        leaf.add(self.source, seg, role, self.cost)
        self._complete(seg.complete_before)

    def finish(self) -> dict[tuple[int, int], Sums]:
        self._complete(END)
        return dict(self.tree.nodes)

    def _leaf(self) -> _Leaf:
        arx = self.arx
        if arx is not None:
            arx = type(arx)(arx.horizons, arx.washout, arx.options, arx.betas)
        return _Leaf(self.runners, self.horizons, self.washout, arx, self.fps)

    def _complete(self, position: int) -> None:
        while self.next < self.stop and self.windows[self.next][1] <= position:
            leaf = self.open.pop(self.next, None) or self._leaf()
            self.tree.add(0, self.next, leaf.sums())
            self.next += 1
