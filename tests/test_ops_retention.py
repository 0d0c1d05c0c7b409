"""The retention budget on real MCAP files written by the real RotatingRecorder."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from rt_estimator.bus.messages import encode
from rt_estimator.estimation.config import load_config
from rt_estimator.ops.retention import Retention
from rt_estimator.plant.capture_model import marker_frame
from rt_estimator.recording.recover import recover
from rt_estimator.recording.writer import RecordingWriter, RotatingRecorder
from rt_estimator.services.recorder import start_recorder

T0_NS = 1_700_000_000_000_000_000
BASE = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0], [5, 5, 2.0]])


def _frame(seq: int, rng) -> bytes:
    return encode(marker_frame("p1", seq, T0_NS + seq * 10**9, BASE + rng.normal(0, 0.2, (5, 3))))


def _on_disk(directory: Path) -> int:
    return sum(e.stat().st_size for e in os.scandir(directory))


def _seqs(path: Path) -> list[int]:
    with open(path, "rb") as f:
        return [msgspec.json.decode(m.data)["seq"] for _, _, m in make_reader(f).iter_messages()]


def test_an_hour_of_recording_stays_in_budget_and_keeps_the_newest(tmp_path):
    """One frame a simulated second for an hour, rotated every ~16 KiB, in a 96 KiB budget."""
    budget = 96 * 1024
    rng = np.random.default_rng(0)
    retention = Retention(tmp_path, max_bytes=budget, check_s=0)
    closed_size: dict[Path, int] = {}
    rec = RotatingRecorder(
        tmp_path, "sim", max_bytes=16 * 1024, flush_interval_s=0, retention=retention
    )
    with rec:
        for seq in range(3600):
            rec.write("lpm/p1/markers", _frame(seq, rng), T0_NS + seq * 10**9)
            for p in rec.files[len(closed_size) : -1]:  # files closed by this write
                closed_size[p] = p.stat().st_size if p.exists() else -1
            assert rec.files[-1].exists(), "the open file was deleted"
            if seq % 10 == 0:
                assert _on_disk(tmp_path) <= budget, seq
    assert _on_disk(tmp_path) <= budget
    last = rec.files[-1]
    closed_size[last] = last.stat().st_size

    kept = [p for p in rec.files if p.exists()]
    gone = [p for p in rec.files if not p.exists()]
    assert len(rec.files) > 20 and gone and kept, "the budget was never exercised"
    # Oldest first: what is gone is a prefix of the files in the order they were written.
    assert rec.files[: len(gone)] == gone
    # Nothing inside the budget was lost: the newest file deleted would not have fitted.
    assert sum(closed_size[p] for p in kept) + closed_size[gone[-1]] > budget
    # The kept files hold the last frames, every one of them, in order.
    seqs = [s for p in kept for s in _seqs(p)]
    assert seqs == list(range(seqs[0], 3600))
    s = rec.status()
    assert s.deleted_files == len(gone)
    assert s.deleted_bytes == sum(closed_size[p] for p in gone)
    assert s.kept_bytes == _on_disk(tmp_path)


def _recording(directory: Path, name: str, n: int = 50) -> Path:
    rng = np.random.default_rng(len(name))
    with RecordingWriter(directory / name) as w:
        for seq in range(n):
            w.write("lpm/p1/markers", _frame(seq, rng), T0_NS + seq)
    return directory / name


def _age(path: Path, now: float, days: float) -> None:
    t = now - days * 86400
    os.utime(path, (t, t))


def test_keep_days_deletes_what_is_older_and_only_that(tmp_path):
    now = time.time() + 30 * 86400  # the injected clock: a month from now
    files = {days: _recording(tmp_path, f"r_{days}.mcap") for days in (0.5, 1.5, 2.5, 7.0)}
    for days, p in files.items():
        _age(p, now, days)
    r = Retention(tmp_path, max_age_s=2 * 86400, clock=lambda: now)
    deleted = r.enforce()
    assert sorted(deleted) == sorted([files[2.5], files[7.0]])
    assert files[0.5].exists() and files[1.5].exists()
    assert r.deleted_files == 2 and r.kept_bytes == _on_disk(tmp_path)


def test_crashed_copies_count_and_go_before_any_data(tmp_path):
    now = time.time()
    old = _recording(tmp_path, "a_0.mcap")
    _age(old, now, 3)
    # A crashed file (no footer), recovered the way `rt-estimator recover` does it.
    crashed = tmp_path / "a_1.mcap"
    w = RecordingWriter(crashed)
    rng = np.random.default_rng(1)
    for seq in range(200):
        w.write("lpm/p1/markers", _frame(seq, rng), T0_NS + seq)
    w.flush()
    w.abandon()
    recover(crashed)
    copy = tmp_path / "a_1.mcap.crashed"
    assert copy.exists() and crashed.exists()
    _age(copy, now, 1)  # newer than a_0.mcap, and still the first to go
    total, copy_size = _on_disk(tmp_path), copy.stat().st_size
    r = Retention(tmp_path, max_bytes=total - 1)
    assert r.enforce() == [copy]
    assert old.exists() and crashed.exists()
    assert r.kept_bytes == total - copy_size and r.deleted_bytes == copy_size


def test_files_in_use_are_never_deleted(tmp_path):
    """Open in a writer, or held by a recover in another process: over budget, still kept."""
    now = time.time()
    source = _recording(tmp_path, "b_0.mcap")
    held = subprocess.Popen(  # what recover does to its source: a shared flock while it reads
        [sys.executable, "-c", "import sys; from rt_estimator.ops.retention import hold; "
         "f = open(sys.argv[1], 'rb'); hold(f); print('held', flush=True); sys.stdin.read()",
         str(source)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env={**os.environ},
    )  # fmt: skip
    try:
        assert held.stdout.readline().strip() == "held"
        other = RecordingWriter(tmp_path / "c_0.mcap")  # another recorder's open file
        other.write("lpm/p1/markers", _frame(0, np.random.default_rng(0)), T0_NS)
        other.flush()
        stale_tmp = tmp_path / "d_0.mcap.tmp"  # a recover that died
        stale_tmp.write_bytes(b"\x89MCAP0\r\n" + bytes(1000))
        fresh_tmp = tmp_path / "e_0.mcap.tmp"  # a recover that has just begun
        fresh_tmp.write_bytes(b"\x89MCAP0\r\n")
        for p in (source, tmp_path / "c_0.mcap", stale_tmp):
            _age(p, now, 10)
        r = Retention(tmp_path, max_bytes=1, clock=lambda: now)
        assert r.enforce() == [stale_tmp]
        assert source.exists() and (tmp_path / "c_0.mcap").exists() and fresh_tmp.exists()
        other.close()
    finally:
        held.stdin.close()
        held.wait(5)
    assert sorted(p.name for p in r.enforce()) == ["b_0.mcap", "c_0.mcap"]  # now nobody holds them


def test_retention_from_the_config_and_the_command_line(tmp_path):
    cfg_file = tmp_path / "e.toml"
    cfg_file.write_text('[recording]\ndir = "rec"\nkeep_gb = 2.5\nkeep_days = 30\n')
    cfg = load_config(cfg_file)
    assert (cfg.recording.keep_gb, cfg.recording.keep_days) == (2.5, 30)
    with pytest.raises(ValueError):
        Retention(tmp_path, max_bytes=0)
    # The daemon's recorder child gets the budget on its command line (run as /bin/true here).
    rec = start_recorder(tmp_path, keep_gb=cfg.recording.keep_gb, keep_days=7, executable="true")
    assert rec.process.wait(10) == 0
    args = rec.process.args
    assert args[args.index("--keep-gb") + 1] == "2.5"
    assert args[args.index("--keep-days") + 1] == "7"
