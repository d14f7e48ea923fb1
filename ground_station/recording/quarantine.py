"""Messages that do not decode, kept apart: the recorder's quarantine channel and the readers'
tally of what they skipped (issue #17).

Anyone on the endpoint can put anything on ``negdamp/**``. The recorder keeps every message, but
one that its key's codec (``protocol.CODECS``) rejects, or one on a key no codec speaks, is
written to a channel of its own, :data:`TOPIC`, as a :class:`Quarantined` record with its own
JSON Schema. Every other channel then holds only messages that decode against its schema, so the
file stays valid for any MCAP reader, and no reader refuses a session for a hostile peer's
traffic. Readers skip quarantined messages (and undecodable ones in recordings made before this
channel existed) and report them by key and reason through :class:`Skipped`.
"""

from __future__ import annotations

import base64
import collections
import json
from typing import Annotated

import msgspec

from shared import protocol

TOPIC = "/negdamp/quarantine"
"""The quarantine channel's topic: a leading ``/`` is no Zenoh key, so it can never collide with
a key it reports on, and replaying to Zenoh cannot republish it."""
SCHEMA_NAME = "negdamp.Quarantined"
UNKNOWN_KEY = "unknown_key"
"""The reason of a message on a ``negdamp/**`` key that no codec speaks."""
TOO_MANY_KEYS = "too_many_keys"
"""The reason of a message that decodes, on a key beyond the recorder's :data:`MAX_CHANNELS`."""
MAX_CHANNELS = 4096
"""Channels a recording opens at most, one per key, the quarantine's apart (a lab of 256 devices
uses ~1 500): beyond them a peer inventing device ids (a network without access control) would
grow the file's channel table, the writer's memory and the recorder's per-key state without
bound. Their messages are quarantined instead (up to :data:`MAX_KEPT_BYTES` each, as any), with
no state kept for their keys. First come, first served: on a network without access control, a
peer can take the channels before a real device joins."""
MAX_KEPT_BYTES = 64 * 1024
"""Raw bytes kept per quarantined message: enough to see what was sent, while a peer flooding
megabyte payloads cannot fill the disk a megabyte at a time (``size`` keeps the real length)."""
MAX_DETAIL = 500
SKIPPED = "skipped (quarantined or undecodable)"


class Quarantined(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """One message that did not decode, as received."""

    key: Annotated[str, msgspec.Meta(max_length=4096)]
    """The Zenoh key it came on."""
    reason: Annotated[str, msgspec.Meta(pattern=r"^[a-z_]{1,40}$")]
    """A :class:`shared.protocol.Reason` value, ``unknown_key`` or ``too_many_keys``."""
    detail: Annotated[str, msgspec.Meta(max_length=MAX_DETAIL)]
    size: Annotated[int, msgspec.Meta(ge=0)]
    """The payload's length in bytes."""
    data_b64: str
    """The payload (its first :data:`MAX_KEPT_BYTES` bytes), base64."""
    truncated: bool


_ENC = msgspec.json.Encoder()
_DEC = msgspec.json.Decoder(Quarantined, strict=True)


def schema_json() -> bytes:
    """The JSON Schema of :class:`Quarantined`, as embedded in the recording."""
    return json.dumps(msgspec.json.schema(Quarantined)).encode()


def verdict(key: str, payload: bytes) -> tuple[str, str] | None:
    """None when ``payload`` decodes with its key's codec; else ``(reason, detail)``."""
    return check(key, payload)[1]


def check(key: str, payload: bytes) -> tuple[msgspec.Struct | None, tuple[str, str] | None]:
    """``(message, None)`` when ``payload`` decodes with its key's codec; else ``(None, (reason,
    detail))``: :func:`verdict`, with the decoded message for a caller that reads it too."""
    kind = protocol.kind_of(key)
    if kind is None:
        return None, (UNKNOWN_KEY, "no negdamp message is sent on this key")
    try:
        return protocol.CODECS[kind].decode(payload), None
    except protocol.Rejected as exc:
        return None, (str(exc.reason), exc.detail[:MAX_DETAIL])


def record(key: str, payload: bytes, reason: str, detail: str) -> bytes:
    """The quarantine channel's message for one rejected payload."""
    kept = payload[:MAX_KEPT_BYTES]
    return _ENC.encode(
        Quarantined(
            key=key[:4096],
            reason=reason,
            detail=detail[:MAX_DETAIL],
            size=len(payload),
            data_b64=base64.b64encode(kept).decode(),
            truncated=len(kept) < len(payload),
        )
    )


def decode(data: bytes) -> Quarantined:
    """A quarantine record, or :class:`msgspec.DecodeError` / ``ValidationError``."""
    return _DEC.decode(data)


MAX_TALLIED = 1000
""":class:`Skipped` counts this many (key, reason) pairs one by one; the rest under
:data:`OTHER_KEYS`."""
OTHER_KEYS = "(other keys)"


class Skipped:
    """What a reader skipped, counted by key and reason."""

    def __init__(self) -> None:
        self.counts: collections.Counter[tuple[str, str]] = collections.Counter()

    def add(self, key: str, reason: str) -> None:
        if (key, reason) not in self.counts and len(self.counts) >= MAX_TALLIED:
            key = OTHER_KEYS  # keys invented by a flood: counted together, not one by one
        self.counts[key, reason] += 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def by_key(self, device_id: str | None = None) -> dict[str, dict[str, int]]:
        """``{key: {reason: count}}``, of one device's keys only if ``device_id`` is given."""
        out: dict[str, dict[str, int]] = {}
        for (key, reason), n in sorted(self.counts.items()):
            if device_id is None or key.split("/")[1:2] == [device_id]:
                out.setdefault(key, {})[reason] = n
        return out

    def describe(self, what: str = SKIPPED) -> str:
        """One line for the terminal; empty when nothing was counted."""
        if not self.counts:
            return ""
        return describe(self.by_key(), what)


def describe(by_key: dict[str, dict[str, int]], what: str = SKIPPED) -> str:
    """``N messages <what>: key: reason ×n, …; …``."""
    total = sum(n for reasons in by_key.values() for n in reasons.values())
    parts = [
        f"{key}: " + ", ".join(f"{reason} ×{n}" for reason, n in reasons.items())
        for key, reasons in by_key.items()
    ]
    return f"{total} messages {what}: " + "; ".join(parts)
