"""Follow every pouch's estimates, as a controller would: plain Zenoh + JSON, nothing else.

    python examples/subscribe_estimates.py [--bus NAME] [--connect tcp/127.0.0.1:7447]
                                           [--key 'lpm/*/estimate']

The bus's name is its Zenoh namespace (rt-estimator's default: $RT_ESTIMATOR_BUS, else
the login name), so a session opened with that namespace sees the keys as rt-estimator does.

The payload is JSON (schema: schemas/Estimate.json), so the same works from any
Zenoh binding: C, C++, Rust, or zenoh-pico on a microcontroller.
"""

import argparse
import getpass
import json
import os
import time

import zenoh

parser = argparse.ArgumentParser()
parser.add_argument("--bus", default=os.environ.get("RT_ESTIMATOR_BUS") or getpass.getuser())
parser.add_argument("--connect", default="tcp/127.0.0.1:7447")
parser.add_argument("--key", default="lpm/*/estimate")
parser.add_argument("--seconds", type=float, default=0, help="stop after this long (0: never)")
args = parser.parse_args()

config = zenoh.Config()
config.insert_json5("mode", '"peer"')
config.insert_json5("namespace", json.dumps(args.bus))
config.insert_json5("connect/endpoints", json.dumps([args.connect]))
config.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
config.insert_json5("scouting/multicast/enabled", "false")

with zenoh.open(config) as session:
    sub = session.declare_subscriber(args.key, zenoh.handlers.RingChannel(256))
    end = time.monotonic() + args.seconds if args.seconds else float("inf")
    while time.monotonic() < end:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.001)
            continue
        est = json.loads(sample.payload.to_bytes())
        latency_ms = (time.time_ns() - est["t_ns"]) / 1e6
        ahead = ", ".join(
            f"{p['horizon_s']:.2f} s: {p['volume_ul']:7.1f} µL" for p in est["predictions"]
        )
        flags = [k for k, v in est["flags"].items() if v]
        print(
            f"{est['pouch']:>10} #{est['seq']:<7} now {est['volume_ul']:7.1f} µL | {ahead}"
            f" | {latency_ms:.2f} ms {' '.join(flags)}"
        )
