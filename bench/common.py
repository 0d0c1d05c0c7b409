"""The harness every benchmark shares: the machine, percentiles, results as JSON + Markdown.

The machine is shared and noisy, so benchmarks report medians and tails, measure
their baselines in the same run, and say what machine they ran on.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import signal
import threading
import time
from collections.abc import Callable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"

_PACKAGES = (
    "numpy",
    "numba",
    "llvmlite",
    "eclipse-zenoh",
    "mcap",
    "msgspec",
    "reservoirpy",
    "foxglove-sdk",
)


def machine() -> dict[str, Any]:
    """CPU model, cores, OS, Python and package versions, load: what a number depends on."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "os": platform.platform(),
        "python": platform.python_version(),
        "versions": versions,
        "load_average": list(os.getloadavg()),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %z"),
    }


def percentiles(samples_ns: Sequence[float] | np.ndarray) -> dict[str, float]:
    """Median and tails of per-call times, in µs."""
    a = np.asarray(samples_ns, dtype=np.float64) / 1e3
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {
        "n": int(a.size),
        "median_us": float(p50),
        "p90_us": float(p90),
        "p99_us": float(p99),
        "mean_us": float(a.mean()),
        "min_us": float(a.min()),
    }


TAIL_KEYS = ("p50_us", "p90_us", "p99_us", "p99.9_us")


def tails(samples_ns: Sequence[float] | np.ndarray) -> dict[str, float]:
    """Latency percentiles for the end-to-end benchmarks, in µs: p50 … p99.9 and max."""
    a = np.asarray(samples_ns, dtype=np.float64) / 1e3
    if a.size == 0:
        return {"n": 0}
    qs = np.percentile(a, [50, 90, 99, 99.9])
    return {"n": int(a.size), **dict(zip(TAIL_KEYS, map(float, qs), strict=True)),
            "max_us": float(a.max())}  # fmt: skip


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far, all its threads (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_model(workdir: Path, given: Path | None = None) -> tuple[Path, str]:
    """The model the end-to-end benchmarks serve, and what it is.

    ``given`` when set (``--model``: one fixed model for every run of an A/B, whatever
    happens to ``recordings/``); else the shipped ``recordings/model.npz`` when it
    exists (what the demo runs); otherwise a paper-sized stand-in written to
    ``workdir`` (N = 1000, D = 16, horizons 1/30/60/120, random readout).
    The cost per frame depends on the readout's precision (the weights' magnitudes
    decide it), so it is named too.
    """
    from rt_estimator.core.model import Model, load_model, save_model
    from rt_estimator.core.readout import DEFAULT_HORIZONS, InputEncoding, readout_rows
    from rt_estimator.core.reservoir import ReservoirSpec, input_weights
    from rt_estimator.core.streaming import StreamingModel

    def about(path: Path, what: str) -> tuple[Path, str]:
        stream = StreamingModel(load_model(path), 1)
        return path, f"{what}; {stream.precision} readout, {stream.weight_bytes >> 10} KiB/batch"

    if given is not None:
        return about(Path(given), f"given {Path(given).name}")
    shipped = Path(__file__).resolve().parent.parent / "recordings" / "model.npz"
    if shipped.exists():
        return about(shipped, f"shipped {shipped.relative_to(shipped.parents[1])}")

    spec = ReservoirSpec(n_units=1000)
    enc = InputEncoding(rest=(0.0,) * 15, scale=(1.0,) * 15, heater=True)
    rows = readout_rows(spec.n_units, enc.n_inputs)
    w_out = np.random.default_rng(0).normal(0, 0.01, (rows, 15 * len(DEFAULT_HORIZONS)))
    model = Model(spec=spec, w_in=input_weights(spec, enc.n_inputs), encoding=enc,
                  horizons=DEFAULT_HORIZONS, w_out=w_out,
                  provenance={"source": "bench/common.py: random readout"})  # fmt: skip
    path = Path(workdir) / "bench-model.npz"
    save_model(path, model)
    return about(path, "stand-in: N = 1000, horizons 1/30/60/120, random readout")


def serve(args: argparse.Namespace, work: Callable) -> None:
    """A benchmark's helper process: ``work(session, stop, zenoh)`` in a thread on the bus.

    The bus is the one ``args`` (the standard bus flags) name. Runs until ``work``
    returns or SIGINT/SIGTERM; then the session closes, which ends a ``recv()`` that
    ``work`` is blocked in, so it can finish.
    """
    import zenoh

    from rt_estimator.bus.session import open_session
    from rt_estimator.cli.common import bus_options as options_from_args

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with open_session(options_from_args(args)) as s:
        worker = threading.Thread(target=work, args=(s, stop, zenoh), daemon=True)
        worker.start()
        while not stop.wait(0.1) and worker.is_alive():
            pass
    worker.join(5)


def time_calls(fn: Callable[[int], object], n: int) -> np.ndarray:
    """Wall time (ns) of each of ``fn(0) … fn(n − 1)``."""
    out = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(i)
        out[i] = clock() - t0
    return out


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown table; numbers right-aligned."""
    first = rows[0] if rows else headers
    align = ["---:" if isinstance(v, int | float) else "---" for v in first]
    lines = ["| " + " | ".join(headers) + " |", "| " + " | ".join(align) + " |"]
    lines += ["| " + " | ".join(_cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"
    return str(v)


def write(
    name: str, title: str, result: dict[str, Any], body: str, command: str | None = None
) -> tuple[Path, Path]:
    """Write ``results/<name>.json`` (with the machine) and ``results/<name>.md``.

    ``command``: what made them, if not ``python bench/bench_<name>.py``.
    """
    RESULTS.mkdir(parents=True, exist_ok=True)
    result = {"machine": machine(), **result}
    m = result["machine"]
    versions = ", ".join(f"{k} {v}" for k, v in m["versions"].items())
    command = command or f"python bench/bench_{name}.py"
    md = (
        f"# {title}\n\n`{command}` — {m['date']}; {m['cpu']}, "
        f"{m['cores']} cores; Python {m['python']}, {versions}; "
        f"load average {m['load_average'][0]:.2f} at the end.\n\n{body.strip()}\n"
    )
    js, mdp = RESULTS / f"{name}.json", RESULTS / f"{name}.md"
    js.write_text(json.dumps(result, indent=2) + "\n")
    mdp.write_text(md)
    return js, mdp
