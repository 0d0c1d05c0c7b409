"""Security defaults: loopback only, no scouting, no pickle; the TLS and ACL examples work."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import pytest

from rt_estimator.bus.messages import (
    MarkerFrame,
    decode,
)

from .harness import (
    free_port,
    listens,
    sockets,
    start_daemon,
    wait_alive,
    wait_for,
)


@pytest.mark.slow
def test_default_config_listens_on_loopback_only_and_does_not_scout(sessions, hub, procs,
                                                                    model_file):  # fmt: skip
    """The real sockets of a daemon and a twin started with nothing but where the hub is."""
    import ipaddress

    bus = sessions(listen=True)
    d = start_daemon(procs, hub, model_file)
    twin = procs.start("simulate", "--pouch", "s1", "--connect", hub)
    assert wait_alive(bus)
    assert wait_for(lambda: any(s[3] == "ESTABLISHED" for s in sockets(twin.pid)), 20)
    for p in (d, twin):
        held = sockets(p.pid)
        listening = [(a, port) for proto, a, port, state in held if state == "LISTEN"]
        assert listening, held
        assert all(ipaddress.ip_address(a).is_loopback for a, _ in listening), held
        assert not [s for s in held if s[0].startswith("udp")], held  # no multicast scouting


def test_no_pickle_anywhere():
    """No module of the package, its tests or benchmarks can unpickle anything."""
    import ast

    from .harness import ROOT

    unsafe_modules = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "joblib", "shelve"}
    problems = []
    for path in sorted(ROOT.glob("rt_estimator/**/*.py")) + sorted(ROOT.glob("tests/**/*.py")) + \
            sorted(ROOT.glob("bench/**/*.py")) + sorted(ROOT.glob("examples/**/*.py")):  # fmt: skip
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            where = f"{path.relative_to(ROOT)}:{getattr(node, 'lineno', '?')}"
            if isinstance(node, ast.Import | ast.ImportFrom):
                names = [a.name for a in node.names] + [getattr(node, "module", None) or ""]
                if {n.split(".")[0] for n in names} & unsafe_modules:
                    problems.append(f"{where}: imports {', '.join(names)}")
            elif isinstance(node, ast.Call):
                func = ast.unparse(node.func)
                kw = {k.arg: k.value for k in node.keywords}
                pickle_kw = kw.get("allow_pickle")
                if pickle_kw is not None and not (
                    isinstance(pickle_kw, ast.Constant) and pickle_kw.value is False
                ):
                    problems.append(f"{where}: {func}(allow_pickle={ast.unparse(pickle_kw)})")
                if func in ("np.load", "numpy.load") and pickle_kw is None:
                    problems.append(f"{where}: {func} without allow_pickle=False")
                if func.endswith(("read_pickle", "to_pickle", "torch.load")):
                    problems.append(f"{where}: {func}")
    assert not problems, "\n".join(problems)


def make_certificates(directory: Path) -> Path:
    """A CA and one node key and certificate for 127.0.0.1/localhost, as README shows."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    certs = directory / "certs"
    certs.mkdir()
    ext = certs / "node.ext"
    ext.write_text("basicConstraints=CA:FALSE\nsubjectAltName=IP:127.0.0.1,DNS:localhost\n"
                   "extendedKeyUsage=serverAuth,clientAuth\n")  # fmt: skip
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    for cmd in (
        ["req", "-x509", *ec, "-keyout", "ca-key.pem", "-out", "ca.pem", "-days", "2",
         "-subj", "/CN=rt-estimator test CA"],
        ["req", *ec, "-keyout", "node-key.pem", "-out", "node.csr", "-subj", "/CN=localhost"],
        ["x509", "-req", "-in", "node.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem",
         "-CAcreateserial", "-out", "node.pem", "-days", "2", "-extfile", "node.ext"],
    ):  # fmt: skip
        subprocess.run(["openssl", *cmd], cwd=certs, check=True, capture_output=True)
    return certs


def client_session(endpoint: str, config_file: Path | None = None):
    from rt_estimator.bus.session import BusOptions, open_session

    explicit = frozenset({"mode", "connect"})
    return open_session(BusOptions(mode="client", connect=(endpoint,),
                                   config_file=str(config_file) if config_file else None,
                                   explicit=explicit))  # fmt: skip


@pytest.mark.slow
def test_two_processes_talk_over_tls_with_the_example_config(procs, tmp_path, monkeypatch):
    """examples/zenoh-tls.json5 as is: a router and a twin talk over mTLS on tls/127.0.0.1;
    plain tcp and a client without a certificate are turned away."""
    import zenoh

    from .harness import ROOT

    example = ROOT / "examples" / "zenoh-tls.json5"
    make_certificates(tmp_path)
    monkeypatch.chdir(tmp_path)  # the example's certificate paths are relative
    endpoint = f"tls/127.0.0.1:{free_port()}"
    tls = ["--zenoh-config", str(example)]
    r = procs.start("router", *tls, "--listen", endpoint, cwd=tmp_path)
    assert wait_for(lambda: listens(int(endpoint.rsplit(":", 1)[1])), 20, 0.02)
    sim = procs.start("simulate", "--pouch", "t1", "--per-pouch", *tls, "--mode", "client",
                      "--connect", endpoint, cwd=tmp_path)  # fmt: skip
    with client_session(endpoint, example) as s:
        sub = s.declare_subscriber("lpm/t1/markers", zenoh.handlers.RingChannel(8))
        frame = wait_for(sub.try_recv, 30)
        assert frame and decode(MarkerFrame, frame.payload.to_bytes()).pouch == "t1"
    assert not [s for s in sockets(sim.pid) if s[3] == "LISTEN"]  # a client listens nowhere
    assert {(a, port) for _, a, port, state in sockets(r.pid) if state == "LISTEN"} == {
        ("127.0.0.1", int(endpoint.rsplit(":", 1)[1]))
    }
    with pytest.raises(ValueError, match="cannot connect to a router at"):
        client_session(endpoint.replace("tls/", "tcp/")).close()
    no_cert = tmp_path / "ca-only.json5"
    no_cert.write_text('{transport: {link: {tls: {root_ca_certificate: "certs/ca.pem"}}}}')
    with pytest.raises(ValueError, match="cannot connect to a router at"):
        client_session(endpoint, no_cert).close()


@pytest.mark.slow
def test_access_control_example_lets_only_the_actuator_drive_heaters(procs, tmp_path,
                                                                     monkeypatch):  # fmt: skip
    """examples/zenoh-acl.json5 as is: the actuator's heater commands are delivered, the same
    command from another user is not (its frames are), and strangers cannot connect."""

    from .harness import ROOT

    (tmp_path / "zenoh-users.txt").write_text("actuator:act-pw\nrig:rig-pw\n")
    users = {}
    for user in ("actuator", "rig"):
        users[user] = tmp_path / f"{user}.json5"
        users[user].write_text(
            f'{{transport: {{auth: {{usrpwd: {{user: "{user}", password: "{user[:3]}-pw"}}}}}}}}'
        )
    monkeypatch.chdir(tmp_path)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs.start("router", "--zenoh-config", str(ROOT / "examples" / "zenoh-acl.json5"),
                "--listen", endpoint, cwd=tmp_path)  # fmt: skip
    assert wait_for(lambda: listens(port), 20, 0.02)
    with (
        client_session(endpoint, users["rig"]) as watcher,
        client_session(endpoint, users["rig"]) as rogue,
    ):
        heard = []
        watcher.declare_subscriber("lpm/**", lambda s: heard.append(str(s.key_expr)))
        procs.start("actuate", "--pouch", "a1", "--schedule", "40:5", "--zenoh-config",
                    str(users["actuator"]), "--mode", "client", "--connect", endpoint,
                    cwd=tmp_path)  # fmt: skip
        assert wait_for(lambda: "lpm/a1/heater" in heard, 30), "the actuator was not heard"
        for _ in range(20):
            rogue.put("lpm/a2/heater", b'{"pouch": "a2", "seq": 0, "t_ns": 1, "on": true}')
            rogue.put("lpm/a2/markers", b"{}")
            time.sleep(0.01)
        assert wait_for(lambda: heard.count("lpm/a2/markers") == 20, 5)
        assert "lpm/a2/heater" not in heard
    with pytest.raises(ValueError, match="cannot connect to a router at"):
        client_session(endpoint).close()  # no credentials
