"""Recording benchmark: MCAP write speed, bytes per message, read-back speed.

    .venv/bin/python bench/bench_record.py [--n 100000] [--repeats 3]

Realistic payloads (a noisy MarkerFrame, an Estimate with three horizons), rotation
off. For each case: messages per second through ``RecordingWriter.write`` (JSON
check + MCAP + zstd) beside the bare ``mcap`` ``Writer.add_message`` measured in
the same run (the floor, and the ratio to it), bytes per message with 1 MiB chunks
(offline writing) and with 1 s chunks at one pouch's live rate (360 msg/s: what
the recorder writes on a rig), then reading back with ``read_raw`` and with
``read_messages`` (decoded). Medians over repeats; the machine is shared, so
compare ratios. Writes ``bench/results/record.json`` and ``record.md``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from rt_estimator.bus.messages import Estimate, MarkerFrame, Prediction, encode
from rt_estimator.recording.reader import read_messages, read_raw
from rt_estimator.recording.writer import RecordingWriter

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write

LIVE_RATE = 360
"""One pouch on a rig: markers, truth (or heater) and estimates at 120 Hz each."""


def payloads(n: int, seed: int = 0) -> dict[str, list[bytes]]:
    """``n`` distinct MarkerFrame and Estimate payloads, noisy like the capture system's."""
    rng = np.random.default_rng(seed)
    rest = np.array([[10, 10, 0], [-10, 10, 0], [0, 0, 3], [-10, -10, 0], [10, -10, 0]], float)
    markers, estimates = [], []
    for i in range(n):
        pts = rest + 250.0 + rng.normal(0, 0.2, rest.shape)
        coords = [tuple(map(float, p)) for p in pts]
        t_ns = 1_800_000_000_000_000_000 + i * 8_333_333
        markers.append(encode(MarkerFrame(pouch="gripper-L", seq=i, t_ns=t_ns, markers=coords)))
        preds = [
            Prediction(
                horizon_frames=h,
                horizon_s=h / 120,
                markers=[tuple(map(float, p + rng.normal(0, 0.05, 3))) for p in pts],
                height_mm=float(rng.normal(1.5, 0.3)),
                volume_ul=float(rng.normal(1400, 300)),
            )
            for h in (12, 30, 60)
        ]
        est = Estimate(
            pouch="gripper-L",
            seq=i,
            t_ns=t_ns,
            publish_ns=t_ns + 180_000,
            model_id="physres-n1000-1a2b3c4d",
            height_mm=float(rng.normal(1.5, 0.3)),
            volume_ul=float(rng.normal(1400, 300)),
            predictions=preds,
        )
        estimates.append(encode(est))
    return {"markers": markers, "estimate": estimates}


def seconds(fn: Callable[[], object]) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def bench_case(name: str, msgs: list[tuple[str, bytes]], tmp: Path, repeats: int) -> dict:
    n = len(msgs)
    path = tmp / f"{name}.mcap"

    def ours(chunk_every: int | None = None) -> None:
        with RecordingWriter(path, {"bench": name}) as w:
            for i, (topic, payload) in enumerate(msgs):
                w.write(topic, payload, 1_000 + i)
                if chunk_every and (i + 1) % chunk_every == 0:
                    w.flush()

    def bare() -> None:
        with open(tmp / "bare.mcap", "wb") as f:
            w = Writer(f, compression=CompressionType.ZSTD)
            w.start()
            schema = w.register_schema("S", "jsonschema", b"{}")
            channels = {t: w.register_channel(t, "json", schema) for t in {t for t, _ in msgs}}
            for i, (topic, payload) in enumerate(msgs):
                w.add_message(channels[topic], 1_000 + i, payload, 1_000 + i)
            w.finish()

    # Ours and the bare writer back to back in each round, so both see the same noise.
    rounds = [(seconds(bare), seconds(ours)) for _ in range(repeats)]
    t_bare = statistics.median(b for b, _ in rounds)
    t_ours = statistics.median(o for _, o in rounds)
    ratio = statistics.median(o / b for b, o in rounds)
    size = path.stat().st_size
    t_live = statistics.median(seconds(lambda: ours(LIVE_RATE)) for _ in range(repeats))
    live_bytes = path.stat().st_size
    ours()  # the file read back below has 1 MiB chunks, as written offline
    counts = []

    def read(reader: Callable) -> None:
        counts.append(sum(1 for _ in reader(path)))

    t_raw = statistics.median(seconds(lambda: read(read_raw)) for _ in range(repeats))
    t_dec = statistics.median(seconds(lambda: read(read_messages)) for _ in range(repeats))
    assert set(counts) == {n}
    payload_bytes = sum(len(p) for _, p in msgs) / n
    return {
        "messages": n,
        "payload_bytes_per_msg": round(payload_bytes, 1),
        "write_msgs_per_s": round(n / t_ours),
        "write_us_per_msg": round(t_ours / n * 1e6, 2),
        "bare_mcap_msgs_per_s": round(n / t_bare),
        "write_cost_vs_bare_mcap": round(ratio, 2),
        "bytes_per_msg_1mib_chunks": round(size / n, 1),
        "bytes_per_msg_1s_chunks_at_360_per_s": round(live_bytes / n, 1),
        "write_msgs_per_s_1s_chunks": round(n / t_live),
        "read_raw_msgs_per_s": round(n / t_raw),
        "read_decoded_msgs_per_s": round(n / t_dec),
    }


def markdown(result: dict) -> str:
    rows = [
        ("payload (bytes/msg)", "payload_bytes_per_msg"),
        ("write, RecordingWriter (msg/s)", "write_msgs_per_s"),
        ("write (µs/msg)", "write_us_per_msg"),
        ("write, bare mcap Writer (msg/s)", "bare_mcap_msgs_per_s"),
        ("cost vs bare mcap, same round (×)", "write_cost_vs_bare_mcap"),
        ("file bytes/msg, 1 MiB chunks", "bytes_per_msg_1mib_chunks"),
        ("file bytes/msg, 1 s chunks at 360 msg/s", "bytes_per_msg_1s_chunks_at_360_per_s"),
        ("write, 1 s chunks (msg/s)", "write_msgs_per_s_1s_chunks"),
        ("read_raw (msg/s)", "read_raw_msgs_per_s"),
        ("read_messages, decoded (msg/s)", "read_decoded_msgs_per_s"),
    ]
    cases = list(result["cases"])
    lines = [
        f"Medians of {result['repeats']} rounds; rotation off.",
        "",
        "| | " + " | ".join(cases) + " |",
        "|---|" + "---:|" * len(cases),
    ]
    for label, key in rows:
        lines.append(
            f"| {label} | " + " | ".join(str(result["cases"][c][key]) for c in cases) + " |"
        )
    mixed = result["cases"]["mixed"]
    mb_hour = mixed["bytes_per_msg_1s_chunks_at_360_per_s"] * LIVE_RATE * 3600 / 2**20
    lines += [
        "",
        f"One pouch live (360 msg/s, 1 s chunks) is ≈ {mb_hour:.0f} MiB per hour on disk.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=100_000, help="messages per case (default 100000)")
    ap.add_argument("--repeats", type=int, default=5, help="rounds per case (default 5)")
    args = ap.parse_args(argv)

    p = payloads(args.n)
    half = args.n // 2
    cases = {
        "markers": [("lpm/gripper-L/markers", x) for x in p["markers"]],
        "estimate": [("lpm/gripper-L/estimate", x) for x in p["estimate"]],
        "mixed": [
            m
            for pair in zip(p["markers"][:half], p["estimate"][:half], strict=True)
            for m in (("lpm/gripper-L/markers", pair[0]), ("lpm/gripper-L/estimate", pair[1]))
        ],
    }
    result: dict = {"repeats": args.repeats, "cases": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name, msgs in cases.items():
            result["cases"][name] = r = bench_case(name, msgs, Path(tmp), args.repeats)
            print(name, json.dumps(r), flush=True)
    write("record", "Recording benchmark", result, markdown(result))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
