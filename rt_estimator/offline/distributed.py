"""Training on a Dask cluster: the shards' sums computed by workers, merged as a tree by workers.

``train --workers N`` starts a :class:`distributed.LocalCluster` of N worker processes on
this machine; ``train --scheduler ADDRESS`` uses a running cluster (``dask scheduler``,
``dask worker``, docs/training.md). A *shard task* is a run of consecutive windows of
one source (:mod:`.shards`) for some of the candidates: its worker reads the source
through the same reader as one process does (:func:`.segments.read_segments`, from the
source's start, the reservoir run only on the task's windows), sums every window, merges
what of the tree lies inside its windows and returns those nodes. The rest of the tree
is merge tasks on the workers, submitted up front with their keys, so the tree's shape is
fixed before anything runs, and no node is computed twice into the result: a worker
lost mid-run takes its tasks and the data it held with it, and Dask's scheduler runs
them again elsewhere from the same plain description (its own retry, up to
``distributed.scheduler.allowed-failures`` losses per task). Only the root comes back.

What crosses the wire (``Client(serializers=SERIALIZERS)``): a shard task's description
is JSON bytes (paths, windows, candidates' hyper-parameters, the split's seed); sums are
float64 arrays and JSON bytes (Dask's own array and bytes serialisation: a header and
the raw buffer, no pickle of our objects), and the client refuses anything else. Dask
itself pickles its task specs (a reference to the function by module and name) and the
types in its headers: a cluster runs code it is sent, so it must be lab-internal (bind
to the lab network, or use TLS with certificates: ``--scheduler tls://…`` and Dask's
``distributed.comm.tls`` configuration).
"""

from __future__ import annotations

import functools
import itertools
import logging
import math
import operator
import os
import socket
import time
import uuid
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import msgspec
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from ..core.reservoir import ReservoirSpec
from ..estimation.config import EstimatorConfig
from .segments import END, read_segments
from .shards import DyadicTree, Runner, Sums, WindowSums, merge_sums, plan_windows, runner
from .shards import tree_nodes as shard_nodes
from .training import Candidate, Split

try:
    import distributed
except ImportError:  # the [cluster] extra
    distributed = None

__all__ = ["SERIALIZERS", "Cluster", "ClusterError", "shard_task"]

log = logging.getLogger(__name__)

SERIALIZERS = ["dask", "msgpack"]
"""What the client sends and accepts: arrays and bytes (Dask's), plain data (msgpack)."""


class ClusterError(ValueError):
    """The cluster could not be used: no Dask, no scheduler there, no worker sees a file."""


class Cluster:
    """A Dask client for training: an embedded LocalCluster of ``workers`` processes, or
    the cluster at ``scheduler``. Use it as a context manager; :meth:`run_pass` runs one
    training pass on it."""

    def __init__(
        self, workers: int | None = None, scheduler: str | None = None, timeout_s: float = 30.0
    ) -> None:
        if distributed is None:
            raise ClusterError(
                "train --workers/--scheduler needs Dask distributed: "
                "pip install 'rt-estimator[cluster]'"
            )
        if (workers is None) == (scheduler is None):
            raise ClusterError("give either a number of workers or a scheduler address")
        if workers is not None and workers < 1:
            raise ClusterError(f"--workers must be ≥ 1, got {workers}")
        self.workers, self.scheduler, self.timeout_s = workers, scheduler, timeout_s
        self.local = None
        self.client = None
        self.profiles: list[dict[str, Any]] = []
        """Per pass run here: its tasks and merges, as :meth:`run_pass` returns them."""

    def __enter__(self) -> Cluster:
        if self.workers is not None:
            self.local = distributed.LocalCluster(
                n_workers=self.workers, threads_per_worker=1, processes=True,
                host="127.0.0.1", dashboard_address="127.0.0.1:0", silence_logs=logging.WARNING,
            )  # fmt: skip
            address = self.local.scheduler_address
        else:
            address = self.scheduler
            _reachable(address, self.timeout_s)
        try:
            self.client = distributed.Client(address, timeout=self.timeout_s,
                                             serializers=SERIALIZERS,
                                             deserializers=SERIALIZERS)  # fmt: skip
        except (OSError, TimeoutError, ValueError) as exc:
            self.__exit__(None, None, None)
            raise ClusterError(f"no Dask scheduler at {address}: {exc}") from None
        if self.workers is None:
            try:
                self.client.wait_for_workers(1, timeout=self.timeout_s)
            except TimeoutError:
                self.__exit__(None, None, None)
                raise ClusterError(f"the scheduler at {address} has no worker") from None
        self.client.get_task_stream(count=0)  # the scheduler records the tasks from now on
        self.client.run(_warm)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        if self.local is not None:
            self.local.close()
            self.local = None

    @property
    def n_workers(self) -> int:
        return len(self.client.scheduler_info(n_workers=-1)["workers"])

    def run_pass(
        self,
        sources: Sequence[str | Path],
        candidates: Sequence[Candidate],
        *,
        horizons: Sequence[int],
        washout: int,
        split: Split,
        config: EstimatorConfig | None,
        fps: float,
        cut: str,
        shard_s: float | None,
        arx: Any,
        progress: bool,
        desc: str,
        summary: bool = False,
    ) -> tuple[Sums, Counter, list[float], dict[str, Any]]:
        """One training pass: the root sums, the intake's counts, each candidate's worker
        seconds, and the profile (per task and per merge: worker, start, seconds).
        ``summary``: the root also holds the first pass's summary (:func:`.shards.summary_of`)."""
        started = time.time()
        n_workers = self.n_workers
        seen_by = self._who_sees(sources)
        plans = [plan_windows(s, shard_s, fps) for s in sources]
        groups = _groups(sources, plans, n_workers)
        n_cg = 1  # fewer shards than workers: the candidates are shared out too
        if len(groups) < n_workers:
            n_cg = min(len(candidates), math.ceil(n_workers / len(groups)))
        cgroups = [list(range(len(candidates)))[k::n_cg] for k in range(n_cg)]
        common = {"horizons": list(horizons), "washout": washout, "fps": fps, "cut": cut,
                  "split": msgspec.to_builtins(split),
                  "config": None if config is None else msgspec.to_builtins(config)}  # fmt: skip
        token = uuid.uuid4().hex[:8]
        submit = self.client.submit
        tasks, roots = [], []
        for k, idx in enumerate(cgroups):
            source_tree = DyadicTree(len(sources), _merger(submit, f"{token}-c{k}-s"))
            for s, src in enumerate(sources):
                tree = DyadicTree(len(plans[s]), _merger(submit, f"{token}-c{k}-{s}"))
                for a, b in groups_of(groups, s):
                    job = {**common, "source": str(src), "windows": plans[s], "first": a,
                           "stop": b, "counts": b == len(plans[s]) and k == 0,
                           "arx": None if arx is None or k else _arx_spec(arx),
                           "summary": summary and k == 0,
                           "candidates": {str(i): _candidate_builtins(candidates[i])
                                          for i in idx}}  # fmt: skip
                    fut = submit(shard_task, msgspec.json.encode(job), key=f"shard-{token}-c{k}-"
                                 f"{s}-{a}-{b}", workers=seen_by[s], pure=False)  # fmt: skip
                    tasks.append((fut, b - a))
                    for level, i in shard_nodes(len(plans[s]), a, b):
                        node = submit(operator.getitem, fut, f"{level}:{i}",
                                      key=f"node-{token}-c{k}-{s}-{level}-{i}")  # fmt: skip
                        tree.add(level, i, node)
                source_tree.add(0, s, tree.root())
            roots.append(source_tree.root())
        with tqdm(total=len(tasks), unit="shard", disable=not progress, desc=desc) as bar:
            for _ in distributed.as_completed([f for f, _ in tasks]):
                bar.update(1)
        info_futs = [submit(operator.getitem, f, "info", key=f"info-{f.key}") for f, _ in tasks]
        infos = [msgspec.json.decode(b) for b in self.client.gather(info_futs)]
        parts = self.client.gather(roots)
        root = parts[0]
        for part in parts[1:]:  # other candidates: their accumulators, the same segments
            root.update({key: v for key, v in part.items() if key[0] == "c"})
        counts: Counter = Counter()
        cost = [0.0] * len(candidates)
        for info in infos:
            counts.update(info["counts"])
            for i, seconds in info["cost"].items():
                cost[int(i)] += seconds
        stream = _task_stream(self.client, token, started)
        profile = {"workers": n_workers, "tasks": [{k: v for k, v in i.items()
                                                    if k not in ("counts", "cost")}
                                                   for i in infos],
                   "stream": stream}  # fmt: skip
        self.profiles.append(profile)
        return root, counts, cost, profile

    def _who_sees(self, sources: Sequence[str | Path]) -> list[list[str] | None]:
        """For each source, the hosts whose workers can read it (None: every worker can).

        Data stays where it lies: a source on some machines only is read only there (by
        host, so a worker that its nanny restarts still qualifies). Copies must agree
        in size.
        """
        paths = [str(s) for s in sources]
        seen = self.client.run(_sizes, paths)
        out: list[list[str] | None] = []
        for k, p in enumerate(paths):
            have = {addr: sizes[k] for addr, sizes in seen.items() if sizes[k] is not None}
            if not have:
                raise ClusterError(
                    f"{p}: no worker of the cluster can read it (a shared file system, "
                    f"or the file at the same path on a worker)"
                )
            if len(set(have.values())) > 1:
                raise ClusterError(f"{p}: the workers' copies differ in size: {have}")
            hosts = sorted({urlsplit(addr).hostname for addr in have})
            out.append(None if len(have) == len(seen) else hosts)
        return out


def _warm() -> None:
    """On each worker at start-up: every reservoir kernel and the ridge sums, from Numba's
    cache, before the first shard's clock starts."""
    import numpy as np

    from ..core.readout import accumulate
    from ..core.reservoir import Reservoir, input_weights

    rng = np.random.default_rng(0)
    u = rng.normal(size=(40, 16))
    for variant in ("physres", "esn", "leaky-physres"):
        spec = ReservoirSpec(variant=variant, n_units=16)
        accumulate(Reservoir(spec, input_weights(spec, 16)), [(u, u[:, :15])], (1,),
                   washout=5, progress=False)  # fmt: skip


def _reachable(address: str, timeout_s: float) -> None:
    """A TCP scheduler address that nothing listens on fails at once, not after Dask's
    retries for the whole timeout."""
    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    if parts.scheme not in ("tcp", "tls") or parts.port is None:
        return
    try:
        socket.create_connection((parts.hostname, parts.port), timeout=timeout_s).close()
    except OSError as exc:
        raise ClusterError(f"no Dask scheduler at {address}: {exc}") from None


def _sizes(paths: list[str]) -> list[int | None]:
    """On a worker: each recording's size in bytes (a directory's files summed), or None."""
    out: list[int | None] = []
    for p in paths:
        path = Path(p)
        if path.is_dir():
            out.append(sum(f.stat().st_size for f in sorted(path.glob("*.mcap"))))
        elif path.is_file():
            out.append(path.stat().st_size)
        else:
            out.append(None)
    return out


def _groups(sources, plans, n_workers: int) -> list[tuple[int, int, int]]:
    """Shard tasks ``(source, first window, stop)``: a .npy window each (its experiments are
    read alone); an MCAP source's windows in at most ``n_workers`` runs, since each run
    reads the recording from its start."""
    out = []
    for s, (src, windows) in enumerate(zip(sources, plans, strict=True)):
        n = len(windows)
        g = n if Path(src).suffix == ".npy" else min(n, n_workers)
        edges = [round(j * n / g) for j in range(g + 1)]
        out += [(s, a, b) for a, b in itertools.pairwise(edges) if b > a]
    return out


def groups_of(groups: list[tuple[int, int, int]], s: int) -> list[tuple[int, int]]:
    return [(a, b) for t, a, b in groups if t == s]


def _merger(submit: Callable, prefix: str) -> Callable:
    count = iter(range(1 << 62))

    def merge(left, right):
        return submit(merge_sums_task, left, right, key=f"merge-{prefix}-{next(count)}")

    return merge


def merge_sums_task(left: Sums, right: Sums) -> Sums:
    """On a worker: two nodes' sums into their parent (one BLAS thread, as the shards)."""
    with threadpool_limits(1, user_api="blas"):
        return merge_sums(left, right)


def _task_stream(client, token: str, since: float) -> list[dict[str, Any]]:
    """Every task of this pass as the scheduler recorded it: key, worker, compute start and
    seconds, seconds spent fetching its inputs (Dask's task stream)."""
    rows = []
    for event in client.get_task_stream(start=since):
        key = str(event.get("key"))
        if token not in key:
            continue
        spans = {}
        for ss in event.get("startstops", ()):
            spans.setdefault(ss["action"], []).append((ss["start"], ss["stop"]))
        compute = spans.get("compute", [])
        if not compute:
            continue
        rows.append({"key": key.split("-")[0], "name": key, "worker": event.get("worker"),
                     "start": compute[0][0], "seconds": compute[0][1] - compute[0][0],
                     "transfer_s": sum(b - a for a, b in spans.get("transfer", []))})  # fmt: skip
    return sorted(rows, key=lambda r: r["start"])


def _arx_spec(arx: Any) -> dict[str, Any]:
    return {"horizons": list(arx.horizons), "washout": arx.washout,
            "options": [list(o) for o in arx.options], "betas": list(arx.betas)}  # fmt: skip


def _candidate_builtins(c: Candidate) -> dict[str, Any]:
    return {"spec": msgspec.to_builtins(c.spec), "scale_mm": c.scale_mm, "heater": c.heater,
            "direct_input": c.direct_input, "heater_scale": c.heater_scale}  # fmt: skip


@functools.lru_cache(maxsize=16)
def _runner(description: bytes) -> Runner:
    """A worker builds each candidate's reservoir once, whatever the number of its shards."""
    d = msgspec.json.decode(description)
    spec = msgspec.convert(d.pop("spec"), ReservoirSpec)
    return runner(Candidate(spec, **d))


def shard_task(job: bytes) -> dict[str, Any]:
    """On a worker: one shard's sums, ``{"level:i": sums, …, "info": JSON bytes}``.

    ``job`` (JSON, see :meth:`Cluster.run_pass`) names a source, its windows and the run
    of them to read, the candidates and the split. The source is read from its start
    by the one reader; only segments that open in the run's windows are yielded, and
    every one of them is summed exactly as one process sums it (:class:`.WindowSums`).
    """
    from .evaluation import ArxFit  # evaluation imports training: not at module level

    t0, c0 = time.time(), time.process_time()
    d = msgspec.json.decode(job)
    split = msgspec.convert(d["split"], Split)
    config = None if d["config"] is None else msgspec.convert(d["config"], EstimatorConfig)
    runners = {int(i): _runner(msgspec.json.encode(c)) for i, c in d["candidates"].items()}
    arx = None
    if d["arx"] is not None:
        a = d["arx"]
        arx = ArxFit(a["horizons"], a["washout"], [tuple(o) for o in a["options"]], a["betas"])
    windows = [tuple(w) for w in d["windows"]]
    first, stop = d["first"], d["stop"]
    cost = dict.fromkeys(runners, 0.0)
    sums = WindowSums(d["source"], windows, runners, d["horizons"], d["washout"], arx=arx,
                      first=first, stop=stop, cost=cost,
                      fps=d["fps"] if d["summary"] else None)  # fmt: skip
    counts: Counter = Counter()
    window = (windows[first][0], windows[stop - 1][1])
    frames = 0
    with threadpool_limits(1, user_api="blas"):
        for seg in read_segments(d["source"], config=config, fps=d["fps"], cut=d["cut"],
                                 counts=counts, truth=False,
                                 window=None if window == (0, END) else window):  # fmt: skip
            sums.add(seg, split.role(seg))
            frames += len(seg)
        nodes = sums.finish()
    out: dict[str, Any] = {f"{level}:{i}": v for (level, i), v in nodes.items()}
    out["info"] = msgspec.json.encode({
        "source": d["source"], "windows": [first, stop], "candidates": sorted(runners),
        "frames": frames, "start": t0, "seconds": time.time() - t0,
        "cpu_s": time.process_time() - c0, "pid": os.getpid(),
        "counts": dict(counts) if d["counts"] else {}, "cost": cost,
    })  # fmt: skip
    return out
