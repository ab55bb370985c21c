"""Pre-flight validation: a plan flies only if every check passes.

Checks, on the timed trajectories of :meth:`FlightPlan.sample` at ``sample_hz``:

- one URI per drone (as many URIs as drones, no repeats, each a cflib link URI);
- geofence: every position inside the arena plus ``margin_m`` and below ``ceiling_m``;
- minimum separation between every pair of airborne drones (above ``min_altitude_m``);
- speed and acceleration limits (finite differences of the sampled trajectories; accelerations of
  velocities averaged over ``accel_window_s``);
- battery: the preset's power model over each drone's flight, within the battery less its reserve.

:func:`validate` returns every violation in time order; :func:`check_plan` raises
:class:`PlanRejected` naming the first one.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ..energy import CRAZYFLIE_2_1, DronePreset
from .plan import FlightPlan

__all__ = ["Limits", "Violation", "PlanRejected", "validate", "check_plan"]

_URI = re.compile(r"^(radio|udp|usb|debug|serial|tcp)://\S+$")


@dataclass(frozen=True)
class Limits:
    margin_m: float = 0.3
    ceiling_m: float = 2.0
    min_separation_m: float = 0.25  # M-SET's minimum separation between Crazyflies
    min_altitude_m: float = 0.1
    max_speed_mps: float = 1.0
    max_accel_mps2: float = 2.0
    accel_window_s: float = 0.5  # accelerations of velocities averaged over this window
    battery_reserve: float = 0.2
    sample_hz: float = 20.0

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            positive = name in ("ceiling_m", "max_speed_mps", "max_accel_mps2", "accel_window_s", "sample_hz")
            if not np.isfinite(value) or value < 0 or (positive and value == 0):
                raise ValueError(f"limit {name} must be {'positive' if positive else '>= 0'}, got {value!r}")
        if self.battery_reserve >= 1:
            raise ValueError(f"limit battery_reserve must be below 1, got {self.battery_reserve!r}")


@dataclass(frozen=True)
class Violation:
    check: str
    message: str
    t_s: float | None = None
    drone: str | None = None

    def __str__(self) -> str:
        when = "" if self.t_s is None else f"t = {self.t_s:.2f} s: "
        return f"{self.check}: {when}{self.message}"


class PlanRejected(ValueError):
    def __init__(self, violations: list[Violation]) -> None:
        self.violations = violations
        more = f" (and {len(violations) - 1} more)" if len(violations) > 1 else ""
        super().__init__(f"plan refused: {violations[0]}{more}")


def validate(plan: FlightPlan, uris: list[str], limits: Limits = Limits(),
             preset: DronePreset = CRAZYFLIE_2_1, battery_fraction: list[float] | None = None) -> list[Violation]:
    out: list[Violation] = []
    names = [d.agent for d in plan.drones]
    if len(uris) != plan.n_drones:
        out.append(Violation("uris", f"{len(uris)} URI(s) for {plan.n_drones} drones ({', '.join(names)})"))
    seen: dict[str, int] = {}
    for k, uri in enumerate(uris):
        if not _URI.match(uri):
            out.append(Violation("uris", f"{uri!r} is not a Crazyflie link URI (radio://..., udp://...)"))
        if uri in seen:
            out.append(Violation("uris", f"{uri!r} is given to drone {seen[uri]} and drone {k}"))
        seen.setdefault(uri, k)

    dt = 1.0 / limits.sample_hz
    times = np.arange(0.0, plan.duration_s + dt / 2, dt)
    pos = plan.sample(times)
    xmin, ymin, xmax, ymax = plan.arena
    m = limits.margin_m
    outside = ((pos[..., 0] < xmin - m) | (pos[..., 0] > xmax + m) | (pos[..., 1] < ymin - m)
               | (pos[..., 1] > ymax + m) | (pos[..., 2] > limits.ceiling_m))
    for k, i in _first_per_drone(outside):
        x, y, z = pos[k, i]
        out.append(Violation("geofence", f"{names[i]} at ({x:.2f}, {y:.2f}, {z:.2f}) m leaves the arena "
                             f"[{xmin - m:.2f}, {xmax + m:.2f}] x [{ymin - m:.2f}, {ymax + m:.2f}] x "
                             f"[0, {limits.ceiling_m:.2f}] m", float(times[k]), names[i]))

    airborne = pos[..., 2] > limits.min_altitude_m
    n = plan.n_drones
    if n > 1:
        iu, ju = np.triu_indices(n, 1)
        d = np.linalg.norm(pos[:, iu] - pos[:, ju], axis=-1)
        close = (d < limits.min_separation_m) & airborne[:, iu] & airborne[:, ju]
        if close.any():
            k, p = np.argwhere(close)[0]
            out.append(Violation("separation", f"{names[iu[p]]} and {names[ju[p]]} are {d[k, p]:.3f} m apart "
                                 f"(minimum {limits.min_separation_m:.3f} m)", float(times[k]), names[iu[p]]))

    vel = np.diff(pos, axis=0) / dt
    speed = np.linalg.norm(vel, axis=-1)
    for k, i in _first_per_drone(speed > limits.max_speed_mps):
        out.append(Violation("speed", f"{names[i]} flies at {speed[k, i]:.2f} m/s (limit "
                             f"{limits.max_speed_mps:.2f} m/s)", float(times[k]), names[i]))
    # Straight legs change velocity at once on paper; the drones' controllers smooth that over a
    # fraction of a second, so accelerations are judged on window-averaged velocities.
    w = max(1, int(round(limits.accel_window_s / dt)))
    if len(vel) > w:
        csum = np.cumsum(np.concatenate([np.zeros((1,) + vel.shape[1:]), vel]), axis=0)
        smooth = (csum[w:] - csum[:-w]) / w
        acc = np.linalg.norm(smooth[w:] - smooth[:-w], axis=-1) / (w * dt)
        for k, i in _first_per_drone(acc > limits.max_accel_mps2):
            out.append(Violation("acceleration", f"{names[i]} accelerates at {acc[k, i]:.2f} m/s^2 (limit "
                                 f"{limits.max_accel_mps2:.2f} m/s^2)", float(times[k + w]), names[i]))

    horizontal = np.linalg.norm(vel[..., :2], axis=-1)
    power = np.asarray(preset.power.power_w(np.minimum(horizontal, 5.0)))
    energy = (power * airborne[1:]).sum(axis=0) * dt
    start = np.ones(n) if battery_fraction is None else np.asarray(battery_fraction, dtype=np.float64)
    usable = (start - limits.battery_reserve) * preset.battery_j
    for i in np.nonzero(energy > usable)[0]:
        out.append(Violation("battery", f"{names[i]} needs {energy[i]:.0f} J, {usable[i]:.0f} J are usable "
                             f"(battery {start[i]:.0%} less a {limits.battery_reserve:.0%} reserve)",
                             float(times[-1]), names[i]))
    return sorted(out, key=lambda v: (-1.0 if v.t_s is None else v.t_s))


def _first_per_drone(mask: np.ndarray) -> list[tuple[int, int]]:
    """(time index, drone) of the first True per drone."""
    return [(int(np.argmax(mask[:, i])), i) for i in range(mask.shape[1]) if mask[:, i].any()]


def check_plan(plan: FlightPlan, uris: list[str], limits: Limits = Limits(), preset: DronePreset = CRAZYFLIE_2_1,
               battery_fraction: list[float] | None = None) -> None:
    """Raise :class:`PlanRejected` naming the first violation, if any."""
    violations = validate(plan, uris, limits, preset, battery_fraction)
    if violations:
        raise PlanRejected(violations)
