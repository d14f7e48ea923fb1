"""Every Zenoh key expression negdamp uses, in one place (docs/architecture.md#wire).

    negdamp/<device_id>/telemetry        TelemetryBatch   device → ground (about 50 Hz, 10 samples)
    negdamp/<device_id>/status           Status           device → ground (5 Hz)
    negdamp/<device_id>/events           Event            device → ground
    negdamp/<device_id>/cmd/beta         BetaCommand      ground → device
    negdamp/<device_id>/cmd/mode         ModeCommand      ground → device
    negdamp/<device_id>/tuner/window     TunerWindow      ground → anyone (one per 2 s window)
    negdamp/<device_id>/config           queryable: the device's configuration (JSON)
    negdamp/<device_id>/alive            liveliness token of the device
    negdamp/_station/<station_id>/alive/<epoch>
                                         liveliness token of one ground-station session

A device id is 1–64 characters of letters, digits, ``_``, ``.``, ``-`` (no ``/`` or wildcards).
"""

from __future__ import annotations

import re
from collections.abc import Callable

ROOT = "negdamp"
STATION_SEGMENT = "_station"
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
_EPOCH = re.compile(r"[0-9]{1,19}")
"""ASCII digits only (``str.isdigit`` also takes ``²`` and ``١٢٣``, which ``int`` then parses or
refuses)."""
MAX_EPOCH = 2**63 - 1
"""The largest epoch the protocol carries (its ``Count``)."""


def check_id(kind: str, value: str) -> str:
    """Return ``value`` if it is a valid id, else raise ValueError naming ``kind``."""
    if not _ID.match(value):
        raise ValueError(
            f"{kind} {value!r} is not a valid id (1–64 of A-Z a-z 0-9 _ . -, starting with a "
            "letter or digit)"
        )
    return value


def _per_device(rest: str) -> Callable[[str], str]:
    """The key ``negdamp/<device_id>/<rest>`` as a function of the device id."""

    def key(device_id: str) -> str:
        return f"{ROOT}/{device_id}/{rest}"

    key.__doc__ = f"``{ROOT}/<device_id>/{rest}``"
    return key


telemetry = _per_device("telemetry")
status = _per_device("status")
events = _per_device("events")
cmd_beta = _per_device("cmd/beta")
cmd_mode = _per_device("cmd/mode")
tuner_window = _per_device("tuner/window")
config = _per_device("config")
device_alive = _per_device("alive")


def station_alive(station_id: str, epoch: int) -> str:
    """The liveliness token of one session of a ground station (or of an operator's command
    tool): its ``epoch`` is the one its commands carry, and a device accepts commands only with
    the epoch of a session whose token it sees (docs/architecture.md#wire), so a replayed command
    of a session that has ended, or one with an invented epoch, is refused."""
    return f"{ROOT}/{STATION_SEGMENT}/{station_id}/alive/{epoch}"


def station_session(key: str) -> tuple[str, int] | None:
    """``(station_id, epoch)`` of a :func:`station_alive` key, or None if it is not one."""
    parts = key.split("/")
    if len(parts) != 5 or parts[:2] != [ROOT, STATION_SEGMENT] or parts[3] != "alive":
        return None
    if not _ID.match(parts[2]) or not _EPOCH.fullmatch(parts[4]):
        return None
    epoch = int(parts[4])
    # An epoch travels in the status's station_epochs and in commands (a protocol Count): one
    # above 2⁶³ − 1 would make every status that lists it undecodable.
    return (parts[2], epoch) if epoch <= MAX_EPOCH else None


ALL = f"{ROOT}/**"
ALL_TELEMETRY = f"{ROOT}/*/telemetry"
ALL_STATUS = f"{ROOT}/*/status"
ALL_EVENTS = f"{ROOT}/*/events"
ALL_DEVICES_ALIVE = f"{ROOT}/*/alive"
ALL_STATIONS_ALIVE = f"{ROOT}/{STATION_SEGMENT}/*/alive/*"


def device_of(key: str) -> str | None:
    """The device id in a ``negdamp/<device_id>/…`` key, or None if the key is not one."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT or parts[1] == STATION_SEGMENT:
        return None
    return parts[1] if _ID.match(parts[1]) else None
