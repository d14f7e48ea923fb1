"""The CAN servo backend: the bus handling around a :class:`~.protocol.ServoProtocol`.

Per tick (docs/can-servo.md): :meth:`CanServoBackend.write` sends one torque command per motor and
stamps the time; the next tick's :meth:`CanServoBackend.read` takes the replies that have come in
meanwhile (waiting, if need be, until the reply deadline after the command) and turns them into
joint angles, velocities and torques. Anything wrong — a reply missing at the deadline, stamped
after it, malformed, an error frame, bus-off or a failed send, a temperature at the limit — makes
that tick's sample ``encoder_ok=False``: the controller's ``ENCODER`` fault, zero torque from that
tick on, latched until ``clear_fault`` (docs/architecture.md#safety). An encoder jump shows as a
jump of the joint angle, which the controller's own jump check latches (``ENCODER_JUMP``).
What went wrong, per motor, is kept in :attr:`CanServoBackend.faults` and counted in
:attr:`CanServoBackend.counts`; the device sends the faulting tick's reasons
(:meth:`CanServoBackend.fault_cause`) in its status and events.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from device.backends.base import Backend, BackendInfo
from device.backends.can_servo.protocol import (
    PROTOCOLS,
    Feedback,
    ProtocolError,
    ServoProtocol,
)
from device.controller import Measurement
from shared import protocol as wire
from shared.config import CanServoConfig
from shared.errors import NegdampError

CAN_ERR_BUSOFF = 0x40
"""SocketCAN's error class for bus-off (linux/can/error.h), as python-can gives an error frame's
identifier."""
FAULTS_KEPT = 256


class CanServoError(NegdampError):
    """The servos cannot be used: one does not answer at start-up, or reports an error."""


@dataclass
class Counts:
    """Every frame the backend sent or took, by kind (the 20 s test accounts for each one)."""

    commands: list[int] = field(default_factory=lambda: [0, 0])
    replies: list[int] = field(default_factory=lambda: [0, 0])
    """Replies on time and well formed, per leg."""
    late: list[int] = field(default_factory=lambda: [0, 0])
    missing: list[int] = field(default_factory=lambda: [0, 0])
    stale: int = 0
    """Replies after their tick was already judged (late ones, arriving later still)."""
    malformed: int = 0
    error_frames: int = 0
    send_failures: int = 0
    other: int = 0
    """Frames of no motor of ours."""


@dataclass(frozen=True)
class CanFault:
    tick: int
    reason: str
    """``no reply``, ``late reply``, ``malformed reply``, ``error frame``, ``bus-off``,
    ``send failed``, ``over-temperature``."""
    motor_id: int | None
    detail: str = ""


class CanServoBackend(Backend):
    """Two CAN servos (left, right hip) behind the :class:`Backend` seam."""

    def __init__(
        self,
        cfg: CanServoConfig,
        bus: can.BusABC,
        *,
        loop_hz: float = 500.0,
        kind: str = "can-servo",
        description: str = "",
        wall: Callable[[], float] = time.time,
        on_close: Callable[[], None] | None = None,
        truth: Callable[[int, int], wire.Truth | None] | None = None,
        subject_id: str = "",
        idle: Callable[[], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.bus = bus
        self.proto: ServoProtocol = PROTOCOLS[cfg.protocol]
        self.loop_hz = loop_hz
        self._kind = kind
        self._description = description
        self._wall = wall
        """The clock the bus stamps frames with (python-can: ``time.time`` for socketcan's kernel
        stamps and the virtual bus)."""
        self._on_close = on_close
        self._truth = truth
        """The emulated servos' ground truth (None for real hardware)."""
        self._subject_id = subject_id
        if idle is not None:  # the emulated servos' simulated person prepares its intent
            self.has_idle_work = True
            self.idle = idle  # type: ignore[method-assign]
        self.ids = list(cfg.motor_ids)
        self._cmd_ids = [self.proto.command_id(i) for i in self.ids]
        self._leg_of = {self.proto.reply_id(i): leg for leg, i in enumerate(self.ids)}
        m = cfg.motor
        self._peak = m.peak_torque_nm
        kt = cfg.torque_constant_nm_per_a
        self._amp_per_nm = [d / kt for d in cfg.directions]
        self._nm_per_amp = [d * kt for d in cfg.directions]
        cpr = self.proto.counts_per_rev
        self._cpr, self._half = cpr, cpr // 2
        self._rad_per_count = [d * 2.0 * math.pi / (cpr * m.reduction) for d in cfg.directions]
        self._rad_s_per_dps = [d * math.pi / 180.0 / m.reduction for d in cfg.directions]
        self._max_temp = cfg.max_temperature_c
        self._deadline = cfg.reply_deadline_s
        self.counts = Counts()
        self.faults: collections.deque[CanFault] = collections.deque(maxlen=FAULTS_KEPT)
        self.zero_counts = [0, 0]
        self.servo_offsets = [0, 0]
        """The servos' own stored zero offsets (0x90), reported at start-up."""
        self._turns = [0, 0]
        """Rotor counts since start-up (from the zero read then), unwrapped."""
        self._start = list(cfg.start_angle_rad)
        self._last_enc = [0, 0]
        self._pending = [False, False]
        self._sent_at = 0.0
        self._send_failed = ""
        self.tick = 0
        self.temperature_c = [0, 0]
        q_l, q_r = cfg.start_angle_rad
        self._m = Measurement(q_l, q_r, 0.0, 0.0, False)
        self._closed = False

    # --- start-up ---------------------------------------------------------------------------

    def start(self) -> None:
        """Each motor answers a status read (no error flag set) and an encoder read (its zero);
        then a zero-torque command, whose replies the first :meth:`read` takes."""
        for leg, mid in enumerate(self.ids):
            st = self.proto.decode_status(self._ask(leg, self.proto.read_status()))
            errors = self.proto.errors(st.error_state)
            if errors:
                raise CanServoError(
                    f"motor {mid}: {', '.join(errors)} (error state {st.error_state})"
                )
            if st.temperature_c >= self._max_temp:
                raise CanServoError(f"motor {mid}: {st.temperature_c} °C at start-up")
            enc = self.proto.decode_encoder(self._ask(leg, self.proto.read_encoder()))
            self.zero_counts[leg] = self._last_enc[leg] = enc.encoder
            self.servo_offsets[leg] = enc.offset
        self._prime()

    def _prime(self) -> None:
        """A zero-torque command to both, their replies awaited (``startup_timeout_s``): the
        servos answer the tick's frames before the loop starts."""
        self.write(0.0, 0.0)
        fb: list[Feedback | None] = [None, None]
        deadline, self._deadline = self._deadline, self.cfg.startup_timeout_s
        try:
            if self._take(fb, self.cfg.startup_timeout_s) or None in fb:
                why = self.fault_reason or "no reply"
                raise CanServoError(f"the servos did not answer a zero-torque command: {why}")
        finally:
            self._deadline = deadline
        self._m = self._sample(fb, False)

    def _ask(self, leg: int, data: bytes) -> bytes:
        """One request and its reply, at start-up (bounded by ``startup_timeout_s``)."""
        mid = self.ids[leg]
        self._send(leg, data)
        until = time.monotonic() + self.cfg.startup_timeout_s
        while (left := until - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            if msg is None:
                break
            ours = not msg.is_error_frame and self._leg_of.get(msg.arbitration_id) == leg
            if ours and bytes(msg.data[:1]) == data[:1]:
                return bytes(msg.data)
        raise CanServoError(
            f"motor {mid} (CAN id 0x{self._cmd_ids[leg]:03X}) did not answer command "
            f"0x{data[0]:02X} within {self.cfg.startup_timeout_s * 1e3:.0f} ms on "
            f"{self.cfg.interface} {self.cfg.channel}"
        )

    # --- the tick ---------------------------------------------------------------------------

    def write(self, tau_left_nm: float, tau_right_nm: float) -> None:
        """Both torque commands, the motor limit first (the sim's: ±peak at the joint)."""
        peak = self._peak
        for leg, tau in enumerate((tau_left_nm, tau_right_nm)):
            limited = min(max(tau, -peak), peak)
            self._send(leg, self.proto.torque(limited * self._amp_per_nm[leg]))
            self.counts.commands[leg] += 1
            self._pending[leg] = True
        self._sent_at = self._wall()

    def _send(self, leg: int, data: bytes) -> None:
        msg = can.Message(arbitration_id=self._cmd_ids[leg], data=data, is_extended_id=False)
        try:
            self.bus.send(msg)
        except can.CanError as exc:
            self.counts.send_failures += 1
            self._send_failed = f"motor {self.ids[leg]}: {exc}"

    def read(self) -> Measurement:
        """The replies to the latest commands, as a joint sample (``encoder_ok=False`` on any
        fault of this tick)."""
        self.tick += 1
        fb: list[Feedback | None] = [None, None]
        bad = self._take(fb, 0.0)
        if self._pending[0] or self._pending[1]:
            left = self._sent_at + self._deadline - self._wall()
            if left > 0:
                bad |= self._take(fb, left)
        for leg in (0, 1):
            if self._pending[leg]:
                self._pending[leg] = False
                self.counts.missing[leg] += 1
                bad = self._fault("no reply", leg)
        if self._send_failed:
            bad = self._fault("send failed", None, self._send_failed)
            self._send_failed = ""
        return self._sample(fb, bad)

    def _take(self, fb: list[Feedback | None], wait_s: float) -> bool:
        """Frames until none is queued (``wait_s`` 0) or both replies are in (bounded wait)."""
        bad = False
        until = self._wall() + wait_s
        recv = self.bus.recv
        while True:
            left = until - self._wall()
            msg = recv(left if left > 0 else 0.0)
            if msg is None:
                return bad
            bad |= self._frame(msg, fb)
            if wait_s and not (self._pending[0] or self._pending[1]):
                return bad

    def _frame(self, msg: can.Message, fb: list[Feedback | None]) -> bool:  # noqa: PLR0911
        """One received frame; True if it is a fault."""
        if msg.is_error_frame:
            self.counts.error_frames += 1
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                return self._fault("bus-off", None, f"error class 0x{msg.arbitration_id:X}")
            return self._fault("error frame", None, f"error class 0x{msg.arbitration_id:X}")
        leg = self._leg_of.get(msg.arbitration_id)
        if leg is None:
            self.counts.other += 1
            return False
        if not self._pending[leg]:
            self.counts.stale += 1
            return False
        self._pending[leg] = False
        try:
            f = self.proto.decode_torque_reply(bytes(msg.data))
        except ProtocolError as exc:
            self.counts.malformed += 1
            return self._fault("malformed reply", leg, str(exc))
        if msg.timestamp - self._sent_at > self._deadline:
            self.counts.late[leg] += 1
            late_ms = (msg.timestamp - self._sent_at) * 1e3
            return self._fault("late reply", leg, f"{late_ms:.2f} ms after its command")
        self.counts.replies[leg] += 1
        fb[leg] = f
        return False

    def _sample(self, fb: list[Feedback | None], bad: bool) -> Measurement:
        q, dq, tau = list(self._m[:2]), list(self._m[2:4]), list(self._m[5:7])
        for leg in (0, 1):
            f = fb[leg]
            if f is None:
                continue
            self.temperature_c[leg] = f.temperature_c
            if f.temperature_c >= self._max_temp:
                bad = self._fault("over-temperature", leg, f"{f.temperature_c} °C")
            d = (f.encoder - self._last_enc[leg] + self._half) % self._cpr - self._half
            self._last_enc[leg] = f.encoder
            self._turns[leg] += d
            q[leg] = self._start[leg] + self._turns[leg] * self._rad_per_count[leg]
            dq[leg] = f.speed_dps * self._rad_s_per_dps[leg]
            tau[leg] = f.current_a * self._nm_per_amp[leg]
        self._m = Measurement(q[0], q[1], dq[0], dq[1], not bad, tau[0], tau[1])
        return self._m

    def _fault(self, reason: str, leg: int | None, detail: str = "") -> bool:
        mid = None if leg is None else self.ids[leg]
        self.faults.append(CanFault(self.tick, reason, mid, detail))
        return True

    # --- the rest of the seam -----------------------------------------------------------------

    @property
    def fault_reason(self) -> str | None:
        """The latest fault, as ``reason (motor n): detail``; None before any."""
        return _describe(self.faults[-1]) if self.faults else None

    def fault_cause(self) -> str | None:
        """The latest read's faults (this tick's), each as :attr:`fault_reason` gives one, in the
        order found, ``; ``-separated; None when it had none."""
        tick = self.tick
        return "; ".join(_describe(f) for f in self.faults if f.tick == tick) or None

    def metadata(self) -> BackendInfo:
        c = self.cfg
        return BackendInfo(
            kind=self._kind,
            loop_hz=self.loop_hz,
            simulated=self._truth is not None,
            subject_id=self._subject_id,
            description=self._description
            or (
                f"{self.proto.name} servos {self.ids} on {c.interface} {c.channel} "
                f"({c.bitrate // 1000} kbit/s)"
            ),
        )

    def close(self) -> None:
        """Zero torque, then motor off, to each motor; the bus is shut down. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for leg in (0, 1):
            self._send(leg, self.proto.torque(0.0))
        for leg in (0, 1):
            self._send(leg, self.proto.motor_off())
        self.bus.shutdown()
        if self._on_close is not None:
            self._on_close()

    def truth_columns(self, first: int, count: int) -> wire.Truth | None:
        return None if self._truth is None else self._truth(first, count)


def _describe(f: CanFault) -> str:
    """``reason (motor n): detail``, the motor and the detail where there are."""
    who = f" (motor {f.motor_id})" if f.motor_id is not None else ""
    return f"{f.reason}{who}" + (f": {f.detail}" if f.detail else "")
