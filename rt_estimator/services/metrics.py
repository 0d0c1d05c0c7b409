"""The daemon's counters as Prometheus metrics, read at each scrape (``run --metrics``).

Nothing is added to the frames path: a scrape reads the counters Health is built from,
and the latency histogram is filled from each Health window by the health thread.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from ..estimation.intake import REJECTIONS, REPAIRS

__all__ = ["DaemonCollector"]


class DaemonCollector:
    """Reads a :class:`.daemon.Daemon`'s counters at each scrape."""

    def __init__(self, daemon: Any) -> None:
        self.daemon = daemon

    def describe(self) -> list:
        return []  # families are made at collect time; nothing to check at registration

    def collect(self) -> Iterator[Any]:
        from prometheus_client.core import (
            CounterMetricFamily,
            GaugeMetricFamily,
            HistogramMetricFamily,
            InfoMetricFamily,
        )

        d = self.daemon
        p = "rt_estimator_"
        labels = ["estimator"]
        name = [d.config.name]

        def counter(key: str, doc: str, value: float) -> Any:
            m = CounterMetricFamily(p + key, doc, labels=labels)
            m.add_metric(name, value)
            return m

        def gauge(key: str, doc: str, value: float) -> Any:
            m = GaugeMetricFamily(p + key, doc, labels=labels)
            m.add_metric(name, value)
            return m

        counts = d.estimator.intake.counts  # a Counter: indexing never inserts, so no race
        yield counter("frames", "Marker frames received (Health.frames_in).", d.frames_in)
        yield counter("estimates", "Estimates published (Health.estimates_out).", d.estimates_out)
        doc = "Frames not estimated, by reason (Health.rejected)."
        refused = CounterMetricFamily(p + "refused", doc, labels=[*labels, "reason"])
        for reason in (*REJECTIONS, "internal_error"):
            refused.add_metric([*name, reason], counts[reason])
        yield refused
        doc = "Frames estimated after a repair, by kind (Health.repaired)."
        repaired = CounterMetricFamily(p + "repaired", doc, labels=[*labels, "kind"])
        for kind in REPAIRS:
            repaired.add_metric([*name, kind], counts[kind])
        yield repaired
        doc = "Heater commands not taken, by reason (Health.heater_refused)."
        heater = CounterMetricFamily(p + "heater_refused", doc, labels=[*labels, "reason"])
        for reason, n in sorted(d.heater_refused.items()):
            heater.add_metric([*name, reason], n)
        yield heater
        yield counter("heater_evicted", "Pouches whose heater commands were forgotten for room "
                      "(Health.heater_evicted).", d.estimator.heater.evicted)  # fmt: skip
        yield counter("slots_evicted", "Silent pouches that gave their slot to a new one "
                      "(Health.evicted).", counts["evicted"])  # fmt: skip
        yield counter("slots_expired", "Pouches forgotten after a long silence (Health.expired).",
                      counts["expired"])  # fmt: skip
        yield counter(
            "missing_frames", "Holes in sequence numbers (Health.missing).", counts["missing"]
        )
        yield counter("late", "Estimates later than the latency budget after receive "
                      "(Health.late).", d.late)  # fmt: skip
        for key_, histogram, doc in (
            ("latency_seconds", d.latency_histogram,
             "Capture to publish latency: the rig and the estimator (Health.latency)."),
            ("receive_latency_seconds", d.receive_latency_histogram,
             "Receive to publish latency: the estimator (Health.receive_latency)."),
        ):  # fmt: skip
            buckets, _, total_s = histogram.snapshot()
            hist = HistogramMetricFamily(p + key_, doc, labels=labels)
            hist.add_metric(name, buckets, total_s)
            yield hist
        yield gauge("pouches", "Pouches being served.", len(d.estimator.pouches))
        yield gauge("uptime_seconds", "Seconds since the daemon started.", d.uptime)
        yield counter("reloads", "Models reloaded.", d.reloads)
        yield gauge(
            "reload_failed",
            "1 if the last reload was refused.",
            int(d.last_reload_error is not None),
        )
        info = InfoMetricFamily(p + "model", "The model being served.", labels=labels)
        info.add_metric(name, {"model_id": d.model_id})
        yield info
        health = d.last_health
        rec = health.recording if health is not None else None
        if rec is not None:
            yield gauge(
                "recorder_ok", "1 while the recorder writes (RecorderStatus.ok).", int(rec.ok)
            )
            yield counter("recorder_messages", "Messages safely in files.", rec.messages)
            yield counter("recorder_lost", "Messages lost (disk full or unwritable).", rec.lost)
            yield counter("recorder_rejected", "Payloads that were not JSON.", rec.rejected)
            yield gauge("recorder_kept_bytes", "Bytes of recordings on disk.", rec.kept_bytes)
            yield counter(
                "recorder_deleted_files", "Files deleted by retention.", rec.deleted_files
            )
            yield counter(
                "recorder_deleted_bytes", "Bytes deleted by retention.", rec.deleted_bytes
            )
