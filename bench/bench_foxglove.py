"""What the Foxglove 3D channels cost the recorder, per message, beside the recorder without them.

    .venv/bin/python bench/bench_foxglove.py [--seconds 60] [--repeats 5]

One pouch as a rig records it: noisy twin markers, the twin's truth and an estimate with
the shipped model's four horizons (1, 30, 60, 120 frames), 120 Hz each, in capture-time
order (``--seconds`` of it). Each round writes the same messages through
``RecordingWriter`` three times, back to back so all three see the same noise: without 3D
(the baseline: the recorder as it was), with 3D at the default 30 scenes per second and
source, and with a scene for every message (``scene_hz=0``). Reported: µs per recorded
bus message (median over rounds) and what 3D adds to it, the ratio to the baseline (median
of the per-round ratios), file bytes per message, and the converter alone per kind of
scene. Writes ``bench/results/foxglove.json`` and ``foxglove.md``.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rt_estimator.bus.messages import Estimate, Prediction, Truth, decode, encode
from rt_estimator.plant.capture_model import marker_frame
from rt_estimator.plant.twin import Twin, draw_pouch
from rt_estimator.recording.writer import RecordingWriter
from rt_estimator.viz import foxglove as fx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import table, write

HORIZONS = (1, 30, 60, 120)
T0 = 1_800_000_000_000_000_000
DT = 8_333_333


def messages(seconds: float, seed: int = 0) -> list[tuple[str, bytes, int]]:
    """(topic, payload, log time) of one pouch: markers, truth, estimate per frame."""
    rng = np.random.default_rng(seed)
    twin = Twin(draw_pouch(seed, "gripper-L"), seed=seed, pouch="gripper-L")
    out = []
    for i in range(int(seconds * 120)):
        t_ns = T0 + i * DT
        duty = 1.0 if (i // 1200) % 2 == 0 else 0.0  # 10 s on, 10 s off: it inflates
        f = marker_frame("gripper-L", i, t_ns, twin.step(duty))
        out.append(("lpm/gripper-L/markers", encode(f), t_ns))
        out.append(("lpm/gripper-L/truth", encode(twin.truth("gripper-L", i, t_ns, duty)), t_ns))
        true = np.asarray(twin.true)
        preds = [
            Prediction(horizon_frames=h, horizon_s=h / 120, height_mm=float(rng.normal(1, 0.2)),
                       volume_ul=float(rng.normal(900, 100)),
                       markers=[tuple(map(float, p + rng.normal(0, 0.05, 3))) for p in true])
            for h in HORIZONS
        ]  # fmt: skip
        e = Estimate(pouch="gripper-L", seq=i, t_ns=t_ns, publish_ns=t_ns + 200_000,
                     model_id="physres", height_mm=1.0, volume_ul=900.0,
                     predictions=preds)  # fmt: skip
        out.append(("lpm/gripper-L/estimate", encode(e), t_ns + 200_000))
    return out


def write_all(path: Path, msgs, scene_hz: float | None) -> float:
    conv = fx.Converter(scene_hz=scene_hz) if scene_hz is not None else None
    t = time.perf_counter()
    with RecordingWriter(path, {"bench": "foxglove"}, drawing=conv) as w:
        for topic, payload, log_ns in msgs:
            w.write(topic, payload, log_ns)
    return time.perf_counter() - t


def protobuf_scene(e: Estimate) -> bytes:
    """The predicted shapes of ``e`` (spheres and outline per horizon) built with
    foxglove-schemas-protobuf (Google's protobuf runtime): the other official option."""
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    u = SceneUpdate()
    for k, p in enumerate(e.predictions):
        rgba = fx.horizon_rgba(k, len(e.predictions))
        ent = u.entities.add(frame_id=fx.ROOT_FRAME, id=f"{e.pouch}/predicted {k}")
        ent.timestamp.FromNanoseconds(e.t_ns)
        ent.lifetime.seconds = 1
        line = ent.lines.add(type=LinePrimitive.LINE_LIST, thickness=2.0, scale_invariant=True)
        line.pose.orientation.w = 1.0
        line.color.r, line.color.g, line.color.b, line.color.a = rgba
        line.indices.extend(fx.OUTLINE)
        for m in p.markers:
            x, y, z = m[0] * fx.MM, m[1] * fx.MM, m[2] * fx.MM
            s = ent.spheres.add()
            s.pose.position.x, s.pose.position.y, s.pose.position.z = x, y, z
            s.pose.orientation.w = 1.0
            s.size.x = s.size.y = s.size.z = 0.002
            s.color.r, s.color.g, s.color.b, s.color.a = rgba
            line.points.add(x=x, y=y, z=z)
    return u.SerializeToString()


def shapes_only(e: Estimate) -> bytes:
    """The same as :func:`protobuf_scene`, with foxglove-sdk's types."""
    entities = []
    for k, p in enumerate(e.predictions):
        spheres, lines = fx._shape(p.markers, fx.horizon_colour(k, len(e.predictions)), 0.002)
        entities.append(fx._entity(e.pouch, f"predicted {k}", e.t_ns, spheres, lines))
    return fx.SceneUpdate(entities=entities).encode()


def per_scene(msgs, n: int = 2000) -> dict[str, float]:
    """µs to build and encode one scene of each kind (the converter alone, no decoding)."""
    by = {t.rsplit("/", 1)[1]: p for t, p, _ in msgs[:3]}
    from rt_estimator.bus.messages import MarkerFrame

    f, tr, e = (
        decode(MarkerFrame, by["markers"]),
        decode(Truth, by["truth"]),
        decode(Estimate, by["estimate"]),
    )
    jobs = {
        "measured markers": lambda: fx.markers_scene(f.pouch, f.t_ns, f.markers).encode(),
        "truth": lambda: fx.truth_scene(tr).encode(),
        f"estimate, {len(HORIZONS)} horizons": lambda: fx.estimate_scene(e, f.markers[2]).encode(),
        "predicted shapes only, foxglove-sdk": lambda: shapes_only(e),
    }  # fmt: skip
    if importlib.util.find_spec("foxglove_schemas_protobuf") is not None:  # a dev dependency
        jobs["predicted shapes only, foxglove-schemas-protobuf"] = lambda: protobuf_scene(e)
    out = {}
    for name, job in jobs.items():
        times = []
        for _ in range(5):
            t = time.perf_counter()
            for _ in range(n):
                job()
            times.append((time.perf_counter() - t) / n * 1e6)
        out[name] = round(min(times), 2)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="of one pouch at 120 Hz (60)")
    ap.add_argument("--repeats", type=int, default=5, help="rounds (5)")
    args = ap.parse_args(argv)

    msgs = messages(args.seconds)
    n = len(msgs)
    cases = {"without 3D (baseline)": None, "3D, 30 scenes/s (default)": 30.0,
             "3D, every message": 0.0}  # fmt: skip
    times: dict[str, list[float]] = {c: [] for c in cases}
    sizes: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            for name, hz in cases.items():
                path = Path(tmp) / f"{len(sizes)}.mcap"
                times[name].append(write_all(path, msgs, hz))
                sizes[name] = path.stat().st_size
                path.unlink()
    base = times["without 3D (baseline)"]
    rows, result = [], {"messages": n, "seconds_of_data": args.seconds, "horizons": HORIZONS,
                        "repeats": args.repeats, "cases": {}}  # fmt: skip
    for name, ts in times.items():
        us = statistics.median(ts) / n * 1e6
        ratio = statistics.median(t / b for t, b in zip(ts, base, strict=True))
        added = statistics.median((t - b) / n * 1e6 for t, b in zip(ts, base, strict=True))
        r = {"us_per_msg": round(us, 2), "added_us_per_msg": round(added, 2),
             "ratio_to_baseline": round(ratio, 2), "file_bytes_per_msg": round(sizes[name] / n, 1),
             "cpu_percent_at_360_msg_s": round(us * 360 / 1e4, 2)}  # fmt: skip
        result["cases"][name] = r
        rows.append([name, r["us_per_msg"], r["added_us_per_msg"], r["ratio_to_baseline"],
                     r["file_bytes_per_msg"], r["cpu_percent_at_360_msg_s"]])  # fmt: skip
    result["scene_us"] = per_scene(msgs)
    body = "\n\n".join([
        f"{n} bus messages: {args.seconds:g} s of one pouch (markers, truth and an estimate with "
        f"horizons {', '.join(map(str, HORIZONS))} frames, 120 Hz each), written through "
        f"`RecordingWriter` (zstd, 1 MiB chunks); medians of {args.repeats} rounds, the three "
        "cases back to back in each round.",
        table(["recorder", "µs per bus message", "added by 3D (µs)", "× baseline",
               "file bytes per message", "% of a core at 360 msg/s"], rows),
        "The converter alone, per scene (build + protobuf encode, foxglove-sdk types):",
        table(["scene", "µs"], [[k, v] for k, v in result["scene_us"].items()]),
    ])  # fmt: skip
    write("foxglove", "Foxglove 3D channels: the recorder's added cost", result, body)
    print(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
