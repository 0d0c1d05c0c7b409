"""Key expressions: the public interface of the bus (the README's key table).

    lpm/<pouch>/markers | heater | estimate | truth | target | control
    lpm/rig/<rig>/markers | estimate
    lpm/@estimator/<name>/health | status | reload,  liveliness lpm/@estimator/<name>
    lpm/@recorder/<name>/status,  liveliness lpm/@recorder/<name>
    lpm/@bridge/<name>/status,  liveliness lpm/@bridge/<name>
    lpm/@heater/<name>/status,  liveliness lpm/@heater/<name>
    liveliness lpm/@controller/<pouch>  (its state: lpm/<pouch>/control)

The MCAP topic of a message is its key, so this grammar also names recordings' channels.
"""

from __future__ import annotations

import re

import msgspec
import zenoh

from .messages import (
    NAME_PATTERN,
    BridgeStatus,
    ControlState,
    Estimate,
    Health,
    HeaterBridgeStatus,
    HeaterCommand,
    MarkerFrame,
    RecorderStatus,
    RigEstimate,
    RigFrame,
    Target,
    Truth,
)

__all__ = [
    "KEY_FAMILIES",
    "NAME_RE",
    "ROOT",
    "TOPICS",
    "TOPIC_TYPES",
    "bridge_key",
    "controller_key",
    "estimator_key",
    "heater_bridge_key",
    "key",
    "message_type",
    "parse_key",
    "parse_rig_key",
    "recorder_key",
    "rig_key",
    "subscription_keys",
    "typed",
]

ROOT = "lpm"
NAME_RE = re.compile(NAME_PATTERN)
TOPIC_TYPES: dict[str, type[msgspec.Struct]] = {
    "markers": MarkerFrame,
    "heater": HeaterCommand,
    "estimate": Estimate,
    "truth": Truth,
    "target": Target,
    "control": ControlState,
}
TOPICS = tuple(TOPIC_TYPES)
RIG_TOPIC_TYPES: dict[str, type[msgspec.Struct]] = {"markers": RigFrame, "estimate": RigEstimate}
"""Topics of a whole rig, ``lpm/rig/<rig>/<topic>``: one message per capture tick."""
SERVICE_TYPES: dict[str, type[msgspec.Struct]] = {
    "@estimator/health": Health,
    "@recorder/status": RecorderStatus,
    "@bridge/status": BridgeStatus,
    "@heater/status": HeaterBridgeStatus,
}
"""``lpm/<service>/<name>/<topic>`` → its message type."""

_NAME = NAME_PATTERN.strip("^$")
_KEY_RE = re.compile(rf"^{ROOT}/({_NAME})/([a-z]+)$")
_RIG_KEY_RE = re.compile(rf"^{ROOT}/rig/({_NAME})/([a-z]+)$")
_SERVICE_KEY_RE = re.compile(rf"^{ROOT}/(@[a-z]+)/{_NAME}/([a-z]+)$")


def _checked(what: str, name: str) -> str:
    if not NAME_RE.match(name):
        raise ValueError(f"invalid {what} {name!r}: expected [A-Za-z0-9_-]+")
    return name


def key(pouch: str, topic: str) -> str:
    """``lpm/<pouch>/<topic>``, checking both parts so a bad id never reaches the bus."""
    if topic not in TOPICS:
        raise ValueError(f"unknown topic {topic!r}: expected one of {', '.join(TOPICS)}")
    return f"{ROOT}/{_checked('pouch id', pouch)}/{topic}"


def parse_key(key_expr: str) -> tuple[str, str] | None:
    """``(pouch, topic)`` of a per-pouch key, or None for anything else."""
    m = _KEY_RE.match(key_expr)
    if m is None or m.group(2) not in TOPICS:
        return None
    return m.group(1), m.group(2)


def rig_key(rig: str, topic: str = "markers") -> str:
    """``lpm/rig/<rig>/<topic>``: one message per capture tick for the whole rig."""
    if topic not in RIG_TOPIC_TYPES:
        raise ValueError(f"unknown rig topic {topic!r}: expected {sorted(RIG_TOPIC_TYPES)}")
    return f"{ROOT}/rig/{_checked('rig name', rig)}/{topic}"


def parse_rig_key(key_expr: str) -> tuple[str, str] | None:
    """``(rig, topic)`` of a rig key, or None for anything else."""
    m = _RIG_KEY_RE.match(key_expr)
    if m is None or m.group(2) not in RIG_TOPIC_TYPES:
        return None
    return m.group(1), m.group(2)


def message_type(key_expr: str) -> type[msgspec.Struct] | None:
    """The message type carried on ``key_expr`` (the MCAP topic name), or None if unknown."""
    if (parsed := parse_key(key_expr)) is not None:
        return TOPIC_TYPES[parsed[1]]
    if (parsed := parse_rig_key(key_expr)) is not None:
        return RIG_TOPIC_TYPES[parsed[1]]
    m = _SERVICE_KEY_RE.match(key_expr)
    return SERVICE_TYPES.get(f"{m.group(1)}/{m.group(2)}") if m else None


def estimator_key(name: str, what: str | None = None) -> str:
    """``lpm/@estimator/<name>[/<what>]`` (health, status, reload; bare for liveliness)."""
    base = f"{ROOT}/@estimator/{_checked('estimator name', name)}"
    return f"{base}/{what}" if what else base


def bridge_key(name: str, what: str | None = None) -> str:
    """``lpm/@bridge/<name>[/<what>]``: a capture bridge's status; bare for liveliness."""
    base = f"{ROOT}/@bridge/{_checked('bridge name', name)}"
    return f"{base}/{what}" if what else base


def heater_bridge_key(name: str, what: str | None = None) -> str:
    """``lpm/@heater/<name>[/<what>]``: a heater bridge's status; bare for liveliness."""
    base = f"{ROOT}/@heater/{_checked('heater bridge name', name)}"
    return f"{base}/{what}" if what else base


def recorder_key(name: str, what: str | None = "status") -> str:
    """``lpm/@recorder/<name>/status``, where a recorder publishes its RecorderStatus at 1 Hz;
    ``what=None``: its liveliness token ``lpm/@recorder/<name>``."""
    base = f"{ROOT}/@recorder/{_checked('recorder name', name)}"
    return f"{base}/{what}" if what else base


def controller_key(pouch: str) -> str:
    """``lpm/@controller/<pouch>``: the liveliness token of the one controller of a pouch.

    A controller's state is its ControlState on ``lpm/<pouch>/control``.
    """
    return f"{ROOT}/@controller/{_checked('pouch id', pouch)}"


SERVICE_KEYS = ("lpm/@estimator/*/health", "lpm/@recorder/*/status", "lpm/@bridge/*/status",
                "lpm/@heater/*/status")  # fmt: skip
"""Topics under verbatim ``@`` chunks, which Zenoh's ``*`` and ``**`` never match."""

KEY_FAMILIES = (
    *(f"{ROOT}/*/{t}" for t in TOPICS),
    *(f"{ROOT}/rig/*/{t}" for t in RIG_TOPIC_TYPES),
    *SERVICE_KEYS,
)
"""Every key that carries a message type (:func:`message_type`), as key expressions."""


def typed(key_expr: str) -> bool:
    """Whether ``key_expr`` can match a key that carries a known message type."""
    k = zenoh.KeyExpr(key_expr)
    return any(k.intersects(zenoh.KeyExpr(f)) for f in KEY_FAMILIES)


def subscription_keys(key: str) -> list[str]:
    """``key``, plus the service topics (:data:`SERVICE_KEYS`) it is meant to cover.

    ``@estimator`` and ``@recorder`` are verbatim chunks: ``lpm/**`` does not
    match ``lpm/@estimator/e1/health``. A key that would cover a service topic
    were its chunk an ordinary one (``lpm/**`` does, ``lpm/*/markers`` does not)
    subscribes to that topic as well, so ``record --key 'lpm/**'`` records
    Health and recorder status like everything else.
    """
    try:
        k = zenoh.KeyExpr(key)
    except zenoh.ZError:
        raise ValueError(f"invalid key expression {key!r}") from None
    extra = [
        s
        for s in SERVICE_KEYS
        if k.includes(zenoh.KeyExpr(s.replace("@", ""))) and not k.intersects(zenoh.KeyExpr(s))
    ]
    return [key, *extra]
