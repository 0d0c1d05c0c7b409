"""Hostile model files (issue 24, items 6 and 7): refused on their headers, before memory is spent.

Each file is built here, small on disk: a header claiming a huge shape, a valid model but
for τ = 20000, a zip bomb (0.5 MB on disk, 512 MiB unpacked), a zip whose directory lies
about an entry's size, an entry compressed with bzip2, a header entry too large. Loading
each must raise one :class:`ModelError` saying why, and peak (tracemalloc) at no more
than twice what loading a legitimate model of the paper's size costs; ``run --model``
and ``evaluate`` say it in one ``error:`` line; a reload on the bus is answered and
``last_reload_error`` says why.
"""

from __future__ import annotations

import io
import json
import struct
import tracemalloc
import zipfile
import zlib
from pathlib import Path

import msgspec
import numpy as np
import pytest

from rt_estimator.cli.main import main
from rt_estimator.core.generic import GenericModel, load_generic, save_generic
from rt_estimator.core.model import LIMITS, ModelError, check_capacity, load_model, save_model
from rt_estimator.core.reservoir import ReservoirSpec
from rt_estimator.core.streaming import StreamingModel

from .harness import make_model, query_one, start_daemon, status_of, wait_alive

SAMPLE = Path(__file__).resolve().parents[1] / "recordings" / "sample.mcap"


# ---- building the files ------------------------------------------------------------------------


def npy_header(shape: tuple, descr: str = "<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": descr, "fortran_order": False, "shape": shape}
    )
    return buf.getvalue()


def entries_of(path: Path) -> dict[str, bytes]:
    """Every entry of a model file, as the bytes of its ``.npy``."""
    with zipfile.ZipFile(path) as z:
        return {i.filename: z.read(i) for i in z.infolist()}


def write_zip(path: Path, entries: list[tuple[str, bytes, int, int, int]]) -> Path:
    """A zip of raw entries (name, data as stored, method, crc, declared size): a directory
    that may say anything, which zipfile itself never writes."""
    out, central = bytearray(), bytearray()
    for name, data, method, crc, size in entries:
        fn = name.encode()
        offset = len(out)
        out += struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, method, 0, 0x21, crc,
                           len(data), size, len(fn), 0) + fn + data  # fmt: skip
        central += struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, method, 0,
                               0x21, crc, len(data), size, len(fn), 0, 0, 0, 0, 0,
                               offset) + fn  # fmt: skip
    eocd = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(entries), len(entries), len(central),
                       len(out), 0)  # fmt: skip
    path.write_bytes(bytes(out + central + eocd))
    return path


def stored(name: str, data: bytes) -> tuple[str, bytes, int, int, int]:
    return name, data, zipfile.ZIP_STORED, zlib.crc32(data), len(data)


def zeros_deflated(n_mib: int) -> bytes:
    """A deflate stream of ``n_mib`` MiB of zeros, made in milliseconds: after a full flush
    the compressor starts afresh, so every MiB compresses to the same 1 kB."""
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    block = c.compress(bytes(1 << 20)) + c.flush(zlib.Z_FULL_FLUSH)
    return block * n_mib + zlib.compressobj(9, zlib.DEFLATED, -15).flush()


@pytest.fixture(scope="module")
def legit(tmp_path_factory) -> Path:
    """A legitimate model of the paper's size (N = 1000)."""
    return save_model(tmp_path_factory.mktemp("legit") / "legit.npz", make_model(n_units=1000))


def huge_shape(legit: Path, out: Path) -> Path:
    """W_in's .npy header claims (16, 2³¹): 256 GiB, in a 0.1 MB entry."""
    e = entries_of(legit)
    data = e["w_in.npy"][len(npy_header((16, 1000))) :]
    e["w_in.npy"] = npy_header((16, 1 << 31)) + data
    return write_zip(out, [stored(k, v) for k, v in e.items()])


def tau_20000(legit: Path, out: Path) -> Path:
    """The legitimate model, but for τ = 20000 (160 MB of state per pouch), its id made anew."""
    model = load_model(legit)
    header = json.loads(str(np.load(legit, allow_pickle=False)["header"]))
    header["spec"]["tau"] = 20000
    from rt_estimator.core.model import content_id

    predictor = {**header, "model_id": "", "provenance": {}, "metrics": {}}
    header["model_id"] = content_id(predictor, (model.w_in, model.w_out))
    with open(out, "wb") as f:
        np.savez(f, header=np.array(json.dumps(header)), w_in=model.w_in, w_out=model.w_out)
    return out


def zip_bomb(legit: Path, out: Path, n_mib: int = 512) -> Path:
    """W_in as 512 MiB of zeros, deflated to 0.5 MB, its sizes declared honestly."""
    e = entries_of(legit)
    del e["w_in.npy"]
    head = npy_header((16, n_mib * (1 << 20) // 128))
    body = zeros_deflated(n_mib)
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    data = c.compress(head) + c.flush(zlib.Z_FULL_FLUSH) + body
    bomb = ("w_in.npy", data, zipfile.ZIP_DEFLATED, 0, len(head) + n_mib * (1 << 20))
    return write_zip(out, [*(stored(k, v) for k, v in e.items()), bomb])


def lying_directory(legit: Path, out: Path) -> Path:
    """W_in's entry says 128 kB (its honest .npy header) but inflates to 64 MiB."""
    e = entries_of(legit)
    honest = e.pop("w_in.npy")
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    data = c.compress(honest[:128]) + c.flush(zlib.Z_FULL_FLUSH) + zeros_deflated(64)
    lie = ("w_in.npy", data, zipfile.ZIP_DEFLATED, zlib.crc32(honest), len(honest))
    return write_zip(out, [*(stored(k, v) for k, v in e.items()), lie])


def bzip2_entry(legit: Path, out: Path) -> Path:
    """An entry compressed with bzip2, whose reader zipfile does not bound."""
    with zipfile.ZipFile(legit) as src, zipfile.ZipFile(out, "w") as z:
        for info in src.infolist():
            method = zipfile.ZIP_BZIP2 if info.filename == "w_in.npy" else zipfile.ZIP_STORED
            z.writestr(info.filename, src.read(info), compress_type=method)
    return out


def huge_header(legit: Path, out: Path) -> Path:
    """The JSON header's entry declares a string of 2²⁸ characters (1 GiB)."""
    e = entries_of(legit)
    text = e["header.npy"][len(npy_header((), "<U10")) :]
    e["header.npy"] = npy_header((), f"<U{1 << 28}") + text
    return write_zip(out, [stored(k, v) for k, v in e.items()])


HOSTILE = {
    "huge_shape": (huge_shape, r"w_in declares shape \(16, 2147483648\) \(256\.0 GiB\)"),
    "tau_20000": (tau_20000, r"spec\.tau = 20000 with 1000 units.*at most 1048576"),
    "zip_bomb": (zip_bomb, r"w_in unpacks to 512\.0 MiB, more than a model file holds"),
    "lying_directory": (lying_directory, r"not a readable model archive"),
    "bzip2_entry": (bzip2_entry, r"w_in is compressed with method 12; .* stored or deflated"),
    "huge_header": (huge_header, r"header declares shape \(\) \(1\.0 GiB\), but its entry holds"),
}


def peak_bytes(fn, *args) -> int:
    """Peak bytes allocated (tracemalloc: Python and numpy) while ``fn(*args)`` runs."""
    tracemalloc.start()
    try:
        fn(*args)
    except ModelError:
        pass
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    return peak


# ---- the tests ---------------------------------------------------------------------------------


def test_each_hostile_file_is_refused_saying_why_before_its_memory_is_spent(legit, tmp_path):
    load_model(legit)  # imports and caches warmed: the peaks below are the loads' own
    reference = peak_bytes(load_model, legit)
    assert reference > 0.3e6  # the legitimate model's weights are read: W_in and W_out, 0.4 MB
    for name, (build, why) in HOSTILE.items():
        path = build(legit, tmp_path / f"{name}.npz")
        assert path.stat().st_size < 1.2e6, name  # small on disk
        with pytest.raises(ModelError, match=why):
            load_model(path)
        peak = peak_bytes(load_model, path)
        assert peak <= 2 * reference, f"{name}: peak {peak / 1e6:.1f} MB"


def test_a_generic_model_file_is_checked_the_same_way(tmp_path):
    spec = ReservoirSpec(variant="esn", n_units=50, seed=1)
    model = GenericModel(spec=spec, w_in=np.zeros((3, 50)), w_out=np.zeros((51, 2)),
                         input_offset=(0.0,) * 3, input_scale=(1.0,) * 3,
                         output_offset=(0.0,) * 2, output_scale=(1.0,) * 2, fps=12.0)  # fmt: skip
    path = save_generic(tmp_path / "g.npz", model)
    assert load_generic(path).model_id == model.model_id
    e = entries_of(path)
    e["w_out.npy"] = npy_header((51, 1 << 30)) + e["w_out.npy"][len(npy_header((51, 2))) :]
    bad = write_zip(tmp_path / "bad.npz", [stored(k, v) for k, v in e.items()])
    with pytest.raises(ModelError, match=r"w_out declares shape \(51, 1073741824\)"):
        load_generic(bad)
    with pytest.raises(ModelError, match=r"spec\.n_units = 5000: at most 4096"):
        model.replace(spec=msgspec.structs.replace(spec, n_units=5000, degree=10))


def test_serving_a_model_whose_state_would_not_fit_is_refused_before_allocating():
    model = make_model(n_units=1000)
    big = msgspec.structs.replace(model.spec, tau=200)  # 1.6 MB a pouch: fine for a few
    check_capacity(big, 64)
    with pytest.raises(ModelError, match=r"1024 pouches .* τ 200 × 1000 units need 1\.5 GiB"):
        check_capacity(big, 1024)
    with pytest.raises(ModelError, match=r"lower max_pouches \(≤ 335\)"):
        StreamingModel(model.replace(spec=big, w_in=model.w_in), 1024)
    assert LIMITS.served_state_bytes // (8 * 200 * 1000) == 335


@pytest.mark.parametrize("name", ["huge_shape", "tau_20000", "zip_bomb"])
def test_run_and_evaluate_say_one_error_line(name, legit, tmp_path, capsys):
    build, _ = HOSTILE[name]
    path = build(legit, tmp_path / f"{name}.npz")
    for argv in (["run", "--model", str(path), "--connect", "tcp/127.0.0.1:9"],
                 ["evaluate", str(path), str(SAMPLE)]):  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: "), err
        assert "Traceback" not in err[0] and "MemoryError" not in err[0]


def test_a_reload_of_a_hostile_file_is_answered_and_its_peak_stays_flat(
    sessions, hub, procs, tmp_path, legit
):
    bus = sessions(listen=True)
    models = tmp_path / "models"
    models.mkdir()
    first = save_model(models / "a.npz", make_model(n_units=1000, seed=1))
    for name, (build, _) in HOSTILE.items():
        build(legit, models / f"{name}.npz")
    d = start_daemon(procs, hub, first)
    assert wait_alive(bus)
    hwm = vm_hwm(d.pid)
    for name in HOSTILE:
        answer = query_one(bus, "lpm/@estimator/est/reload", f"{name}.npz".encode(), timeout=20)
        assert answer is not None, f"no answer to a reload of {name}"
        r = msgspec.json.decode(answer)
        assert r["ok"] is False and r["model_id"] == load_model(first).model_id, r
        assert r["error"].startswith(f"{name}.npz: ") and str(tmp_path) not in r["error"], r
        status = status_of(bus, "est")
        assert status.last_reload_error == r["error"]
        assert status.reloads == 0
    assert msgspec.json.decode(query_one(bus, "lpm/@estimator/est/reload", b"a.npz"))["ok"]
    # The daemon's high-water mark: the reloads refused cost no memory to speak of
    # (a 512 MiB bomb read would have raised it by 1 GiB).
    assert vm_hwm(d.pid) - hwm < 32 << 20


def vm_hwm(pid: int) -> int:
    """A process's peak resident memory (Linux), in bytes."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmHWM")
