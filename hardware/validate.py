"""Pre-flight validation: a plan flies only if it is safe in the lab.

Every limit comes from the lab (:class:`Lab`: its arena and geofence, altitude band, separation,
speed and acceleration limits, battery capacity and reserve, and the charge the drones are assumed
to take off with; the M-SET testbed by default, or a JSON file read by :func:`load_lab`), never
from the trace the plan was made of: a trace's arena and altitude are checked against the lab, and
its battery fractions are not used at all.

Checks, in this order; the first three need no sampling, and a plan that fails them is refused
before any sampling array is built:

1. one URI per drone (as many URIs as drones, no repeats, each a cflib link URI);
2. the plan's numbers: every time, position, leg and setpoint finite; take-off, landing, legs and
   the control period positive; every drone's landing after its last command; the flight altitude
   (and every leg's) inside the lab's altitude band; the trace's arena inside the lab's geofence;
   the separation setting not below :data:`SEPARATION_FLOOR_M` unless explicitly allowed;
3. flight length: no drone's flight (take-off to landed) may last longer than its battery (the
   lab's capacity at the assumed start charge, less the reserve) keeps it in the air at the power
   model's least power. This bounds the samples below to ``sample_hz`` times a few hundred seconds
   per drone, whatever the trace claims;
4. on the timed trajectories of :meth:`FlightPlan.sample` at ``sample_hz`` (what the dry run
   flies; in setpoints mode the setpoints integrated, not the recorded positions): the geofence
   (the lab's arena plus its margin, below its ceiling); the minimum separation between every pair
   of drones of which at least one is airborne (above :data:`AIRBORNE_M`); speed and acceleration
   (finite differences; accelerations of velocities averaged over ``accel_window_s``); the
   commanded speeds exactly (each ``go_to`` leg's, 15/8 of its mean for smooth legs, and each
   setpoint's, so fast commands between samples cannot hide); the battery (the power model over
   each drone's whole flight); and how far each drone strays from the recorded positions it
   replays (``max_deviation_m``).

:func:`validate` returns every violation in time order; :func:`check_plan` raises
:class:`PlanRejected` naming the first one.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ..energy import CRAZYFLIE_2_1, DronePreset
from .plan import FlightPlan

__all__ = ["SEPARATION_FLOOR_M", "AIRBORNE_M", "Lab", "TESTBED_LAB", "LabError", "load_lab", "Violation",
           "PlanRejected", "validate", "check_plan"]

_URI = re.compile(r"^(radio|udp|usb|debug|serial|tcp)://\S+$")

# A Crazyflie 2.1 measures 92 mm between diagonally opposite motors, and its 47 mm propellers reach
# about 0.07 m from its centre: two drones closer than about 0.14 m centre to centre touch
# propellers. 0.15 m leaves a centimetre for the position estimate; a separation setting below it
# plans contacts and needs an explicit override.
SEPARATION_FLOOR_M = 0.15
AIRBORNE_M = 0.1  # above this height a drone is airborne (below it: on or leaving its pad)
_MAX_PAIR_SAMPLES = 1 << 18  # pairwise distances are computed in chunks of this many values


def _is_number(value) -> bool:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


@dataclass(frozen=True)
class Lab:
    """The lab a plan must be safe in. The defaults are the M-SET testbed: the walls around the 2x3
    screen, the 0.5 m sensing altitude inside a 0.3 to 1.5 m band, M-SET's 0.25 m minimum
    separation between Crazyflies, Crazyflie 2.1 batteries (3330 J) charged full.

    Attributes:
        arena: ``(xmin, ymin, xmax, ymax)`` of the flying area, metres, in the position system's frame.
        margin_m: the geofence is the arena grown by this margin on every side.
        ceiling_m: no drone may climb above this height.
        min_altitude_m, max_altitude_m: the band the plan's flight altitude must lie in
            (``min_altitude_m`` above the airborne threshold :data:`AIRBORNE_M`).
        min_separation_m: the least centre-to-centre distance between two drones while either is
            airborne; below :data:`SEPARATION_FLOOR_M` only with an explicit override.
        max_speed_mps, max_accel_mps2: speed and acceleration limits; accelerations are those of
            velocities averaged over ``accel_window_s`` (the drones' controllers smooth a leg's
            sudden change of velocity over a fraction of a second).
        battery_j: the energy of a full battery; ``battery_reserve`` the fraction never planned.
        start_charge: the charge the drones are assumed to take off with (fraction of full).
        max_deviation_m: how far the flown path may stray from the recorded positions it replays.
        sample_hz: the rate at which the trajectories are checked.
    """

    arena: tuple[float, float, float, float] = (-1.1, -0.75, 1.1, 0.75)
    margin_m: float = 0.3
    ceiling_m: float = 2.0
    min_altitude_m: float = 0.3
    max_altitude_m: float = 1.5
    min_separation_m: float = 0.25
    max_speed_mps: float = 1.0
    max_accel_mps2: float = 2.0
    accel_window_s: float = 0.5
    battery_j: float = CRAZYFLIE_2_1.battery_j
    battery_reserve: float = 0.2
    start_charge: float = 1.0
    max_deviation_m: float = 0.1
    sample_hz: float = 20.0

    def __post_init__(self) -> None:
        arena = self.arena
        if (isinstance(arena, (str, bytes)) or not hasattr(arena, "__len__") or len(arena) != 4
                or not all(_is_number(v) for v in arena)):
            raise ValueError(f"lab arena must be four finite numbers [xmin, ymin, xmax, ymax], got {arena!r}")
        xmin, ymin, xmax, ymax = (float(v) for v in arena)
        if not (xmin < xmax and ymin < ymax):
            raise ValueError(f"lab arena {list(arena)} is empty (needs xmin < xmax and ymin < ymax)")
        object.__setattr__(self, "arena", (xmin, ymin, xmax, ymax))
        for f in fields(self):
            if f.name == "arena":
                continue
            value = getattr(self, f.name)
            if not _is_number(value):
                raise ValueError(f"lab {f.name} must be a finite number, got {value!r}")
            zero_ok = f.name in ("margin_m", "battery_reserve")
            if value < 0 or (value == 0 and not zero_ok):
                raise ValueError(f"lab {f.name} must be {'>= 0' if zero_ok else 'positive'}, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        if self.min_altitude_m <= AIRBORNE_M:
            raise ValueError(f"lab min_altitude_m must be above the airborne threshold {AIRBORNE_M} m, "
                             f"got {self.min_altitude_m!r}")
        if not self.min_altitude_m <= self.max_altitude_m <= self.ceiling_m:
            raise ValueError(f"lab altitudes must satisfy min_altitude_m <= max_altitude_m <= ceiling_m, got "
                             f"{self.min_altitude_m!r}, {self.max_altitude_m!r}, {self.ceiling_m!r}")
        if self.battery_reserve >= 1:
            raise ValueError(f"lab battery_reserve must be below 1, got {self.battery_reserve!r}")
        if self.start_charge > 1:
            raise ValueError(f"lab start_charge must be at most 1 (a full battery), got {self.start_charge!r}")
        if not 1.0 <= self.sample_hz <= 1000.0:
            raise ValueError(f"lab sample_hz must be in [1, 1000], got {self.sample_hz!r}")

    @property
    def geofence(self) -> tuple[float, float, float, float]:
        """The arena grown by the margin: ``(xmin, ymin, xmax, ymax)`` in metres."""
        xmin, ymin, xmax, ymax = self.arena
        m = self.margin_m
        return (xmin - m, ymin - m, xmax + m, ymax + m)

    @property
    def usable_j(self) -> float:
        """The energy a flight may plan to use: the start charge less the reserve."""
        return (self.start_charge - self.battery_reserve) * self.battery_j


TESTBED_LAB = Lab()


class LabError(ValueError):
    """A lab configuration file that cannot be used; the message names the file and the key."""


def load_lab(path: str | os.PathLike) -> Lab:
    """Read a lab configuration: a JSON object with any of :class:`Lab`'s fields (the rest keep the
    testbed's values); unknown keys are refused."""
    path = Path(path)
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except OSError as exc:
        raise LabError(f"{path}: cannot read the lab configuration ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise LabError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None
    except json.JSONDecodeError as exc:
        raise LabError(f"{path}:{exc.lineno}: not JSON ({exc.msg})") from None
    if not isinstance(data, dict):
        raise LabError(f"{path}: a lab configuration is a JSON object of settings, got {type(data).__name__}")
    known = [f.name for f in fields(Lab)]
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise LabError(f"{path}: unknown key(s) {', '.join(map(repr, unknown))}; a lab configuration takes "
                       f"{', '.join(known)}")
    try:
        return Lab(**data)
    except ValueError as exc:
        raise LabError(f"{path}: {exc}") from None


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


def validate(plan: FlightPlan, uris: list[str], lab: Lab = TESTBED_LAB, preset: DronePreset = CRAZYFLIE_2_1,
             allow_separation_below_floor: bool = False) -> list[Violation]:
    """Every violation of ``plan`` in ``lab``, in time order (see the module docstring); ``preset``
    gives the power model. ``allow_separation_below_floor`` accepts a lab whose minimum separation
    lies below :data:`SEPARATION_FLOOR_M` (never 0 or less: :class:`Lab` refuses those)."""
    out = _check_uris(plan, uris) + _check_numbers(plan, lab)
    if lab.min_separation_m < SEPARATION_FLOOR_M and not allow_separation_below_floor:
        out.append(Violation("separation", f"the minimum separation {lab.min_separation_m:.3f} m is below the "
                             f"{SEPARATION_FLOOR_M:.2f} m floor at which Crazyflies touch propellers; allow it "
                             f"explicitly (mset fly --allow-separation-below-floor) to fly it anyway"))
    if not out:
        out += _check_flight_length(plan, lab, preset)
    if not out:
        out += _check_trajectories(plan, lab, preset) + _check_commanded_speeds(plan, lab) + _check_deviation(plan, lab)
    return sorted(out, key=lambda v: (-1.0 if v.t_s is None else v.t_s))


def check_plan(plan: FlightPlan, uris: list[str], lab: Lab = TESTBED_LAB, preset: DronePreset = CRAZYFLIE_2_1,
               allow_separation_below_floor: bool = False) -> None:
    """Raise :class:`PlanRejected` naming the first violation, if any."""
    violations = validate(plan, uris, lab, preset, allow_separation_below_floor)
    if violations:
        raise PlanRejected(violations)


def _check_uris(plan: FlightPlan, uris: list[str]) -> list[Violation]:
    out = []
    names = [d.agent for d in plan.drones]
    if len(uris) != plan.n_drones:
        out.append(Violation("uris", f"{len(uris)} URI(s) for {plan.n_drones} drones ({', '.join(names)})"))
    seen: dict[str, int] = {}
    for k, uri in enumerate(uris):
        if not isinstance(uri, str) or not _URI.match(uri):
            out.append(Violation("uris", f"{uri!r} is not a Crazyflie link URI (radio://..., udp://...)"))
        elif uri in seen:
            out.append(Violation("uris", f"{uri!r} is given to drone {seen[uri]} and drone {k}"))
        seen.setdefault(uri, k)
    return out


def _box(b) -> str:
    return f"[{b[0]:.2f}, {b[2]:.2f}] x [{b[1]:.2f}, {b[3]:.2f}] m"


def _finite(*values) -> bool:
    try:
        return bool(np.isfinite(np.asarray(values, dtype=np.float64)).all())
    except (TypeError, ValueError, OverflowError):
        return False


def _check_numbers(plan: FlightPlan, lab: Lab) -> list[Violation]:
    """The plan's own numbers, before anything is sampled from them."""
    out = []

    def bad(message: str, drone: str | None = None, check: str = "plan") -> None:
        out.append(Violation(check, message, drone=drone))

    if plan.mode not in ("waypoints", "setpoints"):
        bad(f"mode {plan.mode!r} is neither 'waypoints' nor 'setpoints'")
    if plan.n_drones < 1:
        bad("the plan has no drone")
    for name in ("takeoff_s", "land_s", "dt_s"):
        value = getattr(plan, name)
        if not (_finite(value) and value > 0):
            bad(f"{name} must be a positive number of seconds, got {value!r}")
    lo, hi = lab.min_altitude_m, lab.max_altitude_m
    if not (_finite(plan.altitude_m) and lo <= plan.altitude_m <= hi):
        bad(f"the flight altitude {plan.altitude_m!r} m is outside the lab's altitude band [{lo:.2f}, {hi:.2f}] m",
            check="altitude")
    fence = lab.geofence
    arena = plan.arena
    if not (isinstance(arena, (tuple, list)) and len(arena) == 4 and _finite(*arena)):
        bad(f"the trace's arena {arena!r} is not four finite numbers", check="arena")
    elif not (fence[0] <= arena[0] < arena[2] <= fence[2] and fence[1] <= arena[1] < arena[3] <= fence[3]):
        bad(f"the trace's arena {_box(arena)} does not lie inside the lab's geofence {_box(fence)}", check="arena")
    if out:
        return out  # the per-drone times below are measured from take-off
    for d in plan.drones:
        if not (isinstance(d.start, (tuple, list)) and len(d.start) == 2 and _finite(*d.start)):
            bad(f"{d.agent}'s start {d.start!r} is not a finite (x, y)", d.agent)
        last = plan.takeoff_s
        if plan.mode == "waypoints":
            for k, leg in enumerate(d.legs):
                if not (_finite(leg.x, leg.y, leg.z, leg.duration_s) and leg.duration_s > 0):
                    bad(f"{d.agent}'s go_to leg {k} ({leg.x!r}, {leg.y!r}, {leg.z!r}) m in {leg.duration_s!r} s "
                        "needs finite numbers and a positive duration", d.agent)
                    break
                if not lo <= leg.z <= hi:
                    bad(f"{d.agent}'s go_to leg {k} flies at {leg.z!r} m, outside the lab's altitude band "
                        f"[{lo:.2f}, {hi:.2f}] m", d.agent, "altitude")
                    break
                last += leg.duration_s
        else:
            sp = d.setpoints
            if not (isinstance(sp, np.ndarray) and sp.ndim == 2 and sp.shape[1] == 2 and np.isfinite(sp).all()):
                bad(f"{d.agent}'s setpoints must be finite (vx, vy) rows", d.agent)
            else:
                last += len(sp) * plan.dt_s
        if not (_finite(d.land_at_s) and d.land_at_s >= last - 1e-9):
            bad(f"{d.agent} lands at {d.land_at_s!r} s, before its last command ends at {last:.2f} s", d.agent)
        ref = d.reference
        if ref is not None and not (isinstance(ref, np.ndarray) and ref.ndim == 2 and ref.shape[1] == 3
                                    and np.isfinite(ref).all()):
            bad(f"{d.agent}'s recorded path must be finite (t, x, y) rows", d.agent)
    return out


def _least_power_w(lab: Lab, preset: DronePreset) -> float:
    """The power model's least power at any speed the lab allows (W)."""
    return float(np.min(preset.power.power_w(np.linspace(0.0, lab.max_speed_mps, 201))))


def _check_flight_length(plan: FlightPlan, lab: Lab, preset: DronePreset) -> list[Violation]:
    """Refuse flights longer than any battery allows, before anything is sampled."""
    if lab.usable_j <= 0:
        return [Violation("battery", f"the assumed start charge {lab.start_charge:.0%} leaves nothing above the "
                                     f"{lab.battery_reserve:.0%} reserve")]
    least_w = _least_power_w(lab, preset)
    longest_s = lab.usable_j / least_w
    out = []
    for d in plan.drones:
        flight_s = d.land_at_s + plan.land_s
        if flight_s > longest_s:
            out.append(Violation("battery", f"{d.agent}'s flight lasts {flight_s:.1f} s; {lab.usable_j:.0f} J "
                                 f"(a {lab.battery_j:.0f} J battery at {lab.start_charge:.0%} less a "
                                 f"{lab.battery_reserve:.0%} reserve) last at most {longest_s:.1f} s even at the "
                                 f"least power of {least_w:.2f} W", drone=d.agent))
    return out


def _first_per_drone(mask: np.ndarray) -> list[tuple[int, int]]:
    """(time index, drone) of the first True per drone."""
    return [(int(np.argmax(mask[:, i])), i) for i in range(mask.shape[1]) if mask[:, i].any()]


def _check_trajectories(plan: FlightPlan, lab: Lab, preset: DronePreset) -> list[Violation]:
    """Geofence, separation, speed, acceleration and battery on the sampled trajectories."""
    out = []
    names = [d.agent for d in plan.drones]
    n = plan.n_drones
    dt = 1.0 / lab.sample_hz
    times = np.arange(0.0, plan.duration_s + dt / 2, dt)
    pos = plan.sample(times)
    xmin, ymin, xmax, ymax = lab.geofence
    outside = ((pos[..., 0] < xmin) | (pos[..., 0] > xmax) | (pos[..., 1] < ymin) | (pos[..., 1] > ymax)
               | (pos[..., 2] > lab.ceiling_m))
    for k, i in _first_per_drone(outside):
        x, y, z = pos[k, i]
        out.append(Violation("geofence", f"{names[i]} at ({x:.2f}, {y:.2f}, {z:.2f}) m leaves the lab's geofence "
                             f"[{xmin:.2f}, {xmax:.2f}] x [{ymin:.2f}, {ymax:.2f}] x [0, {lab.ceiling_m:.2f}] m",
                             float(times[k]), names[i]))

    airborne = pos[..., 2] > AIRBORNE_M
    if n > 1:
        iu, ju = np.triu_indices(n, 1)
        chunk = max(1, _MAX_PAIR_SAMPLES // len(iu))
        for a in range(0, len(times), chunk):
            p = pos[a:a + chunk]
            d = np.linalg.norm(p[:, iu] - p[:, ju], axis=-1)
            close = (d < lab.min_separation_m) & (airborne[a:a + chunk, iu] | airborne[a:a + chunk, ju])
            if close.any():
                k, q = np.argwhere(close)[0]
                out.append(Violation("separation", f"{names[iu[q]]} and {names[ju[q]]} are {d[k, q]:.3f} m apart "
                                     f"(minimum {lab.min_separation_m:.3f} m)", float(times[a + k]), names[iu[q]]))
                break

    vel = np.diff(pos, axis=0) / dt
    speed = np.linalg.norm(vel, axis=-1)
    for k, i in _first_per_drone(speed > lab.max_speed_mps):
        out.append(Violation("speed", f"{names[i]} flies at {speed[k, i]:.2f} m/s (limit "
                             f"{lab.max_speed_mps:.2f} m/s)", float(times[k]), names[i]))
    w = max(1, int(round(lab.accel_window_s / dt)))
    if len(vel) > w:
        csum = np.cumsum(np.concatenate([np.zeros((1,) + vel.shape[1:]), vel]), axis=0)
        smooth = (csum[w:] - csum[:-w]) / w
        acc = np.linalg.norm(smooth[w:] - smooth[:-w], axis=-1) / (w * dt)
        for k, i in _first_per_drone(acc > lab.max_accel_mps2):
            out.append(Violation("acceleration", f"{names[i]} accelerates at {acc[k, i]:.2f} m/s^2 (limit "
                                 f"{lab.max_accel_mps2:.2f} m/s^2)", float(times[k + w]), names[i]))

    # The motors run from take-off until the landing ends, whatever height the plan says.
    flying = times[1:, None] <= np.array([d.land_at_s + plan.land_s for d in plan.drones])[None, :]
    horizontal = np.linalg.norm(vel[..., :2], axis=-1)
    power = np.asarray(preset.power.power_w(np.minimum(horizontal, 5.0)))
    energy = (power * flying).sum(axis=0) * dt
    for i in np.nonzero(energy > lab.usable_j)[0]:
        out.append(Violation("battery", f"{names[i]} needs {energy[i]:.0f} J, {lab.usable_j:.0f} J are usable "
                             f"(a {lab.battery_j:.0f} J battery at {lab.start_charge:.0%} less a "
                             f"{lab.battery_reserve:.0%} reserve)", float(times[-1]), names[i]))
    return out


def _check_commanded_speeds(plan: FlightPlan, lab: Lab) -> list[Violation]:
    """The speed of every command, exactly: a fast setpoint or short leg between samples still counts."""
    out = []
    for d in plan.drones:
        if plan.mode == "waypoints":
            ends = np.array([(leg.x, leg.y, leg.z) for leg in d.legs]).reshape(-1, 3)
            starts = np.vstack([(*d.start, plan.altitude_m), ends[:-1]])
            durations = np.array([leg.duration_s for leg in d.legs])
            peak = 1.0 if plan.linear else 15.0 / 8.0  # the minimum-jerk profile's top speed over its mean
            speed = peak * np.linalg.norm(ends - starts, axis=1) / np.maximum(durations, 1e-12)
            begin = plan.takeoff_s + np.concatenate([[0.0], np.cumsum(durations)[:-1]])
            what = "go_to leg"
        else:
            sp = d.setpoints
            speed = np.hypot(sp[:, 0], sp[:, 1])
            begin = plan.takeoff_s + plan.dt_s * np.arange(len(sp))
            what = "setpoint"
        fast = speed > lab.max_speed_mps + 1e-9
        if fast.any():
            k = int(np.argmax(fast))
            out.append(Violation("speed", f"{d.agent}'s {what} {k} commands {speed[k]:.2f} m/s (limit "
                                 f"{lab.max_speed_mps:.2f} m/s)", float(begin[k]), d.agent))
    return out


def _check_deviation(plan: FlightPlan, lab: Lab) -> list[Violation]:
    """How far each drone's flown path strays from the recorded positions it replays."""
    out = []
    for i, d in enumerate(plan.drones):
        if d.reference is None or not len(d.reference):
            continue
        flown = plan.sample_drone(i, d.reference[:, 0])[:, :2]
        err = np.hypot(*(flown - d.reference[:, 1:]).T)
        far = err > lab.max_deviation_m
        if far.any():
            k = int(np.argmax(far))
            out.append(Violation("deviation", f"{d.agent} would fly {err[k]:.3f} m from its recorded position "
                                 f"(the lab allows {lab.max_deviation_m:.3f} m): its "
                                 f"{'setpoints do not produce' if plan.mode == 'setpoints' else 'legs do not follow'}"
                                 " the recorded path", float(d.reference[k, 0]), d.agent))
    return out
