"""Hostile model files against the real commands: peak memory of ``run``, ``evaluate`` and a
bus reload, beside the same commands on a legitimate model (issue 24, items 6 and 7).

    python bench/bench_hostile_models.py

The files are those of ``tests/test_hostile_models.py``, the zip bomb at the issue's size
(1.6 MB on disk, 1.6 GiB unpacked; before the checks it took ``run`` to 3.4 GiB). Each
command runs in its own process; its peak RSS is the kernel's (``wait4``'s ru_maxrss),
the reloading daemon's its VmHWM before and after. Writes
``bench/results/hostile_models.json`` and ``.md``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))


def _peak(argv: list[str], until: str | None = None) -> tuple[int, float, str]:
    """(exit code, peak RSS MiB, last stderr line) of ``rt-estimator argv``; with ``until``,
    stopped (SIGINT) once a line contains it."""
    p = subprocess.Popen([sys.executable, "-m", "rt_estimator", *argv], cwd=ROOT, text=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    last = ""
    assert p.stderr is not None
    for line in p.stderr:
        last = line.strip() or last
        if until and until in line:
            p.send_signal(signal.SIGINT)
    _, status, usage = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    return p.returncode, usage.ru_maxrss / 1024, last


def main() -> int:
    import msgspec
    from common import table, write

    from rt_estimator.core.model import save_model
    from tests.harness import free_port, make_model, query_one
    from tests.test_hostile_models import HOSTILE, vm_hwm, zip_bomb

    work = Path(tempfile.mkdtemp(prefix="hostile-"))
    legit = save_model(work / "legit.npz", make_model(n_units=1000))
    files = {"legitimate (N = 1000)": legit}
    for name in ("huge_shape", "tau_20000"):
        files[name] = HOSTILE[name][0](legit, work / f"{name}.npz")
    files["zip_bomb (1.6 MB → 1.6 GiB)"] = zip_bomb(legit, work / "bomb.npz", n_mib=1600)
    sample = ROOT / "recordings" / "sample.mcap"
    rows, result = [], {"commands": {}}
    for what, path in files.items():
        hub = f"tcp/127.0.0.1:{free_port()}"
        run = _peak(["run", "--model", str(path), "--connect", hub], until="ready")
        ev = _peak(["evaluate", str(path), str(sample), "-q"])
        size = path.stat().st_size / 1e6
        result["commands"][what] = {"size_mb": size, "run": run, "evaluate": ev}
        rows.append([what, f"{size:.2f}", f"{run[1]:.0f}", run[0], f"{ev[1]:.0f}", ev[0],
                     run[2][:90]])  # fmt: skip

    # A daemon serving the legitimate model, asked on the bus to reload each hostile file.
    from rt_estimator.bus.session import BusOptions, open_session

    hub = f"tcp/127.0.0.1:{free_port()}"
    d = subprocess.Popen([sys.executable, "-m", "rt_estimator", "run", "--model", str(legit),
                          "--connect", hub, "--name", "est"], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    reloads = {}
    with open_session(BusOptions(listen=(hub,), explicit=frozenset({"listen"}))) as bus:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if any(r.ok for r in bus.liveliness().get("lpm/@estimator/est")):
                break
            time.sleep(0.2)
        before = vm_hwm(d.pid) / 2**20
        for what, path in list(files.items())[1:]:
            t0 = time.monotonic()
            answer = query_one(bus, "lpm/@estimator/est/reload", path.name.encode(), timeout=60)
            r = msgspec.json.decode(answer) if answer else None
            reloads[what] = {"answered": r is not None, "seconds": time.monotonic() - t0,
                             "answer": r, "vm_hwm_mib": vm_hwm(d.pid) / 2**20}  # fmt: skip
        after = vm_hwm(d.pid) / 2**20
    d.send_signal(signal.SIGINT)
    d.wait(30)
    result["reload"] = {"vm_hwm_before_mib": before, "vm_hwm_after_mib": after, **reloads}

    body = table(["file", "MB on disk", "run peak MiB", "exit", "evaluate peak MiB", "exit",
                  "run's last line"], rows)  # fmt: skip
    body += (
        f"\n\nA daemon serving the legitimate model, asked to reload each hostile file on the "
        f"bus: VmHWM {before:.0f} MiB before, {after:.0f} MiB after; "
        + "; ".join(
            f"{w}: {'answered' if r['answered'] else 'NO ANSWER'} in {r['seconds']:.2f} s "
            f"({(r['answer'] or {}).get('error')})"
            for w, r in reloads.items()
        )
        + "\n"
    )
    write("hostile_models", "Hostile model files: peak memory of run, evaluate and a reload",
          result, body)  # fmt: skip
    print(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
