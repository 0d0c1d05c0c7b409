"""One-line summaries of a service's state: systemd's ``STATUS=`` and ``rt-estimator status``."""

from __future__ import annotations

from ..bus.messages import BridgeStatus, ControlState, Health, HeaterBridgeStatus, RecorderStatus

__all__ = ["bridge_line", "control_line", "health_line", "heater_line", "recorder_line"]


def health_line(h: Health) -> str:
    """What an operator asks first: is it serving, is it refusing, is it recording."""
    refused = sum(h.rejected.values())
    line = (
        f"{h.pouches} pouches, model {h.model_id}: {h.frames_in} frames, "
        f"{h.estimates_out} estimates, {refused} refused, {h.late} late"
    )
    if h.latency.n:
        line += f", p99 {h.latency.p99_us / 1e3:.2f} ms from capture"
        line += f" ({h.receive_latency.p99_us / 1e3:.2f} ms from receive)"
    if h.recording is not None:
        line += "; recording " + ("ok" if h.recording.ok else f"FAILING: {h.recording.error}")
    return line


def recorder_line(s: RecorderStatus) -> str:
    state = f"into {s.file}" if s.ok else f"FAILING: {s.error}"
    line = f"recording {state}: {s.messages} messages, {s.lost} lost"
    if s.deleted_files or s.kept_bytes:
        line += f"; {s.kept_bytes / 2**20:.1f} MiB kept, {s.deleted_files} files deleted"
    return line


def bridge_line(s: BridgeStatus) -> str:
    """Is the capture system streaming, are the rig's pouches mapped, is anything dropped."""
    state = "streaming" if s.connected else "NOT CONNECTED"
    if not s.connected and s.last_error:
        state += f": {s.last_error}"
    line = (
        f"{s.source} {state}, rig {s.rig}: {s.resolved}/{s.pouches} pouches mapped, "
        f"{s.frames_in} frames in, {s.frames_out} ticks out, {sum(s.dropped.values())} dropped"
    )
    if s.latency.n:
        line += f", p99 {s.latency.p99_us / 1e3:.2f} ms"
    return line


def control_line(s: ControlState) -> str:
    """What the controller steers to, what it sees and what it does with the heater."""
    target = "released" if s.target_ul is None else f"target {s.target_ul:.0f} µL"
    line = (
        f"{s.controller} {s.status}, {target}: measured {s.measured_ul:.0f} µL, "
        f"predicted {s.predicted_ul:.0f} µL, duty {s.duty:.2f}"
    )
    return line + (f" ({s.note})" if s.note else "")


def heater_line(s: HeaterBridgeStatus) -> str:
    """Is the board driven, did its watchdog trip, which heaters are on."""
    state = f"driving {s.port}" if s.connected else f"NOT CONNECTED to {s.port}"
    if s.device_state:
        state += f" ({s.device_state})"
    on = [c.pouch for c in s.channels if c.duty > 0]
    line = f"{state}: {len(s.channels)} channels, on: {', '.join(on) or 'none'}"
    if s.device_faults:
        line += f"; faults: {', '.join(s.device_faults)}"
    if not s.connected and s.last_error:
        line += f"; {s.last_error}"
    return line
