"""Body-segment parameters from height and mass (Winter, *Biomechanics and Motor Control of Human
Movement*, 4th ed., Table 4.1), for a leg swinging about the hip."""

from __future__ import annotations

from dataclasses import dataclass

GRAVITY_M_S2 = 9.81

# Winter Table 4.1, "total leg" (thigh + leg + foot; greater trochanter to medial malleolus).
LEG_MASS_FRACTION = 0.161
LEG_COM_FROM_HIP = 0.447
LEG_GYRATION_ABOUT_HIP = 0.560
# Segment lengths as fractions of height (Winter Fig. 4.1): thigh 0.245 H, shank 0.246 H.
LEG_LENGTH_FRACTION = 0.245 + 0.246
# The leg is not rigid in walking: the knee flexes through swing, bringing shank and foot closer to
# the hip. These factors reduce the rigid-leg inertia and gravity moment to walking-effective values
# (thigh + a flexed shank: about half the straight-leg inertia).
EFFECTIVE_INERTIA_FACTOR = 0.5
EFFECTIVE_MOMENT_FACTOR = 0.8


@dataclass(frozen=True, slots=True)
class LegParams:
    """One leg as a pendulum about the hip, with walking-effective inertia and moment arm."""

    mass_kg: float
    length_m: float
    com_m: float
    """Hip to leg centre of mass."""
    inertia_kgm2: float
    """About the hip joint."""

    @property
    def gravity_moment_nm(self) -> float:
        """m·g·l_c: the gravity torque is this times sin(q) for a hanging leg."""
        return self.mass_kg * GRAVITY_M_S2 * self.com_m


def leg_params(height_m: float, mass_kg: float, cuff_mass_kg: float = 0.0) -> LegParams:
    """Leg about the hip, optionally carrying an exoskeleton thigh cuff at 40 % of the thigh."""
    m = LEG_MASS_FRACTION * mass_kg
    length = LEG_LENGTH_FRACTION * height_m
    com = EFFECTIVE_MOMENT_FACTOR * LEG_COM_FROM_HIP * length
    inertia = EFFECTIVE_INERTIA_FACTOR * m * (LEG_GYRATION_ABOUT_HIP * length) ** 2
    if cuff_mass_kg > 0.0:
        r = 0.4 * 0.245 * height_m
        inertia += cuff_mass_kg * r * r
        com = (m * com + cuff_mass_kg * r) / (m + cuff_mass_kg)
        m += cuff_mass_kg
    return LegParams(mass_kg=m, length_m=length, com_m=com, inertia_kgm2=inertia)
