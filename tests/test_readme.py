"""Every command the README shows runs as shown, on what ships.

The "Using it" block is typed into a shell as it stands, in a directory holding a copy of
what ships in ``recordings/`` (its ``run --record recordings/`` writes there): the
``&`` lines start services, the others run to their end (``replay --loop`` until
stopped). The top block's ``make demo`` is ``test_demo``'s, ``make test`` is this suite,
and the "On plain arrays" example is ``test_generic``'s.
"""

from __future__ import annotations

import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from rt_estimator.recording.recover import is_complete

from .harness import ROOT, wait_for

HUB_PORT = 7447  # the README's own: the hub every process connects to by default


def using_it() -> list[str]:
    """The README's "Using it" commands, comments stripped."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Using it", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    return [line.split("  #", 1)[0].strip() for line in block.splitlines() if line.strip()]


def port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


class Shell:
    """Lines run by bash in ``cwd``, the project's ``rt-estimator`` first on the PATH."""

    def __init__(self, cwd: Path) -> None:
        self.cwd = cwd
        self.env = {"PATH": f"{Path(sys.executable).parent}:/usr/bin:/bin",
                    "PYTHONUNBUFFERED": "1", "HOME": str(cwd), "NO_COLOR": "1"}  # fmt: skip
        self.services: list[tuple[str, subprocess.Popen, list[str]]] = []

    def start(self, line: str) -> list[str]:
        p = subprocess.Popen(["bash", "-c", f"exec {line}"], cwd=self.cwd, env=self.env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True)  # fmt: skip
        out: list[str] = []
        threading.Thread(target=lambda: out.extend(p.stdout), daemon=True).start()
        self.services.append((line, p, out))
        return out

    def run(self, line: str, timeout: float = 600.0) -> str:
        r = subprocess.run(["bash", "-c", line], cwd=self.cwd, env=self.env, text=True,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           timeout=timeout)  # fmt: skip
        assert r.returncode == 0, f"$ {line}\nexit {r.returncode}:\n{r.stdout[-3000:]}"
        return r.stdout

    def stop_all(self) -> dict[str, int]:
        codes = {}
        for line, p, _ in reversed(self.services):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
            try:
                codes[line] = p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[line] = p.wait()
        return codes


@pytest.mark.slow
def test_every_command_of_using_it_runs_as_shown(tmp_path):
    if not port_free(HUB_PORT):
        pytest.skip(f"port {HUB_PORT}, the README's hub, is taken on this machine")
    lines = using_it()
    assert len(lines) >= 10 and all(line.startswith("rt-estimator ") for line in lines)
    (tmp_path / "recordings").mkdir()
    for name in ("model.npz", "sample.mcap"):
        shutil.copy(ROOT / "recordings" / name, tmp_path / "recordings" / name)
    before = {p.name for p in (tmp_path / "recordings").iterdir()}
    sh = Shell(tmp_path)
    outputs: dict[str, str] = {}
    try:
        for line in lines:
            cmd = line.split()[1]
            if line.endswith("&"):
                out = sh.start(line[:-1].strip())
                ok = wait_for(lambda o=out: any("; ready" in x for x in o), 120, 0.1)
                assert ok, f"$ {line}\nnever said it was ready:\n{''.join(out)[-3000:]}"
                if cmd == "actuate":  # the heater's first command, and estimates flowing
                    time.sleep(2.0)
            elif "--loop" in line:  # runs until stopped: it must still be running
                out = sh.start(line)
                time.sleep(5.0)
                assert sh.services[-1][1].poll() is None, "".join(out)[-3000:]
            else:
                outputs[cmd] = sh.run(line)
    finally:
        codes = sh.stop_all()
    assert all(rc == 0 for rc in codes.values()), codes
    text = {line: "".join(out) for line, _, out in sh.services}

    # What each said: the bus as the first three made it, then the files.
    assert "estimator" in outputs["status"] and "recorder" in outputs["status"]
    assert "lpm/p1/estimate" in outputs["topics"] and "lpm/p1/heater" in outputs["topics"]
    assert '"pouch": "p1"' in outputs["echo"] or '"pouch":"p1"' in outputs["echo"]
    assert "lpm/p1/markers" in outputs["info"] or "lpm/rig/twin/markers" in outputs["info"]
    assert "candidates" in outputs["train"] and (tmp_path / "model.npz").is_file()
    assert "persistence" in outputs["evaluate"] and "skill" in outputs["evaluate"]
    replay = next(t for line, t in text.items() if "replay" in line)
    assert "error" not in replay.lower(), replay
    recorded = [p for p in (tmp_path / "recordings").rglob("*.mcap") if p.name not in before]
    assert recorded and all(is_complete(p) for p in recorded), recorded
