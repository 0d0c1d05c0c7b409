"""The PyPI NatNet clients' decoders on the emulator's packets: where each one is right.

    python bench/natnet_clients.py

Downloads ``natnet``, ``natnetsdk`` and ``new-natnet-client`` with ``pip download --no-deps``
into a temporary directory (nothing is installed), then feeds their frame and model
decoders the packets :mod:`rt_estimator.rig.natnet_emulator` builds for NatNet 3.0, 3.1,
4.0 and 4.1, and the same frames with 5 % of them damaged. Prints, per client and
version, whether the frame number, the frame's flags and Motive's latency came out
right, and which exceptions escaped; our decoder beside them. Not part of the tests: it
needs the network, and third-party code.
"""

from __future__ import annotations

import contextlib
import io
import random
import subprocess
import sys
import tempfile
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np

from rt_estimator.rig.natnet import NatNetError, decode_frame
from rt_estimator.rig.natnet_emulator import labeled_markers, pouch_scene

VERSIONS = [(3, 0), (3, 1), (4, 0), (4, 1)]
CLIENTS = ("natnet", "natnetsdk", "new-natnet-client")


def fetch(where: Path) -> None:
    for name in CLIENTS:
        subprocess.run(
            [sys.executable, "-m", "pip", "download", "--no-deps", "-q", name, "-d", str(where)],
            check=True,
        )
    for wheel in where.glob("*.whl"):
        with zipfile.ZipFile(wheel) as z:
            z.extractall(where / "lib")
    sys.path.insert(0, str(where / "lib"))


def decoders():
    """Each client's frame decoder: packet, version → (frame number, params, latency ticks)."""
    from natnet.data_frame import DataFrame
    from natnet.packet_buffer import PacketBuffer
    from natnet.version import Version
    from natnetsdk.NatNetClient import NatNetClient
    from new_natnet_client.Unpackers import DataUnpackerV3_0, DataUnpackerV4_1

    def natnet(packet, version):
        buf = PacketBuffer(packet)
        buf.read_uint16()
        buf.read_uint16()
        f = DataFrame.read_from_buffer(buf, Version(*version))
        return (
            f.prefix.frame_number,
            f.suffix.param,
            f.suffix.stamp_transmit - f.suffix.stamp_camera_mid_exposure,
        )

    sdk_client = NatNetClient()

    def natnetsdk(packet, version):
        with contextlib.redirect_stdout(io.StringIO()):
            _, m = sdk_client._NatNetClient__unpack_mocap_data(
                packet[4:], len(packet) - 4, *version
            )
        s = m.suffix_data
        return m.prefix_data.frame_number, s.param, s.stamp_transmit - s.stamp_camera_mid_exposure

    def new_natnet_client(packet, version):
        unpacker = DataUnpackerV4_1 if version >= (4, 1) else DataUnpackerV3_0
        m = unpacker.unpack_mocap_data(packet[4:])
        s = m.suffix_data
        return m.prefix_data.frame_number, None, s.stamp_transmit - s.camera_mid_exposure

    def ours(packet, version):
        f = decode_frame(packet, version)
        return f.number, f.params, f.transmit - f.mid_exposure

    return {
        "natnet": natnet,
        "natnetsdk": natnetsdk,
        "new-natnet-client": new_natnet_client,
        "ours": ours,
    }


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        fetch(Path(tmp))
        decs = decoders()
        rng = random.Random(0)
        head = f"{'client':18} {'NatNet':6} {'frame':>5} {'flags':>5} {'latency':>7}"
        print(f"{head}  exceptions other than a clean error, 400 frames, 5 % damaged")
        for version in VERSIONS:
            scene = pouch_scene(3, version)
            lab = labeled_markers([65537, 3], np.ones((2, 3)))
            good = scene.frame(42, labeled=lab, params=0x02, mid_exposure=1000, transmit=21000)
            for name, dec in decs.items():
                try:
                    number, params, latency = dec(good, version)
                    row = [
                        number == 42,
                        params == 0x02 if params is not None else "-",
                        latency == 20000,
                    ]
                except Exception as exc:  # what the clients raise is the point
                    row = [f"{type(exc).__name__}", "", ""]
                escaped: Counter[str] = Counter()
                for _ in range(400):
                    p = bytearray(good)
                    if rng.random() < 0.05:
                        for _ in range(3):
                            p[rng.randrange(4, len(p))] = rng.randrange(256)
                    try:
                        dec(bytes(p), version)
                    except NatNetError:
                        pass
                    except Exception as exc:
                        escaped[type(exc).__name__] += 1
                cells = " ".join(f"{c!s:>5}" for c in row)
                print(f"{name:18} {version[0]}.{version[1]:<4} {cells}  {dict(escaped) or '-'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
