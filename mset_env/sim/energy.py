"""Power model, battery and drone presets.

The power model follows Stolaroff et al. (2018), "Energy use and life cycle greenhouse gas emissions
of drones for commercial package delivery", Nature Communications 9:409, momentum theory:

- drag ``D = 0.5 * rho * C_D * A_f * v_air^2`` on the projected (frontal) area ``A_f``;
- thrust balances weight and drag, ``T = sqrt((m g)^2 + D^2)``, tilting the rotor disc by
  ``alpha = atan(D / (m g))``;
- the induced velocity ``v_i`` solves ``v_i = T / (2 rho A sqrt((v cos a)^2 + (v sin a + v_i)^2))``
  with ``A`` the total rotor disc area;
- power ``P = T (v sin a + v_i) / eta``; at ``v = 0`` this is the hover power
  ``T^1.5 / (eta sqrt(2 rho A))``.

``eta`` lumps propeller, motor, controller and electronics losses. The Crazyflie 2.1 preset is
calibrated to the real aircraft: a 250 mAh, 3.7 V LiPo (3330 J) lasts about 7 minutes in hover, so
hover draws about 7.9 W and ``eta`` is about 0.17. (M-SET's paper quotes 1.76 W for this drone,
which would keep it flying for half an hour; that figure is the ideal induced power with a high
efficiency and cannot drain the battery in the 7 minutes the aircraft actually flies.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

__all__ = ["PowerModel", "DronePreset", "CRAZYFLIE_2_1", "PRESETS", "power_table"]

GRAVITY_MPS2 = 9.81
AIR_DENSITY_KGM3 = 1.225


@dataclass(frozen=True)
class PowerModel:
    """Electrical power of a multirotor as a function of airspeed (Stolaroff et al. 2018).

    Attributes:
        mass_kg: take-off mass including battery and payload.
        n_rotors: number of rotors.
        rotor_diameter_m: diameter of one rotor.
        frontal_area_m2: projected area facing the relative wind, for parasitic drag.
        drag_coefficient: ``C_D`` of the airframe.
        efficiency: overall efficiency ``eta`` from electrical power to induced power.
        air_density_kgm3: ``rho``.
    """

    mass_kg: float
    n_rotors: int
    rotor_diameter_m: float
    frontal_area_m2: float
    drag_coefficient: float
    efficiency: float
    air_density_kgm3: float = AIR_DENSITY_KGM3
    gravity_mps2: float = GRAVITY_MPS2

    @property
    def disc_area_m2(self) -> float:
        """Total rotor disc area ``A``."""
        return self.n_rotors * math.pi * (self.rotor_diameter_m / 2) ** 2

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_mps2

    def hover_power_w(self) -> float:
        """``T^1.5 / (eta sqrt(2 rho A))`` with ``T = m g``."""
        t = self.weight_n
        return t**1.5 / (self.efficiency * math.sqrt(2 * self.air_density_kgm3 * self.disc_area_m2))

    def drag_n(self, airspeed_mps):
        v = np.asarray(airspeed_mps, dtype=np.float64)
        return 0.5 * self.air_density_kgm3 * self.drag_coefficient * self.frontal_area_m2 * v * v

    def power_w(self, airspeed_mps):
        """Electrical power in watts at the given airspeed(s) in m/s (level flight).

        Accepts a scalar or an array; the induced velocity is found by Newton's method, which
        converges from the hover value because the residual is monotone in ``v_i``.
        """
        v = np.abs(np.asarray(airspeed_mps, dtype=np.float64))
        rho, area = self.air_density_kgm3, self.disc_area_m2
        drag = self.drag_n(v)
        thrust = np.hypot(self.weight_n, drag)
        alpha = np.arctan2(drag, self.weight_n)
        a = v * np.cos(alpha)
        b = v * np.sin(alpha)
        vi = np.sqrt(thrust / (2 * rho * area)) * np.ones_like(v)
        k = thrust / (2 * rho * area)
        for _ in range(50):
            root = np.sqrt(a * a + (b + vi) ** 2)
            f = vi - k / root
            df = 1 + k * (b + vi) / root**3
            step = f / df
            vi = np.maximum(vi - step, 0.0)
            if np.all(np.abs(step) < 1e-13):
                break
        power = thrust * (b + vi) / self.efficiency
        return float(power) if power.ndim == 0 else power

    def energy_j(self, flight_m: float, speed_mps: float, hover_s: float) -> float:
        """Energy of flying ``flight_m`` metres at ``speed_mps`` and hovering ``hover_s`` seconds."""
        fly_s = flight_m / speed_mps if flight_m > 0 else 0.0
        return float(self.power_w(speed_mps)) * fly_s + self.hover_power_w() * hover_s


def power_table(model: PowerModel, max_airspeed_mps: float, n: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """Airspeeds and powers for fast interpolation in the simulation loop."""
    speeds = np.linspace(0.0, max_airspeed_mps, n)
    return speeds, np.asarray(model.power_w(speeds))


@dataclass(frozen=True)
class DronePreset:
    """Physical parameters of one drone type (SI units)."""

    name: str
    radius_m: float
    mass_kg: float
    max_speed_mps: float
    cruise_speed_mps: float
    accel_limit_mps2: float
    altitude_m: float
    battery_j: float
    battery_voltage_v: float
    battery_capacity_mah: float
    power: PowerModel = field(repr=False)

    def with_speed(self, max_speed_mps: float) -> "DronePreset":
        """The same drone flown at another top (and cruise) speed."""
        return replace(self, max_speed_mps=max_speed_mps, cruise_speed_mps=max_speed_mps)


def _crazyflie_efficiency(hover_target_w: float) -> float:
    ideal = PowerModel(mass_kg=0.032, n_rotors=4, rotor_diameter_m=0.047, frontal_area_m2=0.0025,
                       drag_coefficient=1.0, efficiency=1.0)
    return ideal.hover_power_w() / hover_target_w


# 250 mAh x 3.7 V = 3330 J; about 7 minutes of hover flight (Bitcraze) -> 3330 / 420 = 7.93 W.
_CF_BATTERY_J = 0.250 * 3.7 * 3600
_CF_HOVER_W = _CF_BATTERY_J / 420.0

CRAZYFLIE_2_1 = DronePreset(
    name="crazyflie-2.1",
    radius_m=0.05,
    mass_kg=0.032,
    max_speed_mps=0.1,
    cruise_speed_mps=0.1,
    accel_limit_mps2=0.5,
    altitude_m=0.5,
    battery_j=_CF_BATTERY_J,
    battery_voltage_v=3.7,
    battery_capacity_mah=250.0,
    power=PowerModel(mass_kg=0.032, n_rotors=4, rotor_diameter_m=0.047, frontal_area_m2=0.0025,
                     drag_coefficient=1.0, efficiency=_crazyflie_efficiency(_CF_HOVER_W)),
)

PRESETS = {CRAZYFLIE_2_1.name: CRAZYFLIE_2_1, "crazyflie": CRAZYFLIE_2_1}
