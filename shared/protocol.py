"""Typed, versioned messages on the wire (docs/architecture.md#wire), JSON-encoded with msgspec.

Every message carries the schema version ``v``, a per-sender sequence number ``seq`` and the
sender's monotonic time ``t_mono_s``. Decoding is strict: a payload that is too large, not JSON,
of the wrong shape, of an unknown version, or with a value out of range or non-finite is rejected
with a :class:`Rejected` reason — never applied and never a crash. JSON because recordings embed
the JSON Schema of each message (``schema_of``) so that standard MCAP tools can read them.

Telemetry is columnar: a batch holds ~10 consecutive samples (one list per field), so neither the
transport nor the viewer pays per-sample overhead.
"""

from __future__ import annotations

import enum
import typing
from typing import Annotated, Any, Final, Generic, Literal, TypeVar

import msgspec

from shared import keys

SCHEMA_VERSION: Final = 1

# Ranges that are physically generous but finite: NaN and ±inf can never pass.
Real = Annotated[float, msgspec.Meta(ge=-1e9, le=1e9)]
Angle = Annotated[float, msgspec.Meta(ge=-10.0, le=10.0)]
Velocity = Annotated[float, msgspec.Meta(ge=-1e3, le=1e3)]
Torque = Annotated[float, msgspec.Meta(ge=-1e3, le=1e3)]
Beta = Annotated[float, msgspec.Meta(ge=0.0, le=100.0)]
Time = Annotated[float, msgspec.Meta(ge=0.0, le=1e10)]
Seq = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
Count = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
SmallInt = Annotated[int, msgspec.Meta(ge=-(2**31), le=2**31 - 1)]
Id = Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")]
Text = Annotated[str, msgspec.Meta(max_length=2000)]
FAULT_REASON_CHARS: Final = 200
"""The longest ``Status.fault_reason`` (the device cuts a longer one to it)."""


class _Msg(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    v: Literal[1] = SCHEMA_VERSION
    seq: Seq
    """Per sender and key, from 1; a gap means lost messages."""
    t_mono_s: Time
    """The sender's CLOCK_MONOTONIC when the message was made (comparable across processes on
    one host — latency measurements — never across hosts)."""


class Truth(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Simulator ground truth, column per field (analysis and tests only, never the controller)."""

    terrain: list[SmallInt]
    phase_left: list[Real]
    phase_right: list[Real]
    heel_strike_left: list[bool]
    heel_strike_right: list[bool]
    human_power_left_w: list[Real]
    human_power_right_w: list[Real]
    metabolic_w: list[Real]


class TelemetryBatch(_Msg, frozen=True):
    """Consecutive control ticks of one device (docs/architecture.md#wire fields), one list per
    field."""

    device_id: Id
    tick0: Count
    """Tick index of the first sample; the others follow one tick apart."""
    t_s: list[Time]
    """Device time of each sample (s since the loop started, monotonic)."""
    q_left: list[Angle]
    q_right: list[Angle]
    dq_raw_left: list[Velocity]
    dq_raw_right: list[Velocity]
    dq_filt_left: list[Velocity]
    dq_filt_right: list[Velocity]
    stance: list[SmallInt]
    tau_cmd_left: list[Torque]
    tau_cmd_right: list[Torque]
    tau_applied_left: list[Torque]
    tau_applied_right: list[Torque]
    beta: list[Beta]
    """β actually applied at each tick (0 when not assisting)."""
    beta_cmd_seq: list[Seq]
    """Sequence number of the β command in effect (0: none yet) — the device's acknowledgement."""
    flags: list[SmallInt]
    """Controller flags (swap, clamps, saturation, slew) | device flags (fallback, link lost)."""
    fault: list[SmallInt]
    state: list[SmallInt]
    """Device state per sample (:class:`DeviceState` value)."""
    truth: Truth | None = None

    def __post_init__(self) -> None:
        # One entry per tick in every column (and in the truth's), at least one tick: a batch
        # whose columns differ in length is refused when it is decoded (``schema``), as no
        # reader could line its samples up (it would index past a short column).
        n = len(self.t_s)
        if n == 0:
            raise ValueError("a telemetry batch holds at least one sample, `t_s` is empty")
        for name in SAMPLE_FIELDS:
            k = len(getattr(self, name))
            if k != n:
                raise ValueError(f"`{name}` has {k} samples, `t_s` {n}: one per tick in each")
        if self.truth is not None:
            for name in TRUTH_FIELDS:
                k = len(getattr(self.truth, name))
                if k != n:
                    raise ValueError(f"`truth.{name}` has {k} samples, `t_s` {n}")

    def __len__(self) -> int:
        return len(self.t_s)


def _per_sample(kind: type[msgspec.Struct]) -> tuple[str, ...]:
    """The fields of ``kind`` that hold one entry per sample (its lists), in declaration order."""
    return tuple(f.name for f in msgspec.structs.fields(kind) if typing.get_origin(f.type) is list)


SAMPLE_FIELDS: Final = _per_sample(TelemetryBatch)
"""The per-tick fields of a telemetry batch (``t_s``, ``q_left``, … ``state``), derived from the
struct: the columns of a recording, of the station's telemetry file and of the viewer."""
TRUTH_FIELDS: Final = _per_sample(Truth)
"""The per-tick ground-truth fields (``terrain``, ``phase_left``, … ``metabolic_w``)."""


class DeviceState(enum.IntEnum):
    IDLE = 0
    """Transparent: zero torque, sensing and filtering."""
    ASSISTING = 1
    STOPPING = 2
    """Ramping β (and so torque) to zero, then IDLE."""
    FAULT = 3
    """Zero torque until a clear_fault command."""


class DeviceFlag(enum.IntFlag):
    """Bits above the controller's own flags in ``TelemetryBatch.flags``."""

    FALLBACK = 1 << 8
    LINK_LOST = 1 << 9
    BETA_RAMP = 1 << 10


class LoopStats(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    ticks: Count
    late_ticks: Count
    """Ticks that woke more than 1 ms after their deadline."""
    missed_deadlines: Count
    rate_hz: Real
    max_lateness_ms: Real
    period_err_p50_ms: Real
    period_err_p99_ms: Real
    work_p50_us: Real
    """Per-tick work (read, controller, safety, sim, enqueue), median over the recent window."""
    work_p99_us: Real
    cpu_pct: Real


class Status(_Msg, frozen=True):
    device_id: Id
    state: str
    mode: str
    backend: str
    subject_id: str
    loop: LoopStats
    beta_applied: Beta
    beta_target: Beta
    beta_cmd_seq: Seq
    commands_accepted: Count
    commands_rejected: dict[str, Count]
    telemetry_sent: Count
    telemetry_dropped: Count
    """Batches dropped because the publisher queue was full (the loop never waits)."""
    link_ok: bool
    station_alive: bool
    command_age_s: Real | None
    fallback: str | None
    fault: SmallInt
    station_epochs: Annotated[list[Count], msgspec.Meta(max_length=64)] = []
    """Epochs of the ground-station sessions whose liveliness token the device sees: the only
    epochs whose commands it accepts. A station missing its own here has its token denied (e.g.
    by access control) and says so."""
    fault_reason: Annotated[str, msgspec.Meta(max_length=FAULT_REASON_CHARS)] | None = None
    """While ``fault`` is latched: why, as the backend gave it on the faulting tick (the CAN servo
    backend's ``no reply (motor 2)``, ``bus-off: …``, ``over-temperature (motor 1): 85 °C``;
    docs/can-servo.md); None otherwise, or when the backend gave none (an encoder jump the
    controller found, the simulator). Optional: a status without it reads as None."""


class Event(_Msg, frozen=True):
    device_id: Id
    level: Annotated[str, msgspec.Meta(pattern=r"^(info|warn|error)$")]
    code: Annotated[str, msgspec.Meta(pattern=r"^[a-z_]{1,40}$")]
    message: Text


class BetaCommand(_Msg, frozen=True):
    """Ground station → device: apply this β.

    Fresh by construction: the device accepts it only if ``epoch`` is that of a ground-station
    session whose liveliness token (:func:`shared.keys.station_alive`) it sees, and ``seq`` is
    newer than that session's last accepted β command."""

    epoch: Count
    """The sending session's id (its start time in µs since 1970), also in its liveliness token."""
    beta: Beta
    trial: SmallInt = -1


class Mode(enum.StrEnum):
    ADAPTIVE = "adaptive"
    """Assist with β from the ground station's tuner."""
    FIXED = "fixed"
    """Assist with the configured fixed β (paper treadmill protocol: 2.3)."""
    TRANSPARENT = "transparent"
    STOP = "stop"
    CLEAR_FAULT = "clear_fault"


class ModeCommand(_Msg, frozen=True):
    """Ground station or operator → device: change mode. Fresh as :class:`BetaCommand` is, with
    its own ``seq`` per session."""

    epoch: Count
    mode: Mode


class TunerWindow(_Msg, frozen=True):
    """One scored (or failed) 2 s observation window (paper §II-B)."""

    device_id: Id
    station_id: Id
    window: Count
    trial: SmallInt
    t_start_s: Time
    t_end_s: Time
    beta: Beta
    rom_rad: Real | None
    jerk_rad_s3: Real | None
    objective: Real | None
    state: Annotated[str, msgspec.Meta(pattern=r"^(scored|failed)$")]
    reason: Text = ""
    next_beta: Beta | None = None
    terrain: SmallInt | None = None
    """Dominant ground-truth terrain of the window (simulated devices only)."""


class Reason(enum.StrEnum):
    """Why a message was rejected (counted per reason)."""

    TOO_LARGE = "too_large"
    MALFORMED = "malformed"
    SCHEMA = "schema"
    VERSION = "unknown_version"
    OUT_OF_RANGE = "out_of_range"
    STALE = "stale"
    WRONG_DEVICE = "wrong_device"
    NOT_ACCEPTED = "not_accepted_in_state"


class Rejected(Exception):  # noqa: N818 (a verdict, not an error of the receiver)
    def __init__(self, reason: Reason, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


LOGGED_FIRST = 20
"""Refusals of one kind logged one by one (:func:`worth_logging`)."""
LOG_EVERY = 1000
"""After those, one in this many is logged."""


def worth_logging(n: int, first: int = LOGGED_FIRST, every: int = LOG_EVERY) -> bool:
    """Log the ``n``-th refusal of a kind (a rejected message, an unknown device, a message that
    raised, a peer's token or query beyond a bound): the first ``first``, then one in
    ``every``. Every one is counted; a flood must not flood the log too."""
    return n <= first or not n % every


DECODE_ERRORS = (msgspec.ValidationError, msgspec.DecodeError, UnicodeDecodeError)
"""What :attr:`Codec.check` raises for a payload that is not the message."""


class _Header(msgspec.Struct):
    v: Any = None
    """Only the version, for a precise rejection reason."""


M = TypeVar("M", bound=msgspec.Struct)

MAX_COMMAND_BYTES = 4096
MAX_TELEMETRY_BYTES = 1 << 20


class Codec(Generic[M]):
    """Strict encoder/decoder of one message type."""

    def __init__(self, kind: type[M], max_bytes: int) -> None:
        self.kind = kind
        self.max_bytes = max_bytes
        self._dec = msgspec.json.Decoder(kind, strict=True)
        self.check = self._dec.decode
        """The bare decode: the message, or one of :data:`DECODE_ERRORS` (~1 µs for junk, a
        third of :meth:`decode`, which also works out the reason). For sorting a flood; the
        payload's size is the caller's to check."""
        self._hdr = msgspec.json.Decoder(_Header)
        self._enc = msgspec.json.Encoder()

    def encode(self, msg: M) -> bytes:
        return self._enc.encode(msg)

    def decode(self, payload: bytes) -> M:
        """The message, or :class:`Rejected` with the reason."""
        if len(payload) > self.max_bytes:
            raise Rejected(Reason.TOO_LARGE, f"{len(payload)} bytes > {self.max_bytes}")
        try:
            return self._dec.decode(payload)
        except msgspec.ValidationError as exc:
            version = self._version(payload)
            if isinstance(version, int) and version != SCHEMA_VERSION:
                raise Rejected(
                    Reason.VERSION, f"v = {version}, expected {SCHEMA_VERSION}"
                ) from None
            text = str(exc)
            bounds = "out of range" in text or "` <=" in text or "` >=" in text
            raise Rejected(Reason.OUT_OF_RANGE if bounds else Reason.SCHEMA, text) from None
        except msgspec.DecodeError as exc:
            raise Rejected(Reason.MALFORMED, str(exc)) from None
        except UnicodeDecodeError as exc:
            # msgspec raises this, not DecodeError, for invalid UTF-8 in an object's key
            # (found by the atheris fuzzer: a β command with the key b'ep\xf8ch').
            raise Rejected(Reason.MALFORMED, f"invalid UTF-8: {exc}") from None

    def _version(self, payload: bytes) -> object:
        try:
            return self._hdr.decode(payload).v
        except (msgspec.DecodeError, msgspec.ValidationError, UnicodeDecodeError):
            return None

    def json_schema(self) -> dict[str, Any]:
        schema: dict[str, Any] = msgspec.json.schema(self.kind)
        return schema


TELEMETRY = Codec(TelemetryBatch, MAX_TELEMETRY_BYTES)
STATUS = Codec(Status, 1 << 16)
EVENT = Codec(Event, 1 << 14)
BETA_COMMAND = Codec(BetaCommand, MAX_COMMAND_BYTES)
MODE_COMMAND = Codec(ModeCommand, MAX_COMMAND_BYTES)
TUNER_WINDOW = Codec(TunerWindow, 1 << 14)

CODECS: Final[dict[str, Codec[Any]]] = {
    "telemetry": TELEMETRY,
    "status": STATUS,
    "events": EVENT,
    "cmd/beta": BETA_COMMAND,
    "cmd/mode": MODE_COMMAND,
    "tuner/window": TUNER_WINDOW,
}
"""The one table of which codec (and so which schema) each device key speaks, by its segments
after ``negdamp/<device>/`` (shared/keys.py names the keys): the device's link, the recorder, the
recording reader, replay and the fuzzer all look codecs up here."""


def kind_of(key: str) -> str | None:
    """``telemetry``, ``cmd/beta``, … for a ``negdamp/<device>/…`` key; None for others."""
    if keys.device_of(key) is None:
        return None
    rest = key.split("/", 2)[2]
    return rest if rest in CODECS else None
