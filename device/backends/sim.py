"""The simulated backend: a person walking a terrain course, wearing (or not) the exoskeleton.

Simulated time advances one tick per :meth:`SimBackend.write`, never by the wall clock, so the
same backend runs unpaced in the offline simulator and paced by the device's loop timer live.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from device.backends.base import Backend, BackendInfo, GroundTruth
from device.controller import Measurement
from device.sim.energetics import (
    REST_W_PER_KG,
    gait_cost_w,
    hip_muscle_cost_w,
    metabolic_rate_w,
)
from device.sim.gait import IntentGenerator
from device.sim.plant import LOG_DQ, LOG_Q, LOG_TAU_H, LOG_TM, Plant, PlantParams
from shared.config import CourseConfig, MotorConfig, SubjectConfig

F64 = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class TruthLog:
    """Per-tick ground truth of a whole simulated run (legs on axis 1)."""

    t_s: F64
    terrain: NDArray[np.int8]
    speed_m_s: F64
    phase: F64
    heel_strike: NDArray[np.bool_]
    stance_weight: F64
    q_intended: F64
    q: F64
    dq: F64
    tau_human: F64
    tau_motor: F64
    human_power_w: F64
    metabolic_w: F64


class SimBackend(Backend):
    """Human + motor model behind the :class:`Backend` interface (DESIGN §4)."""

    def __init__(
        self,
        subject: SubjectConfig,
        course: CourseConfig,
        *,
        loop_hz: float = 500.0,
        motor: MotorConfig | None = None,
        worn: bool = True,
        seed: int = 0,
        chunk_s: float = 0.2,
        keep_truth: bool = False,
        jit: bool = True,
        prefetch: bool = False,
    ) -> None:
        self.subject = subject
        self.course = course
        self.motor = motor or MotorConfig()
        self.worn = worn
        self.loop_hz = loop_hz
        self._params = PlantParams.build(subject, self.motor, loop_hz, worn)
        seeds = np.random.SeedSequence(seed).spawn(2)
        self._intent = IntentGenerator(
            course,
            loop_hz,
            int(seeds[0].generate_state(1)[0]),
            variability=subject.stride_variability,
            height_m=subject.height_m,
        )
        self._keep = keep_truth
        self._plant = Plant(
            self._params,
            self._intent,
            max(1, round(chunk_s * loop_hz)),
            int(seeds[1].generate_state(1)[0]),
            record=keep_truth,
            jit=jit,
            prefetch=prefetch,
        )
        self._truth_chunk: tuple[list[Any], ...] | None = None
        self._gait_w: list[float] = []
        self._carried_kg = (
            self.motor.exo_mass_kg - 2.0 * self.motor.thigh_cuff_mass_kg if worn else 0.0
        )

    def read(self) -> Measurement:
        sample = self._plant.sample
        return Measurement(sample[0], sample[1], sample[2], sample[3], True, sample[4], sample[5])

    def write(self, tau_left_nm: float, tau_right_nm: float) -> None:
        if self.worn:
            self._plant.advance(tau_left_nm, tau_right_nm)
        else:
            self._plant.advance(0.0, 0.0)

    def metadata(self) -> BackendInfo:
        return BackendInfo(
            kind="sim",
            loop_hz=self.loop_hz,
            simulated=True,
            subject_id=self.subject.subject_id,
            description=(
                f"simulated {self.subject.height_m:.2f} m / {self.subject.mass_kg:.1f} kg "
                f"on course {self.course.name!r} ({'worn' if self.worn else 'not worn'})"
            ),
        )

    def close(self) -> None:
        """Stop the intent prefetch thread; the simulated motors simply stop being advanced."""
        self._plant.close()

    @property
    def duration_ticks(self) -> int:
        return round(self.course.duration_s * self.loop_hz)

    def _metabolic(self, codes: ArrayLike, speed: ArrayLike, tau_h: F64, dq: F64) -> F64:
        """The documented metabolic proxy (:mod:`device.sim.energetics`), per sample."""
        return (
            REST_W_PER_KG * self.subject.mass_kg
            + gait_cost_w(codes, speed, self.subject.mass_kg, self._carried_kg)
            + hip_muscle_cost_w(tau_h[..., 0], dq[..., 0])
            + hip_muscle_cost_w(tau_h[..., 1], dq[..., 1])
        )

    def truth(self) -> GroundTruth | None:
        pl = self._plant
        if pl.k == 0:
            return None
        i = pl.index - 1
        lists = pl.truth_lists
        if lists is not self._truth_chunk:
            # Once per chunk: the part of the metabolic proxy that depends on terrain and speed
            # alone (what :func:`metabolic_rate_w` adds to the hips' cost), as a list.
            self._truth_chunk = lists
            terrain_c, speed_c = lists[0], lists[5]
            m = self.subject.mass_kg
            self._gait_w = [
                metabolic_rate_w(c, v, m, self._carried_kg, 0.0)
                for c, v in zip(terrain_c, speed_c, strict=True)
            ]
        terrain, ph_l, ph_r, hs_l, hs_r, _ = lists
        _, _, _, _, _, _, th_l, th_r, dq_l, dq_r, hip = pl.sample
        return GroundTruth(
            terrain[i],
            ph_l[i],
            ph_r[i],
            hs_l[i],
            hs_r[i],
            th_l * dq_l,
            th_r * dq_r,
            self._gait_w[i] + hip,
        )

    def truth_log(self) -> TruthLog:
        """All ground truth so far (requires ``keep_truth=True``), trimmed to the ticks advanced."""
        if not self._keep:
            raise RuntimeError("SimBackend was created with keep_truth=False")
        pl = self._plant
        n = pl.k

        def cat(name: str) -> NDArray[Any]:
            return np.concatenate([getattr(c, name) for c in pl.chunks])[:n]

        cols = pl.truth_columns()
        tau_h, dq = cols[LOG_TAU_H].T, cols[LOG_DQ].T
        terrain, speed = cat("terrain"), cat("speed_m_s")
        return TruthLog(
            t_s=cat("t_s"),
            terrain=terrain,
            speed_m_s=speed,
            phase=cat("phase"),
            heel_strike=cat("heel_strike"),
            stance_weight=cat("stance_weight"),
            q_intended=cat("q"),
            q=cols[LOG_Q].T,
            dq=dq,
            tau_human=tau_h,
            tau_motor=cols[LOG_TM].T,
            human_power_w=tau_h * dq,
            metabolic_w=self._metabolic(terrain, speed, tau_h, dq),
        )
