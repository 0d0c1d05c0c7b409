"""A bus of one's own: every bus has a name (its Zenoh namespace), and two never mix."""

from __future__ import annotations

import json
import re
import time

import pytest
import zenoh

from rt_estimator.bus.session import (
    BUS_ENV,
    BusOptions,
    bus_name,
    check_bus_name,
    child_argv,
    default_bus_name,
    open_session,
    zenoh_config,
)
from rt_estimator.cli.common import bus_options
from rt_estimator.cli.main import build_parser
from rt_estimator.estimation.config import ConfigError, load_config

from .harness import Procs, wait_for


def _plain(hub: str, namespace: str | None = None) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if namespace:
        cfg.insert_json5("namespace", json.dumps(namespace))
    cfg.insert_json5("connect/endpoints", json.dumps([hub]))
    cfg.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    return cfg


def _namespace(opts: BusOptions) -> str | None:
    return json.loads(str(zenoh_config(opts))).get("namespace")


def test_the_default_name_is_the_environments_else_the_login(monkeypatch) -> None:
    monkeypatch.setenv(BUS_ENV, "lab-3")
    assert default_bus_name() == "lab-3" and BusOptions().name == "lab-3"
    assert _namespace(BusOptions()) == "lab-3"
    monkeypatch.delenv(BUS_ENV)
    monkeypatch.setattr("getpass.getuser", lambda: "first.last@LAB")
    assert default_bus_name() == "first.last_LAB"
    monkeypatch.setenv(BUS_ENV, "a/b")
    with pytest.raises(ValueError, match="bus name 'a/b'"):
        default_bus_name()


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "x" * 65, "..", "a b"])
def test_a_bad_name_is_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="bus name"):
        check_bus_name(bad)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["status", "--bus", bad])


def test_the_flag_the_config_and_a_zenoh_file(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv(BUS_ENV, "mine")
    args = build_parser().parse_args(["status", "--bus", "rig-2"])
    assert bus_options(args).name == "rig-2" and _namespace(bus_options(args)) == "rig-2"
    toml = tmp_path / "est.toml"
    toml.write_text('[bus]\nname = "bench"\n')
    assert load_config(toml).bus.options().name == "bench"
    toml.write_text('[bus]\nname = "a/b"\n')
    with pytest.raises(ConfigError, match=r"bus\.name"):
        load_config(toml)
    # A Zenoh config file's own namespace stays unless --bus is given; without one, the name.
    own = tmp_path / "z.json5"
    own.write_text('{ namespace: "theirs", scouting: { multicast: { enabled: false } } }')
    bare = tmp_path / "bare.json5"
    bare.write_text("{ scouting: { multicast: { enabled: false } } }")
    assert _namespace(BusOptions(config_file=str(own))) == "theirs"
    assert _namespace(BusOptions(config_file=str(bare))) == "mine"
    flagged = build_parser().parse_args(["status", "--bus", "rig-2", "--zenoh-config", str(own)])
    assert _namespace(bus_options(flagged)) == "rig-2"
    # A child process joins the same bus.
    assert child_argv(BusOptions(name="rig-2"))[:2] == ["--bus", "rig-2"]


def test_two_buses_on_one_hub_do_not_mix(hub: str) -> None:
    """Sessions of buses a and b dial one hub: each hears its own bus only, with its keys
    unchanged; on the wire (a Zenoh session with no namespace) they are apart by name."""
    heard: dict[str, list[str]] = {"a": [], "b": [], "a2": [], "wire": []}
    listen = BusOptions(listen=(hub,), explicit=frozenset({"listen", "name"}), name="hub")
    with (
        open_session(listen),
        open_session(BusOptions(connect=(hub,), name="a")) as a,
        open_session(BusOptions(connect=(hub,), name="a")) as a2,
        open_session(BusOptions(connect=(hub,), name="b")) as b,
        zenoh.open(_plain(hub)) as wire,
    ):
        assert (bus_name(a), bus_name(b)) == ("a", "b")
        subs = [s.declare_subscriber("lpm/**", lambda x, k=k: heard[k].append(str(x.key_expr)))
                for s, k in ((a, "a"), (a2, "a2"), (b, "b"))]  # fmt: skip
        subs.append(wire.declare_subscriber("**", lambda x: heard["wire"].append(str(x.key_expr))))
        a2.declare_queryable("lpm/@estimator/e/status", lambda q: q.reply(q.key_expr, b"a"))

        def put_both() -> bool:
            a.put("lpm/p1/markers", b"1")
            b.put("lpm/p2/markers", b"2")
            time.sleep(0.05)
            wire = {"a/lpm/p1/markers", "b/lpm/p2/markers"} <= set(heard["wire"])
            return bool(heard["a2"] and heard["b"] and wire)

        assert wait_for(put_both, 10)
        assert set(heard["a"]) == set(heard["a2"]) == {"lpm/p1/markers"}
        assert set(heard["b"]) == {"lpm/p2/markers"}
        assert {"a/lpm/p1/markers", "b/lpm/p2/markers"} <= set(heard["wire"])
        assert [r.ok.payload.to_bytes() for r in a.get("lpm/@estimator/e/status")] == [b"a"]
        assert list(b.get("lpm/@estimator/e/status", timeout=0.5)) == []


def _pouches(sample: zenoh.Sample) -> set[str]:
    if not str(sample.key_expr).startswith("lpm/rig/"):
        return set()
    return {p["pouch"] for p in json.loads(sample.payload.to_bytes())["pouches"]}


def test_two_twins_beside_each_other(hub: str, procs: Procs) -> None:
    """Real processes: two twins on buses a and b through one hub; each start-up line names
    its bus, and a subscriber on a hears only a's pouch."""
    pa = procs.start("simulate", "--pouch", "pa", "--bus", "a", "--listen", hub)
    pb = procs.start("simulate", "--pouch", "pb", "--bus", "b", "--connect", hub)
    seen: dict[str, set[str]] = {"a": set(), "b": set()}
    with (
        open_session(BusOptions(connect=(hub,), name="a")) as a,
        open_session(BusOptions(connect=(hub,), name="b")) as b,
    ):
        for s, k in ((a, "a"), (b, "b")):
            s.declare_subscriber("lpm/**", lambda x, k=k: seen[k].update(_pouches(x)))
        assert wait_for(lambda: seen["a"] and seen["b"], 60), seen
        time.sleep(0.5)
    assert seen == {"a": {"pa"}, "b": {"pb"}}
    for name, p in (("a", pa), ("b", pb)):
        procs.stop(p)
        out = p.stdout.read()
        assert re.search(rf"rt-estimator simulate: bus {name}, listening on ", out), out


def test_zenoh_without_rt_estimator_joins_by_namespace(hub: str) -> None:
    """A plain Zenoh program (examples/, another language) joins a named bus by opening its
    session with the same namespace: the documented way (docs/security.md)."""
    got: list[bytes] = []
    listen = BusOptions(listen=(hub,), explicit=frozenset({"listen"}), name="lab")
    with open_session(listen) as ours, zenoh.open(_plain(hub, "lab")) as theirs:
        theirs.declare_subscriber("lpm/*/estimate", lambda s: got.append(s.payload.to_bytes()))
        assert wait_for(lambda: ours.put("lpm/p/estimate", b"x") or got, 10)
