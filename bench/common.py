"""The harness every benchmark shares: the machine, percentiles, results as JSON + Markdown.

The machine is shared and noisy, so benchmarks report medians and tails, measure
their baselines in the same run, and say what machine they ran on.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import time
from collections.abc import Callable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"

_PACKAGES = ("numpy", "numba", "llvmlite", "eclipse-zenoh", "mcap", "msgspec", "reservoirpy")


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


def write(name: str, title: str, result: dict[str, Any], body: str) -> tuple[Path, Path]:
    """Write ``results/<name>.json`` (with the machine) and ``results/<name>.md``."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    result = {"machine": machine(), **result}
    m = result["machine"]
    versions = ", ".join(f"{k} {v}" for k, v in m["versions"].items())
    md = (
        f"# {title}\n\n`python bench/bench_{name}.py` — {m['date']}; {m['cpu']}, "
        f"{m['cores']} cores; Python {m['python']}, {versions}; "
        f"load average {m['load_average'][0]:.2f} at the end.\n\n{body.strip()}\n"
    )
    js, mdp = RESULTS / f"{name}.json", RESULTS / f"{name}.md"
    js.write_text(json.dumps(result, indent=2) + "\n")
    mdp.write_text(md)
    return js, mdp
