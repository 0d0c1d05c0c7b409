"""One-line summaries of a service's state, for systemd's ``STATUS=`` (``systemctl status``)."""

from __future__ import annotations

from ..bus.messages import Health, RecorderStatus

__all__ = ["health_line", "recorder_line"]


def health_line(h: Health) -> str:
    """What an operator asks first: is it serving, is it refusing, is it recording."""
    refused = sum(h.rejected.values())
    line = (
        f"{h.pouches} pouches, model {h.model_id}: {h.frames_in} frames, "
        f"{h.estimates_out} estimates, {refused} refused, {h.late} late"
    )
    if h.latency.n:
        line += f", p99 {h.latency.p99_us / 1e3:.2f} ms"
    if h.recording is not None:
        line += "; recording " + ("ok" if h.recording.ok else f"FAILING: {h.recording.error}")
    return line


def recorder_line(s: RecorderStatus) -> str:
    state = f"into {s.file}" if s.ok else f"FAILING: {s.error}"
    line = f"recording {state}: {s.messages} messages, {s.lost} lost"
    if s.deleted_files or s.kept_bytes:
        line += f"; {s.kept_bytes / 2**20:.1f} MiB kept, {s.deleted_files} files deleted"
    return line
