"""Hot reload from the bus (issue 17): by model id or file name from the reload directories only.

A real daemon on a real bus; whoever can reach the bus must not choose what it reads, nor
learn from its answer which files exist elsewhere. SIGHUP reloads the configured file.
"""

from __future__ import annotations

import signal
import zipfile

import msgspec
import numpy as np

from rt_estimator.core.model import save_model

from .harness import make_model, query_one, start_daemon, status_of, wait_alive, wait_for


def ask(bus, payload: str, name: str = "est") -> dict:
    answer = query_one(bus, f"lpm/@estimator/{name}/reload", payload.encode(), timeout=20)
    assert answer is not None, f"no answer to a reload of {payload!r}"
    return msgspec.json.decode(answer)


def object_array_npz(path) -> None:
    """An .npz whose ``header`` is an object array: only pickle could read it (none is written)."""
    with zipfile.ZipFile(path, "w") as z, z.open("header.npy", "w") as f:
        np.lib.format.write_array_header_1_0(
            f, {"descr": "|O", "fortran_order": False, "shape": (1,)}
        )
        f.write(b"\x80\x04not really a pickle.")


def test_reload_takes_ids_and_names_from_the_model_directory_and_nothing_else(
    sessions, hub, procs, tmp_path
):
    bus = sessions(listen=True)
    models, elsewhere = tmp_path / "models", tmp_path / "secret"
    models.mkdir()
    elsewhere.mkdir()
    a, b, c = make_model(seed=1), make_model(seed=2), make_model(seed=3)
    save_model(models / "a.npz", a)
    save_model(models / "b.npz", b)
    save_model(elsewhere / "c.npz", c)
    object_array_npz(models / "evil.npz")
    (models / "link.npz").symlink_to(elsewhere / "c.npz")
    d = start_daemon(procs, hub, models / "a.npz")
    assert wait_alive(bus)

    # By file name (with or without .npz), and by model id: answered with what was loaded.
    r = ask(bus, "b.npz")
    assert r == {"ok": True, "model_id": b.model_id, "file": "b.npz", "by": None, "error": None}
    r = ask(bus, a.model_id)
    assert r["ok"] and r["model_id"] == a.model_id and r["file"] == "a.npz"
    assert ask(bus, "b")["model_id"] == b.model_id

    # Never a path, never outside the directory, and the answers tell nothing of the disk.
    refusals = {
        str(elsewhere / "c.npz"): "not a model id or a file name",
        "../secret/c.npz": "not a model id or a file name",
        "/etc/passwd": "not a model id or a file name",
        "link.npz": "no model file link.npz in the reload directories",  # a symlink out
        c.model_id: f"no model with id {c.model_id} in the reload directories",
        "missing.npz": "no model file missing.npz in the reload directories",
    }
    for asked, why in refusals.items():
        r = ask(bus, asked)
        assert not r["ok"] and why in r["error"], (asked, r)
        assert r["model_id"] == b.model_id  # still serving what it served
        assert str(tmp_path) not in r["error"] and "secret" not in r["error"]
    same = {ask(bus, p)["error"] for p in ("/etc/passwd", "/etc/no-such-file")}
    assert len(same) == 1  # an existing file and a missing one get the same answer

    # A file that does not load: its name only, never numpy's hint to enable pickle.
    r = ask(bus, "evil.npz")
    assert not r["ok"] and r["error"].startswith("evil.npz: ")
    assert (
        "pickle" not in r["error"].replace("holds Python objects", "")
        and str(tmp_path) not in r["error"]
    )
    assert status_of(bus).last_reload_error == r["error"]

    # SIGHUP (and an empty query) reload the configured file, not the last one asked for.
    d2 = make_model(seed=4)
    save_model(models / "a.npz", d2)
    d.send_signal(signal.SIGHUP)
    assert wait_for(lambda: status_of(bus).model_id == d2.model_id, 15)
    assert ask(bus, "b.npz")["ok"]
    r = ask(bus, "")
    assert r["ok"] and r["model_id"] == d2.model_id and r["file"] == "a.npz"
    assert procs.stop(d) == 0


def test_reload_dirs_in_the_config_name_where_reloads_may_come_from(sessions, hub, procs, tmp_path):
    bus = sessions(listen=True)
    served, shelf = tmp_path / "served", tmp_path / "shelf"
    served.mkdir()
    shelf.mkdir()
    first, next_one, beside = make_model(seed=5), make_model(seed=6), make_model(seed=7)
    save_model(served / "m.npz", first)
    save_model(served / "beside.npz", beside)
    save_model(shelf / "next.npz", next_one)
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"reload_dirs = [{str(shelf)!r}]\n")
    d = start_daemon(procs, hub, served / "m.npz", "--config", str(cfg))
    assert wait_alive(bus)
    r = ask(bus, "beside.npz")
    assert not r["ok"] and "no model file beside.npz" in r["error"]
    r = ask(bus, next_one.model_id)
    assert r["ok"] and r["file"] == "next.npz" and r["model_id"] == next_one.model_id
    assert procs.stop(d) == 0
