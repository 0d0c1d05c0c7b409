"""NatNet bridge benchmark: packet → published latency, CPU and loss at 120 Hz, where time goes.

    python bench/bench_natnet.py [--seconds 10] [--pouches 2,200]

1. **Per frame, in process** (no network), for N pouches and bitstreams 3.1 and 4.1:
   decode, scene conversion, mapping, JSON, the whole path; beside two baselines
   measured in the same run: a straightforward per-marker decoder (``struct.unpack``
   per marker, as OptiTrack's Python sample does) and building the same RigFrame as
   Python objects and encoding it with msgspec (what the bridge did before its JSON
   kernel). Then cProfile's top functions for the largest N.
2. **Live**: an emulated Motive streams N-pouch frames at 120 Hz (unicast UDP, loopback)
   to ``rt-estimator capture natnet``, a real process; a subscriber in this process
   takes the rig frames. Beside it, in the same run, a bare relay process (receive the
   UDP packet, put it on Zenoh, nothing else): the floor for any bridge. Reported:
   kernel receive time of the packet → the subscriber has the sample (both carry the
   kernel timestamp, so the two are measured alike), the bridge's own receive → put
   (from its status), CPU of the bridge process (cores, from /proc), and loss.

Targets (issue 15): receive → published p50 ≤ 100 µs, p99 ≤ 500 µs; 200 pouches at 120 Hz
with no loss at ≤ 0.3 core. Writes bench/results/natnet.json and natnet.md.
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import io
import os
import pstats
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cpu_seconds, serve, table, tails, write

from rt_estimator.bus.keys import bridge_key
from rt_estimator.bus.messages import BridgeStatus, RigFrame, RigPouch, encode
from rt_estimator.bus.session import BusOptions, open_session
from rt_estimator.cli.common import add_bus_arguments
from rt_estimator.rig.bridge import Bridge
from rt_estimator.rig.natnet import (
    NAT_FRAMEOFDATA,
    LayoutCache,
    decode_frame,
    encode_connect,
)
from rt_estimator.rig.natnet_emulator import NatNetServer, labeled_markers, pouch_scene
from rt_estimator.rig.natnet_source import NatNetOptions, NatNetSource, scene_frame
from rt_estimator.rig.rigfile import parse_rig

ROOT = Path(__file__).resolve().parent.parent
RATE_HZ = 120
RELAY_KEY = "bench/natnet/relay"
_T = struct.Struct("<q")
_TS = struct.Struct("@qq")


# ---- 1. per frame, in process ------------------------------------------------------------------


def naive_decode(packet: bytes, version: tuple[int, int]) -> tuple[list, list]:
    """Marker sets and labelled markers the way the samples read them: one unpack per value."""
    sized = version >= (4, 1)
    off = 8
    (n,) = struct.unpack_from("<i", packet, off)
    off += 8 if sized else 4
    sets = []
    for _ in range(n):
        end = packet.index(b"\0", off)
        name = packet[off:end].decode()
        off = end + 1
        (k,) = struct.unpack_from("<i", packet, off)
        off += 4
        markers = []
        for _ in range(k):
            markers.append(struct.unpack_from("<fff", packet, off))
            off += 12
        sets.append((name, markers))
    for _ in range(2):  # unlabelled markers, rigid bodies (empty here)
        off += 8 if sized else 4
    off += 8 if sized else 4  # skeletons
    if sized:
        off += 8  # assets
    (n,) = struct.unpack_from("<i", packet, off)
    off += 8 if sized else 4
    labeled = []
    for _ in range(n):
        labeled.append(struct.unpack_from("<ifffhf", packet, off))
        off += 26
    return sets, labeled


def median_us(fn, n: int) -> float:
    fn()
    out = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        t = clock()
        fn()
        out[i] = clock() - t
    return float(np.median(out) / 1e3)


def cold_us(fn, n: int) -> float:
    """Median time of ``fn`` called at the rig's cadence (one call per 1/120 s, asleep between)."""
    fn()
    out = np.empty(n)
    for i in range(n):
        time.sleep(1.0 / RATE_HZ)
        t = time.perf_counter_ns()
        fn()
        out[i] = time.perf_counter_ns() - t
    return float(np.median(out) / 1e3)


def motive_packet(n_pouch: int, version: tuple[int, int]) -> tuple:
    """A frame as Motive streams it: the marker sets, and each of their markers labelled too."""
    scene = pouch_scene(n_pouch, version)
    ids = [(i + 1) << 16 | (j + 1) for i in range(n_pouch) for j in range(5)]
    lab = labeled_markers(ids, scene.positions.reshape(-1, 3))
    return scene, scene.frame(1, labeled=lab, mid_exposure=1, transmit=1)  # t_ns = rx time


def measure_case(n_pouch: int, version: tuple[int, int], repeats: int, cold: int) -> dict:
    scene, packet = motive_packet(n_pouch, version)
    bridge = Bridge(parse_rig(scene.rig_toml(publish="rig")))
    both = Bridge(parse_rig(scene.rig_toml(publish="both")))
    cache = LayoutCache()
    f = decode_frame(packet, version, cache)
    s = scene_frame(f, 10**18, 10_000_000, 500_000_000)
    m = bridge.mapper
    m.map(s, None, 0, bridge.markers)
    k = [0]

    def whole(b: Bridge = bridge):
        k[0] += 1
        sf = scene_frame(decode_frame(packet, version, cache), 10**18 + k[0], 10_000_000, 10**9)
        sf.number = k[0]
        return b.handle(sf)

    def objects():  # the RigFrame as Python objects, then msgspec
        lists = np.round(m.pos, 4).tolist()
        for p, q in zip(*np.nonzero(m.unseen), strict=True):
            lists[p][q] = None
        pouches = [RigPouch(pouch=i, markers=lists[p]) for p, i in enumerate(bridge.ids)]
        return encode(RigFrame(rig="bench", seq=1, t_ns=1, pouches=pouches))

    frame_struct = msgspec.json.decode(objects(), type=RigFrame)
    n = repeats if n_pouch <= 20 else max(100, repeats // 10)
    return {
        "pouches": n_pouch,
        "version": f"{version[0]}.{version[1]}",
        "packet_bytes": len(packet),
        "rig_frame_bytes": len(whole().rig),
        "decode_us": median_us(lambda: decode_frame(packet, version, cache), n),
        "decode_no_cache_us": median_us(lambda: decode_frame(packet, version), n),
        "scene_us": median_us(lambda: scene_frame(f, 10**18, 10_000_000, 10**9), n),
        "map_us": median_us(lambda: m.map(s, None, 0, bridge.markers), n),
        "whole_rig_us": median_us(whole, n),
        "whole_both_us": median_us(lambda: whole(both), n),
        "whole_rig_cold_us": cold_us(whole, cold),
        "baseline_naive_decode_us": median_us(lambda: naive_decode(packet, version), n),
        "baseline_objects_json_us": median_us(objects, n),
        "floor_msgspec_encode_us": median_us(lambda: encode(frame_struct), n),
    }


def profile_whole(n_pouch: int) -> str:
    scene, packet = motive_packet(n_pouch, (4, 1))
    bridge, cache = Bridge(parse_rig(scene.rig_toml(publish="rig"))), LayoutCache()
    pr = cProfile.Profile()
    pr.enable()
    for k in range(300):
        sf = scene_frame(decode_frame(packet, (4, 1), cache), 10**18 + k, 10_000_000, 10**9)
        sf.number = k
        bridge.handle(sf)
    pr.disable()
    text = io.StringIO()
    pstats.Stats(pr, stream=text).sort_stats("tottime").print_stats(10)
    lines = text.getvalue().splitlines()
    start = next(i for i, line in enumerate(lines) if "ncalls" in line)
    root = str(ROOT) + "/"  # paths as the repository names them, not as this machine does
    return "\n".join(line.rstrip().replace(root, "") for line in lines[start : start + 11])


def in_process(pouches: list[int], repeats: int, cold: int) -> tuple[dict, str]:
    results = {
        f"{n}/{v[0]}.{v[1]}": measure_case(n, v, repeats, cold)
        for n in pouches
        for v in ((3, 1), (4, 1))
    }
    return results, profile_whole(max(pouches))


# ---- 2. live -----------------------------------------------------------------------------------


def relay(session, stop, zenoh, command_port: int) -> None:
    """The floor: a NatNet client that puts every packet on Zenoh as it is, with its rx time."""
    pub = session.declare_publisher(RELAY_KEY)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, 35, 1)  # SO_TIMESTAMPNS, as the bridge does
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    sock.bind(("127.0.0.1", 0))
    buf = bytearray(65536)
    view = memoryview(buf)
    anc = socket.CMSG_SPACE(16)
    with sock:
        sock.sendto(encode_connect(), ("127.0.0.1", command_port))
        while not stop.is_set():
            if not select.select([sock], [], [], 0.1)[0]:
                continue
            n, ancdata, _flags, _addr = sock.recvmsg_into([view], anc)
            rx = 0
            for _level, _kind, data in ancdata:
                sec, nsec = _TS.unpack_from(data)
                rx = sec * 1_000_000_000 + nsec
            if n >= 2 and buf[0] == NAT_FRAMEOFDATA:
                pub.put(_T.pack(rx or time.time_ns()) + bytes(view[:n]))


def stages(command_port: int, n_pouch: int, hub: str) -> None:
    """The bridge's loop with a clock between its stages (a child process; prints JSON at exit)."""
    import json

    scene, _ = motive_packet(n_pouch, (4, 1))
    opts = NatNetOptions(
        server="127.0.0.1", local="127.0.0.1", multicast=False, command_port=command_port
    )
    bridge = Bridge(parse_rig(scene.rig_toml(rig="bench", publish="rig")))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    rec = []
    with open_session(BusOptions(connect=(hub,))) as session, NatNetSource(opts) as src:
        pub = session.declare_publisher("lpm/rig/bench/markers")
        while not stop.is_set():
            f = src.poll(0.1)
            if f is None:
                continue
            t1 = time.time_ns()
            out = bridge.handle(f, src.model, src.model_version)
            t2 = time.time_ns()
            pub.put(out.rig)
            rec.append((t1 - f.rx_ns, t2 - t1, time.time_ns() - t2))
    a = np.array(rec[2 * RATE_HZ :], np.float64).reshape(-1, 3) / 1e3
    names = ("receive_decode", "handle", "put")
    out = {f"{nm}_p50_us": float(np.median(a[:, i])) for i, nm in enumerate(names)}
    out |= {f"{nm}_p99_us": float(np.percentile(a[:, i], 99)) for i, nm in enumerate(names)}
    total = a.sum(axis=1)
    out |= {
        "total_p50_us": float(np.median(total)),
        "total_p99_us": float(np.percentile(total, 99)),
    }
    print("STAGES " + json.dumps(out), flush=True)


class Subscriber:
    """Takes samples in its own thread; records when each arrived and the rx time it carries."""

    def __init__(self, session, key: str, relay_format: bool) -> None:
        import zenoh

        self.sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(1 << 16))
        self.relay_format = relay_format
        self.samples: list[tuple[int, int]] = []
        self.recording = False
        self._t = msgspec.json.Decoder(type=_Stamp)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while True:
            try:
                sample = self.sub.recv()
            except Exception:  # the session closed
                return
            now = time.time_ns()
            if not self.recording:
                continue
            payload = sample.payload.to_bytes()
            t = _T.unpack_from(payload)[0] if self.relay_format else self._t.decode(payload).t_ns
            self.samples.append((now, t))


class _Stamp(msgspec.Struct):
    t_ns: int


def stream(server: NatNetServer, packet: bytes, seconds: float, number: list[int]) -> int:
    """Send ``packet`` (frame number patched) at 120 Hz for ``seconds``; returns how many."""
    template = bytearray(packet)
    period = 1.0 / RATE_HZ
    start = time.perf_counter()
    sent = 0
    while True:
        due = start + sent * period
        now = time.perf_counter()
        if now - start >= seconds:
            return sent
        if due > now:
            time.sleep(due - now)
        struct.pack_into("<i", template, 4, number[0])
        number[0] += 1
        server.send(bytes(template))
        sent += 1


def live_case(kind: str, n_pouch: int, publish: str, seconds: float, hub: str, tmp: Path) -> dict:
    scene, packet = motive_packet(n_pouch, (4, 1))
    rig_file = tmp / f"rig-{n_pouch}.toml"
    rig_file.write_text(scene.rig_toml(rig="bench", publish=publish))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    statuses: list[BridgeStatus] = []
    with (
        NatNetServer((4, 1), model_def=scene.model_def()) as server,
        open_session(BusOptions(listen=(hub,), explicit=frozenset({"listen"}))) as session,
    ):
        import zenoh

        if kind == "relay":
            argv = [sys.executable, __file__, "--relay", str(server.command_port), "--connect", hub]
            sub = Subscriber(session, RELAY_KEY, relay_format=True)
        elif kind == "stages":
            argv = [sys.executable, __file__, "--stages", str(server.command_port), str(n_pouch),
                    "--connect", hub]  # fmt: skip
            sub = Subscriber(session, "lpm/rig/bench/markers", relay_format=False)
        else:
            argv = [sys.executable, "-m", "rt_estimator", "capture", "natnet", "--rig",
                    str(rig_file), "--server", "127.0.0.1", "--local", "127.0.0.1", "--unicast",
                    "--command-port", str(server.command_port), "--name", "bench",
                    "--connect", hub]  # fmt: skip
            sub = Subscriber(session, "lpm/rig/bench/markers", relay_format=False)
        status_sub = session.declare_subscriber(
            bridge_key("bench", "status"), zenoh.handlers.RingChannel(1000)
        )
        proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
        try:
            if not server.wait_for_client(60):
                raise RuntimeError(f"{kind} did not connect")
            number = [1000]
            stream(server, packet, 1.5, number)  # warm-up: connections, caches, the model
            sub.recording = True
            cpu0, wall0 = cpu_seconds(proc.pid), time.monotonic()
            sent = stream(server, packet, seconds, number)
            cpu1, wall1 = cpu_seconds(proc.pid), time.monotonic()
            time.sleep(0.5)
            sub.recording = False
            while (s := status_sub.try_recv()) is not None:
                statuses.append(msgspec.json.decode(s.payload.to_bytes(), type=BridgeStatus))
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                stdout, _ = proc.communicate(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                stdout, _ = proc.communicate()
    lat = np.array([now - t for now, t in sub.samples], np.int64)
    out = {
        "kind": kind,
        "pouches": n_pouch,
        "publish": publish if kind != "relay" else "-",
        "seconds": seconds,
        "sent": sent,
        "received": len(sub.samples),
        "lost": max(0, sent - len(sub.samples)),
        "cpu_cores": (cpu1 - cpu0) / (wall1 - wall0),
        "packet_bytes": len(packet),
        "rx_to_subscriber": tails(lat),
    }
    for line in stdout.splitlines():
        if line.startswith("STAGES "):
            out["stages"] = msgspec.json.decode(line[7:])
    windows = [s for s in statuses if s.latency.n > RATE_HZ // 2]
    if windows:
        last = statuses[-1]
        out["bridge_rx_to_put"] = {
            "p50_us_median_of_windows": float(np.median([w.latency.p50_us for w in windows])),
            "p99_us_worst_window": float(max(w.latency.p99_us for w in windows)),
            "p99_us_median_of_windows": float(np.median([w.latency.p99_us for w in windows])),
            "windows": len(windows),
        }
        out["bridge_status"] = {
            "frames_in": last.frames_in,
            "frames_out": last.frames_out,
            "pouch_frames_out": last.pouch_frames_out,
            "dropped": last.dropped,
            "markers": last.markers,
        }
    return out


# ---- report ------------------------------------------------------------------------------------


def report(per_frame: dict, profile: str, live: list[dict]) -> str:
    rows = []
    for r in per_frame.values():
        rows.append([r["pouches"], r["version"], r["packet_bytes"], r["decode_us"],
                     r["decode_no_cache_us"], r["baseline_naive_decode_us"], r["map_us"],
                     r["whole_rig_us"], r["whole_rig_cold_us"], r["whole_both_us"],
                     r["baseline_objects_json_us"], r["floor_msgspec_encode_us"]])  # fmt: skip
    t1 = table(
        ["pouches", "NatNet", "packet B", "decode µs", "decode, no layout cache", "baseline: "
         "per-marker unpack", "map µs", "whole path, rig µs", "same, at 120 Hz (cold)",
         "whole path, both µs",
         "baseline: RigFrame as objects + msgspec", "floor: msgspec encode only"],
        rows,
    )  # fmt: skip
    rows = []
    for r in live:
        e2e, b = r["rx_to_subscriber"], r.get("bridge_rx_to_put", {})
        rows.append([r["kind"], r["pouches"], r["publish"], e2e.get("p50_us", float("nan")),
                     e2e.get("p99_us", float("nan")), b.get("p50_us_median_of_windows", "-"),
                     b.get("p99_us_median_of_windows", "-"), b.get("p99_us_worst_window", "-"),
                     r["cpu_cores"], r["sent"], r["lost"]])  # fmt: skip
    stage_keys = [f"{st}_{q}_us" for q in ("p50", "p99") for st in ("receive_decode", "handle",
                  "put", "total")]  # fmt: skip
    rows3 = [[r["pouches"], *(r["stages"][k] for k in stage_keys)] for r in live if "stages" in r]
    t3 = table(
        ["pouches", "rx → decoded p50 µs", "map + JSON p50", "put p50", "total p50",
         "rx → decoded p99", "map + JSON p99", "put p99", "total p99"],
        rows3,
    ) if rows3 else ""  # fmt: skip
    t2 = table(
        ["process", "pouches", "publish", "rx → subscriber p50 µs", "p99 µs",
         "bridge rx → put p50 µs", "p99 µs (median window)", "p99 µs (worst window)", "CPU cores",
         "frames sent", "lost"],
        rows,
    )  # fmt: skip
    return f"""
## Per frame, in process (medians)

Decode includes the layout cache hit (the marker-set walk is skipped while names and counts
are unchanged); "whole path" is decode → scene frame → map → JSON (rig: one RigFrame; both:
plus one MarkerFrame per pouch). Back-to-back calls keep the caches hot; "at 120 Hz (cold)"
calls once per 1/120 s, as a rig does, and on a shared machine finds them cold. Frames carry
every marker twice, as Motive streams them (in the marker sets and as labelled markers).

{t1}

cProfile, whole path, largest rig (top functions by own time, 300 frames):

```
{profile}
```

## Live at 120 Hz (unicast loopback, real processes)

"rx" is the kernel's receive time of the NatNet packet (SO_TIMESTAMPNS) in the bridge or
relay process; "rx → subscriber" ends when a subscriber in another process has the sample.
The relay (receive, put the packet as it is) is the floor for any bridge, measured in the
same run. "bridge rx → put" is the bridge's own measure (status, per 1 s window).

{t2}

Where the time goes live (the bridge's loop with a clock between its stages, a child
process streamed at 120 Hz; rx → decoded includes waking up, the receive and the decode):

{t3}

Targets: rx → published p50 ≤ 100 µs, p99 ≤ 500 µs; 200 pouches at 120 Hz, no loss, ≤ 0.3 core.
"""


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, default=10.0, help="measured streaming per live case")
    ap.add_argument("--pouches", default="2,200", help="rig sizes (comma-separated)")
    ap.add_argument("--repeats", type=int, default=3000, help="calls per in-process measurement")
    ap.add_argument("--relay", type=int, metavar="COMMAND_PORT", help=argparse.SUPPRESS)
    ap.add_argument(
        "--stages", nargs=2, metavar=("COMMAND_PORT", "POUCHES"), help=argparse.SUPPRESS
    )
    add_bus_arguments(ap)
    args = ap.parse_args()
    if args.relay:
        serve(args, lambda s, stop, zenoh: relay(s, stop, zenoh, args.relay))
        return 0
    if args.stages:
        stages(int(args.stages[0]), int(args.stages[1]), args.connect[0])
        return 0
    pouches = [int(p) for p in args.pouches.split(",")]
    per_frame, profile = in_process(pouches, args.repeats, int(2 * RATE_HZ))
    print(msgspec.json.format(msgspec.json.encode(per_frame)).decode())
    live = []
    with tempfile.TemporaryDirectory() as tmp:
        for n_pouch in pouches:
            cases = (("relay", "-"), ("bridge", "rig"), ("bridge", "both"), ("stages", "rig"))
            for kind, publish in cases:
                hub = f"tcp/127.0.0.1:{_free_port()}"
                case = live_case(kind, n_pouch, publish, args.seconds, hub, Path(tmp))
                print({k: v for k, v in case.items() if k != "bridge_status"}, flush=True)
                live.append(case)
    result = {"per_frame": per_frame, "profile": profile, "live": live, "rate_hz": RATE_HZ}
    js, md = write("natnet", "NatNet capture bridge", result, report(per_frame, profile, live))
    print(f"wrote {js} and {md}")
    return 0


def _free_port() -> int:
    with contextlib.closing(socket.socket()) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


if __name__ == "__main__":
    sys.exit(main())
