"""The hardware seam: one small interface that the simulator and a hardware driver both fill."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from device.controller import Measurement
from shared import protocol


@dataclass(frozen=True, slots=True)
class BackendInfo:
    """What a backend is, for status messages and recordings."""

    kind: str
    """``sim`` or the name of a hardware driver."""
    loop_hz: float
    simulated: bool
    subject_id: str = ""
    description: str = ""


class Backend(ABC):
    """Encoders in, torque out, one tick at a time.

    Contract (every implementation, sim or hardware):

    - :meth:`read` returns the latest encoder sample without blocking on anything slower than the
      hardware bus; a failed read returns ``encoder_ok=False`` rather than raising.
    - :meth:`write` commands joint torques in N·m (flexion positive). Implementations clamp to
      their own hardware limits as a last line; the controller's limits come first.
    - :meth:`close` leaves the actuators at zero torque and is idempotent.
    - :meth:`idle`, if overridden, does deferred work in small steps.
    """

    has_idle_work = False
    """Whether :meth:`idle` does anything: the loop calls it only then."""

    @abstractmethod
    def read(self) -> Measurement:
        """The latest encoder sample (hip angles, raw velocities, applied torques)."""

    @abstractmethod
    def write(self, tau_left_nm: float, tau_right_nm: float) -> None:
        """Command joint torques. The simulator advances one tick here."""

    @abstractmethod
    def metadata(self) -> BackendInfo:
        """Static description of this backend."""

    @abstractmethod
    def close(self) -> None:
        """Zero torque and release the hardware; safe to call twice."""

    def idle(self) -> None:
        """Deferred work, one small step of it (well under a millisecond). The live loop calls
        this on its own thread in the slack after each tick's work, when :attr:`has_idle_work`;
        nothing here may block. The simulator prepares its next chunk of intent this way."""
        return

    def fault_cause(self) -> str | None:
        """Why the latest :meth:`read` returned ``encoder_ok=False``, in a few words (``no reply
        (motor 2)``, ``bus-off: …``), when the backend knows; None otherwise (the default). The
        device asks only on the tick it enters FAULT, and sends the answer in its status
        (``Status.fault_reason``) and its state event."""
        return None

    def truth_columns(self, first: int, count: int) -> protocol.Truth | None:
        """Ground truth of ticks ``first`` … ``first + count − 1``, where tick j is the one the
        j-th :meth:`write` (from 0) advanced; ``None`` for real hardware, or when those ticks are
        no longer (or not yet) held. The device asks once per telemetry batch, not per tick."""
        return None
