"""The command line: one table of commands, help and version, errors as one line."""

import subprocess
import sys

from rt_estimator import __version__


def test_version_and_help():
    out = subprocess.run(
        [sys.executable, "-m", "rt_estimator", "--version"], capture_output=True, text=True
    )
    assert out.returncode == 0 and __version__ in out.stdout
    out = subprocess.run(
        [sys.executable, "-m", "rt_estimator", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "schemas" in out.stdout


# ---- issue 17: every failure is one `error:` line and exit 2, never a traceback ----------------

import concurrent.futures  # noqa: E402
import os  # noqa: E402
import signal  # noqa: E402
import socket  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402

from rt_estimator.bus.messages import HeaterCommand, encode  # noqa: E402
from rt_estimator.bus.session import BUS_ENV  # noqa: E402
from rt_estimator.recording.writer import RecordingWriter  # noqa: E402

from .harness import ROOT, free_port, listens, wait_for  # noqa: E402


def cli(*args: str, timeout: float = 60.0, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run([sys.executable, "-m", "rt_estimator", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT, env=env, **kw)  # fmt: skip


def one_error_line(out: subprocess.CompletedProcess) -> str:
    """The one ``error:`` line of a failed command (asserting there is exactly one)."""
    lines = out.stderr.splitlines()
    errors = [line for line in lines if line.startswith("error:")]
    assert out.returncode == 2, (out.returncode, out.stderr)
    assert "Traceback" not in out.stderr and len(errors) == 1, out.stderr
    return errors[0]


@pytest.fixture
def port_in_use():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def test_every_long_running_command_with_a_broken_bus_says_one_error_line(
    tmp_path, model_file, port_in_use
):
    rec = tmp_path / "rec.mcap"
    with RecordingWriter(rec) as w:
        cmd = HeaterCommand(pouch="p1", seq=0, t_ns=1, on=False)
        w.write("lpm/p1/heater", encode(cmd), 1)
    (tmp_path / "mode.json5").write_text('{mode: "bogus"}')
    (tmp_path / "endpoint.json5").write_text('{connect: {endpoints: ["foo/bar"]}}')
    (tmp_path / "broken.json5").write_text("{mode: ")
    commands = {
        "run": ["run", "--model", str(model_file)],
        "record": ["record", str(tmp_path / "out")],
        "replay": ["replay", str(rec), "--wait", "0"],
        "simulate": ["simulate", "--pouch", "p1"],
        "actuate": ["actuate", "--pouch", "p1"],
        "router": ["router"],
        "target": ["target", "500", "--pouch", "p1", "--wait", "0"],
        "grasp": ["grasp", "--target-volume", "500", "--hold", "0"],
    }
    broken = {  # what a user gets wrong, for every command
        "port in use": (["--listen", f"tcp/127.0.0.1:{port_in_use}"], "address already in use"),
        "bad endpoint": (["--connect", "tcp/localhost"], "tcp/HOST:PORT"),
        "bad mode": (["--mode", "bogus"], "invalid choice"),
        "missing config": (["--zenoh-config", str(tmp_path / "nope.json5")], "no such file"),
    }
    in_file = {  # what a Zenoh config file gets wrong: the same path for every command
        "bad mode in config": (["--zenoh-config", str(tmp_path / "mode.json5")], "bogus"),
        "bad endpoint in config": (["--zenoh-config", str(tmp_path / "endpoint.json5")], "foo"),
        "config not JSON5": (["--zenoh-config", str(tmp_path / "broken.json5")], "line 1"),
    }
    runs = [(c, b, *broken[b]) for c in commands for b in broken]
    runs += [(c, b, *in_file[b]) for c in ("run", "simulate") for b in in_file]
    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        # `run` opens the bus before it warms its kernels: a bad bus fails at once
        outs = pool.map(lambda r: cli(*commands[r[0]], *r[2], timeout=60), runs)
        for (command, breakage, _, needle), out in zip(runs, outs, strict=True):
            line = one_error_line(out)
            assert needle in line, (command, breakage, line)


def test_a_bad_estimator_config_is_one_error_line_naming_the_key(tmp_path, model_file):
    cases = {  # every case: tests/test_config.py; here, that the command says it in one line
        "queue = -1": "`queue` = -1: expected `int` >= 1",
        "pouches = ['ok', 'not ok']": "`pouches[1]` = 'not ok'",
        "[bus]\nconnect = ['tcp/localhost']": "`bus.connect[0]`",
    }
    paths = []
    for i, text in enumerate(cases):
        paths.append(tmp_path / f"c{i}.toml")
        paths[-1].write_text(text)
    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        outs = pool.map(lambda p: cli("run", "--model", str(model_file), "--config", str(p)),
                        paths)  # fmt: skip
        for (text, needle), out in zip(cases.items(), outs, strict=True):
            assert needle in one_error_line(out), (text, out.stderr)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["record", "DIR", "--max-mb", "-1"], "--max-mb: must be > 0"),
        (["record", "DIR", "--max-minutes", "0"], "--max-minutes: must be > 0"),
        (["simulate", "--pouch", "a/b"], "--pouch: 'a/b' is not a valid name"),
        (["simulate", "--pouch", "a", "--rate", "nan"], "--rate: expected a finite number"),
        (["actuate", "--pouch", "a", "--heartbeat", "0"], "--heartbeat: must be > 0"),
        (["replay", "x.mcap", "--speed", "-2"], "--speed: must be > 0"),
        (["target", "lots", "--pouch", "a"], "expected a number, got 'lots'"),
        (["run", "--name", "my estimator"], "--name: 'my estimator' is not a valid name"),
        (["train", "x", "-o", "m.npz", "--washout", "-1"], "--washout: must be >= 0"),
    ],
)
def test_a_bad_flag_is_one_error_line_naming_the_flag(tmp_path, args, needle):
    args = [str(tmp_path / "rec") if a == "DIR" else a for a in args]
    assert needle in one_error_line(cli(*args))


def test_flags_replace_only_their_own_keys_of_the_configs_bus(tmp_path):
    from rt_estimator.cli.common import over_config
    from rt_estimator.cli.main import build_parser
    from rt_estimator.estimation.config import load_config

    cfg = tmp_path / "c.toml"
    cfg.write_text('[bus]\nmode = "client"\nconnect = ["tcp/127.0.0.1:7000"]\nlowlatency = true')
    base = load_config(cfg).bus.options()
    args = build_parser().parse_args(["run", "--listen", "tcp/127.0.0.1:7001"])
    bus = over_config(base, args)
    assert bus.listen == ("tcp/127.0.0.1:7001",)
    assert (bus.mode, bus.connect, bus.lowlatency) == ("client", ("tcp/127.0.0.1:7000",), True)
    args = build_parser().parse_args(["run", "--connect", "tcp/127.0.0.1:7002"])
    bus = over_config(base, args)
    assert bus.connect == ("tcp/127.0.0.1:7002",) and bus.mode == "client" and bus.lowlatency


def test_info_into_a_pipe_closed_early_is_quiet(tmp_path):
    rec = tmp_path / "rec.mcap"
    with RecordingWriter(rec) as w:
        for i in range(50):
            w.write(
                f"lpm/p{i}/heater", encode(HeaterCommand(pouch=f"p{i}", seq=0, t_ns=1, on=False)), 1
            )
    files = [str(rec)] * 200  # far more than a pipe buffer holds
    p = subprocess.Popen([sys.executable, "-m", "rt_estimator", "info", *files], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    p.stdout.readline()
    p.stdout.close()  # what `| head -1` does
    err = p.stderr.read()
    assert p.wait(30) == 141 and err == "", err


def test_recover_into_itself_keeps_the_crashed_original(tmp_path):
    from rt_estimator.recording.recover import is_complete

    src = tmp_path / "rec.mcap"
    w = RecordingWriter(src)
    for i in range(100):
        w.write("lpm/p1/heater", encode(HeaterCommand(pouch="p1", seq=i, t_ns=i, on=True)), i)
    w.flush()
    w.abandon()  # no footer: what a kill -9 leaves
    crashed = src.read_bytes()
    assert not is_complete(src)
    out = cli("recover", "-o", str(src), str(src))
    assert out.returncode == 0, out.stderr
    assert is_complete(src)
    assert (tmp_path / "rec.mcap.crashed").read_bytes() == crashed


class Lines:
    """Every stderr line of a process, read by a thread as they come."""

    def __init__(self, p: subprocess.Popen) -> None:
        self.p, self.lines = p, []
        threading.Thread(target=lambda: self.lines.extend(iter(p.stderr.readline, "")),
                         daemon=True).start()  # fmt: skip

    def find(self, text: str, timeout: float = 30.0) -> str | None:
        return wait_for(lambda: next((x for x in self.lines if text in x), None), timeout)


def test_each_service_says_where_it_listens_connects_what_it_serves_and_warns_when_alone(
    sessions, hub, procs, model_file, tmp_path
):
    sessions(listen=True)  # the hub
    nowhere = f"tcp/127.0.0.1:{free_port()}"  # nothing listens here
    router = f"tcp/127.0.0.1:{free_port()}"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.PIPE}
    started = {
        "run": procs.start("run", "--model", str(model_file), "--connect", hub, **quiet),
        "record": procs.start("record", str(tmp_path / "rec"), "--connect", hub, **quiet),
        "actuate": procs.start("actuate", "--pouch", "p1", "--connect", hub, **quiet),
        "router": procs.start("router", "--listen", router, **quiet),
        "simulate": procs.start("simulate", "--pouch", "p1", "--connect", nowhere, **quiet),
    }
    lines = {name: Lines(p) for name, p in started.items()}
    ready = {}
    for name, out in lines.items():
        bus = "every bus" if name == "router" else f"bus {os.environ[BUS_ENV]}"  # it routes all
        line = out.find(f"rt-estimator {name}: {bus}, listening on ")
        assert line and line.rstrip().endswith("; ready"), (name, out.lines)
        ready[name] = line
        port = int(line.split("listening on tcp/127.0.0.1:")[1].split(",")[0])
        assert listens(port), (name, line)  # the port it names is the one it listens on
    assert f"connecting to {hub};" in ready["run"] and 'as "estimator" with model' in ready["run"]
    assert f"listening on {router}, connecting to nothing" in ready["router"]
    assert "recording lpm/**" in ready["record"]
    warning = lines["simulate"].find("warning: nothing answers at", 15)
    assert warning and nowhere in warning and "keeps trying" in warning
    assert started["simulate"].poll() is None  # a warning, not an exit
    time.sleep(1.0)  # the others have had their 3 s too
    for name in ("run", "record", "actuate", "router"):
        assert not any("warning" in x for x in lines[name].lines), (name, lines[name].lines)
    for p in started.values():
        assert procs.stop(p, signal.SIGINT) == 0
