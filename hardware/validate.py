"""Pre-flight validation: a plan flies only if it is safe in the lab.

Every limit comes from the lab (:class:`Lab`: its arena and geofence, altitude band, separation,
speed and acceleration limits, battery capacity and reserve, and the charge the drones are assumed
to take off with; the M-SET testbed by default, or a JSON file read by :func:`load_lab`), never
from the trace the plan was made of: a trace's arena and altitude are checked against the lab, and
its battery fractions are not used at all. Every lab setting has a physical range
(:data:`LAB_RANGES`); a value outside it is refused.

Checks, in this order; the first three need no sampling, and a plan that fails them is refused
before any sampling array is built:

1. one URI per drone (as many URIs as drones, no repeats, each a cflib link URI);
2. the plan's numbers: at most the lab's ``max_drones`` drones; every time, position, leg and
   setpoint finite; every command on a tick of the flight loop (take-off, every ``go_to`` leg and
   the setpoint period whole numbers of ticks, so the loop sends each command on time and never
   two of a drone at once); every drone's landing after its last command; the flight altitude
   (and every leg's) inside the lab's altitude band; the trace's arena inside the lab's arena (the
   margin around it is a safety buffer, not room to plan in); the separation setting not below
   :data:`SEPARATION_FLOOR_M` unless explicitly allowed;
3. flight length: no drone's flight (take-off to landed) may last longer than its battery (the
   lab's capacity at the assumed start charge, less the reserve) keeps it in the air at the power
   model's least power. This bounds the samples below to ``sample_hz`` times a few hundred seconds
   per drone, whatever the trace claims;
4. on the timed trajectories of :meth:`FlightPlan.sample` at ``sample_hz`` (what the dry run
   flies; in setpoints mode the setpoints integrated, not the recorded positions): the geofence
   (the lab's arena plus its margin, below its ceiling); the minimum separation between every pair
   of drones of which at least one is airborne (above :data:`AIRBORNE_M`); downwash (for the same
   pairs, the minimum separation horizontally while one is less than :data:`DOWNWASH_HEIGHT_M`
   above the other: the separation is a vertical cylinder, not a sphere); speed; acceleration
   (the total variation of the velocity within any ``accel_window_s``, divided by the window, so
   back-and-forth commands cannot cancel out); the commanded speeds exactly (each ``go_to``
   leg's, 15/8 of its mean for smooth legs, and each setpoint's, so fast commands between samples
   cannot hide); the battery (the power model over
   each drone's whole flight); and how far each drone strays from the recorded positions it
   replays (``max_deviation_m``). Pairs are checked a block of samples at a time, so memory stays
   bounded whatever the number of drones the lab allows.

:func:`validate` returns every violation in time order; :func:`check_plan` raises
:class:`PlanRejected` naming the first one.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ..energy import CRAZYFLIE_2_1, DronePreset
from ..files import load_json, shown
from .plan import FLIGHT_PERIOD_S, FlightPlan, on_ticks

__all__ = ["SEPARATION_FLOOR_M", "AIRBORNE_M", "DOWNWASH_HEIGHT_M", "LAB_RANGES", "ARENA_LIMIT_M", "MAX_LAB_BYTES",
           "Lab", "TESTBED_LAB", "LabError", "load_lab", "Violation", "PlanRejected", "validate", "check_plan"]

_URI = re.compile(r"^(radio|udp|usb|debug|serial|tcp)://\S+$")

# A Crazyflie 2.1 measures 92 mm between diagonally opposite motors, and its 47 mm propellers reach
# about 0.07 m from its centre: two drones closer than about 0.14 m centre to centre touch
# propellers. 0.15 m leaves a centimetre for the position estimate; a separation setting below it
# plans contacts and needs an explicit override.
SEPARATION_FLOOR_M = 0.15
AIRBORNE_M = 0.1  # above this height a drone is airborne (below it: on or leaving its pad)
# A Crazyflie's downwash pushes down a drone below it well beyond the separation distance: while
# either of two drones is airborne, one less than this far above the other must still be the
# minimum separation away horizontally.
DOWNWASH_HEIGHT_M = 1.0
ARENA_LIMIT_M = 50.0  # every coordinate of a lab's arena lies within this of the origin
MAX_LAB_BYTES = 64 * 2**10  # a lab configuration is a few lines of JSON
_MAX_PAIR_SAMPLES = 1 << 18  # pairwise distances are computed in blocks of this many values

# The physical range of every numeric lab setting: (low, high, whether low itself is allowed, unit).
LAB_RANGES: dict[str, tuple[float, float, bool, str]] = {
    "margin_m": (0.0, 1.0, True, "m"),
    "ceiling_m": (AIRBORNE_M, 10.0, False, "m"),
    "min_altitude_m": (AIRBORNE_M, 10.0, False, "m"),
    "max_altitude_m": (AIRBORNE_M, 10.0, False, "m"),
    "min_separation_m": (0.0, 5.0, False, "m"),
    "max_speed_mps": (0.0, 3.0, False, "m/s"),
    "max_accel_mps2": (0.0, 10.0, False, "m/s^2"),
    "accel_window_s": (0.1, 1.0, True, "s"),
    "battery_j": (CRAZYFLIE_2_1.battery_j / 2, CRAZYFLIE_2_1.battery_j * 2, True, "J"),
    "battery_reserve": (0.0, 0.9, True, ""),
    "start_charge": (0.0, 1.0, False, ""),
    "max_deviation_m": (0.0, 1.0, False, "m"),
    "sample_hz": (10.0, 100.0, True, "Hz"),
    "max_drones": (1, 64, True, ""),
}


def _is_number(value) -> bool:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def _num(value: float, decimals: int) -> str:
    """``value`` with ``decimals`` decimals, or in ``g`` form if it is huge."""
    return f"{value:.{decimals}f}" if abs(value) < 1e6 else f"{value:.6g}"


def _pair(value: float, limit: float, decimals: int) -> tuple[str, str]:
    """``value`` and ``limit`` with ``decimals`` decimals, or with as many more as tell them apart
    (``0.24999 m apart (minimum 0.25000 m)``, not ``0.250 m apart (minimum 0.250 m)``)."""
    for d in range(decimals, 13):
        a, b = _num(value, d), _num(limit, d)
        if a != b:
            break
    return a, b


def _interval(low: float, high: float, low_ok: bool, unit: str) -> str:
    return f"{'[' if low_ok else '('}{low:g}, {high:g}]{' ' + unit if unit else ''}"


@dataclass(frozen=True)
class Lab:
    """The lab a plan must be safe in. The defaults are the M-SET testbed: the walls around the 2x3
    screen, the 0.5 m sensing altitude inside a 0.3 to 1.5 m band, M-SET's 0.25 m minimum
    separation between Crazyflies, Crazyflie 2.1 batteries (3330 J) charged full.

    Attributes (each in its range of :data:`LAB_RANGES`):
        arena: ``(xmin, ymin, xmax, ymax)`` of the flying area, metres, in the position system's
            frame, within :data:`ARENA_LIMIT_M` of the origin. A trace's arena must lie inside it.
        margin_m: the geofence is the arena grown by this margin on every side ([0, 1] m).
        ceiling_m: no drone may climb above this height ((0.1, 10] m).
        min_altitude_m, max_altitude_m: the band the plan's flight altitude must lie in
            (above the airborne threshold :data:`AIRBORNE_M`, at most ``ceiling_m``).
        min_separation_m: the least centre-to-centre distance between two drones while either is
            airborne ((0, 5] m); below :data:`SEPARATION_FLOOR_M` only with an explicit override.
        max_speed_mps, max_accel_mps2: speed and acceleration limits ((0, 3] m/s, (0, 10] m/s^2);
            the acceleration is the total variation of the velocity within any ``accel_window_s``
            ([0.1, 1] s) over that window (the drones' controllers smooth a leg's sudden change
            of velocity over a fraction of a second, but cannot undo many of them).
        battery_j: the energy of a full battery (within a factor of 2 of the Crazyflie 2.1's
            3330 J); ``battery_reserve`` the fraction never planned ([0, 0.9]).
        start_charge: the charge the drones are assumed to take off with (fraction of full, (0, 1]).
        max_deviation_m: how far the flown path may stray from the recorded positions it replays
            ((0, 1] m); a dry run or flight that strays further is stopped.
        sample_hz: the rate at which the trajectories are checked ([10, 100] Hz).
        max_drones: the most drones the lab flies at once (1 to 64).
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
    max_drones: int = 64

    def __post_init__(self) -> None:
        arena = self.arena
        if (isinstance(arena, (str, bytes)) or not hasattr(arena, "__len__") or len(arena) != 4
                or not all(_is_number(v) for v in arena)):
            raise ValueError(f"lab arena must be four finite numbers [xmin, ymin, xmax, ymax], got {shown(arena, 40)}")
        xmin, ymin, xmax, ymax = (float(v) for v in arena)
        if max(abs(xmin), abs(ymin), abs(xmax), abs(ymax)) > ARENA_LIMIT_M:
            raise ValueError(f"lab arena {shown(list(arena), 40)} must lie within {ARENA_LIMIT_M:g} m of the origin")
        if not (xmin < xmax and ymin < ymax):
            raise ValueError(f"lab arena {list(arena)} is empty (needs xmin < xmax and ymin < ymax)")
        object.__setattr__(self, "arena", (xmin, ymin, xmax, ymax))
        for f in fields(self):
            if f.name == "arena":
                continue
            value = getattr(self, f.name)
            low, high, low_ok, unit = LAB_RANGES[f.name]
            whole = f.name == "max_drones"
            if not _is_number(value) or (whole and not isinstance(value, (int, np.integer))):
                raise ValueError(f"lab {f.name} must be a finite {'whole ' if whole else ''}number, got "
                                 f"{shown(value, 40)}")
            if not (low < value <= high or (low_ok and value == low)):
                raise ValueError(f"lab {f.name} must be in {_interval(low, high, low_ok, unit)}, got {shown(value, 40)}")
            object.__setattr__(self, f.name, int(value) if whole else float(value))
        if not self.min_altitude_m <= self.max_altitude_m <= self.ceiling_m:
            raise ValueError(f"lab altitudes must satisfy min_altitude_m <= max_altitude_m <= ceiling_m, got "
                             f"{self.min_altitude_m!r}, {self.max_altitude_m!r}, {self.ceiling_m!r}")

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
    """Read a lab configuration: a regular file of at most :data:`MAX_LAB_BYTES` holding a JSON
    object with any of :class:`Lab`'s fields, each once (the rest keep the testbed's values);
    unknown keys are refused."""
    path = Path(path)
    data = load_json(path, MAX_LAB_BYTES, "the lab configuration", LabError)
    if not isinstance(data, dict):
        raise LabError(f"{path}: a lab configuration is a JSON object of settings, got {type(data).__name__}")
    known = [f.name for f in fields(Lab)]
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise LabError(f"{path}: unknown key(s) {', '.join(shown(k, 40) for k in unknown)}; a lab configuration takes "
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
             allow_separation_below_floor: bool = False, period_s: float = FLIGHT_PERIOD_S) -> list[Violation]:
    """Every violation of ``plan`` in ``lab``, in time order (see the module docstring); ``preset``
    gives the power model, ``period_s`` the flight loop's tick. ``allow_separation_below_floor``
    accepts a lab whose minimum separation lies below :data:`SEPARATION_FLOOR_M` (never 0 or less:
    :class:`Lab` refuses those)."""
    out = _check_uris(plan, uris) + _check_numbers(plan, lab, period_s)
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
               allow_separation_below_floor: bool = False, period_s: float = FLIGHT_PERIOD_S) -> None:
    """Raise :class:`PlanRejected` naming the first violation, if any."""
    violations = validate(plan, uris, lab, preset, allow_separation_below_floor, period_s)
    if violations:
        raise PlanRejected(violations)


def _check_uris(plan: FlightPlan, uris: list[str]) -> list[Violation]:
    out = []
    names = [d.agent for d in plan.drones]
    if len(uris) != plan.n_drones:
        shown = ", ".join(names[:8]) + (", ..." if len(names) > 8 else "")
        out.append(Violation("uris", f"{len(uris)} URI(s) for {plan.n_drones} drones ({shown})"))
    seen: dict[str, int] = {}
    for k, uri in enumerate(uris):
        if not isinstance(uri, str) or not _URI.match(uri):
            out.append(Violation("uris", f"{uri!r} is not a Crazyflie link URI (radio://..., udp://...)"))
        elif uri in seen:
            out.append(Violation("uris", f"{uri!r} is given to drone {seen[uri]} and drone {k}"))
        seen.setdefault(uri, k)
    return out


def _box(b) -> str:
    return f"[{_num(b[0], 2)}, {_num(b[2], 2)}] x [{_num(b[1], 2)}, {_num(b[3], 2)}] m"


def _finite(*values) -> bool:
    try:
        return bool(np.isfinite(np.asarray(values, dtype=np.float64)).all())
    except (TypeError, ValueError, OverflowError):
        return False


def _whole_ticks(duration_s: float, period_s: float) -> bool:
    """At least one tick, and a whole number of them."""
    return duration_s >= period_s * (1 - 1e-6) and on_ticks(duration_s, period_s)


def _check_numbers(plan: FlightPlan, lab: Lab, period_s: float) -> list[Violation]:
    """The plan's own numbers, before anything is sampled from them."""
    out = []

    def bad(message: str, drone: str | None = None, check: str = "plan") -> None:
        out.append(Violation(check, message, drone=drone))

    if plan.mode not in ("waypoints", "setpoints"):
        bad(f"mode {plan.mode!r} is neither 'waypoints' nor 'setpoints'")
    if plan.n_drones < 1:
        bad("the plan has no drone")
    if plan.n_drones > lab.max_drones:
        bad(f"the plan has {plan.n_drones} drones; the lab flies at most {lab.max_drones} (max_drones)")
    if not (_finite(period_s) and 0 < period_s):
        bad(f"the flight loop's period must be a positive number of seconds, got {period_s!r}")
    for name in ("takeoff_s", "land_s", "dt_s"):
        value = getattr(plan, name)
        if not (_finite(value) and value > 0):
            bad(f"{name} must be a positive number of seconds, got {value!r}")
    lo, hi = lab.min_altitude_m, lab.max_altitude_m
    if not (_finite(plan.altitude_m) and lo <= plan.altitude_m <= hi):
        bad(f"the flight altitude {plan.altitude_m!r} m is outside the lab's altitude band [{lo:.2f}, {hi:.2f}] m",
            check="altitude")
    room = lab.arena
    arena = plan.arena
    if not (isinstance(arena, (tuple, list)) and len(arena) == 4 and _finite(*arena)):
        bad(f"the trace's arena {shown(arena, 40)} is not four finite numbers", check="arena")
    elif not (room[0] - 1e-9 <= arena[0] < arena[2] <= room[2] + 1e-9
              and room[1] - 1e-9 <= arena[1] < arena[3] <= room[3] + 1e-9):
        bad(f"the trace's arena {_box(arena)} does not lie inside the lab's arena {_box(room)} (the "
            f"{lab.margin_m:.2f} m margin around it is a safety buffer, not room to plan in)", check="arena")
    if out:
        return out  # the per-drone times below are measured from take-off, in ticks
    ticks = f"a whole number of the flight loop's {period_s:g} s ticks"
    if not on_ticks(plan.takeoff_s, period_s):
        bad(f"takeoff_s = {plan.takeoff_s!r} s is not {ticks}")
    if plan.mode == "setpoints" and not _whole_ticks(plan.dt_s, period_s):
        bad(f"setpoints every {plan.dt_s:g} s are not {ticks}: the loop sends one command per drone a tick, so "
            "of several setpoints due at once only the last would count (plan_setpoints resamples a trace to the "
            "tick)")
    for d in plan.drones:
        if not (isinstance(d.start, (tuple, list)) and len(d.start) == 2 and _finite(*d.start)):
            bad(f"{d.agent}'s start {shown(d.start, 40)} is not a finite (x, y)", d.agent)
        last = plan.takeoff_s
        if plan.mode == "waypoints":
            for k, leg in enumerate(d.legs):
                if not (_finite(leg.x, leg.y, leg.z, leg.duration_s) and leg.duration_s > 0):
                    bad(f"{d.agent}'s go_to leg {k} ({leg.x!r}, {leg.y!r}, {leg.z!r}) m in {leg.duration_s!r} s "
                        "needs finite numbers and a positive duration", d.agent)
                    break
                if not _whole_ticks(leg.duration_s, period_s):
                    bad(f"{d.agent}'s go_to leg {k} lasts {leg.duration_s:g} s, not {ticks}: the loop would send "
                        "it late, or with the next leg in the same tick (plan_waypoints makes legs of whole ticks)",
                        d.agent)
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
            bad(f"{d.agent} lands at {d.land_at_s!r} s, before its last command ends at {_num(last, 2)} s", d.agent)
        elif not on_ticks(d.land_at_s, period_s):
            bad(f"{d.agent} lands at {d.land_at_s:g} s, not on one of the flight loop's {period_s:g} s ticks", d.agent)
        ref = d.reference
        if ref is not None and not (isinstance(ref, np.ndarray) and ref.ndim == 2 and ref.shape[1] == 3
                                    and np.isfinite(ref).all()):
            bad(f"{d.agent}'s recorded path must be finite (t, x, y) rows", d.agent)
    return out


def _least_power_w(lab: Lab, preset: DronePreset) -> float:
    """The power model's least power at any speed the lab allows (W)."""
    return float(np.min(preset.power.power_w(np.linspace(0.0, lab.max_speed_mps, 201))))


def _battery_words(lab: Lab) -> str:
    return (f"a {lab.battery_j:.0f} J battery at {lab.start_charge:.0%} less a {lab.battery_reserve:.0%} "
            "reserve")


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
            lasts, most = _pair(flight_s, longest_s, 1)
            out.append(Violation("battery", f"{d.agent}'s flight lasts {lasts} s; {lab.usable_j:.0f} J "
                                 f"({_battery_words(lab)}) last at most {most} s even at the least power of "
                                 f"{least_w:.2f} W", drone=d.agent))
    return out


def _check_trajectories(plan: FlightPlan, lab: Lab, preset: DronePreset) -> list[Violation]:
    """Geofence, speed, acceleration and battery per drone, then separation and downwash."""
    out = []
    names = [d.agent for d in plan.drones]
    dt = 1.0 / lab.sample_hz
    times = np.arange(0.0, plan.duration_s + dt / 2, dt)
    paths = [plan.trajectory(i) for i in range(plan.n_drones)]
    xmin, ymin, xmax, ymax = lab.geofence
    w = max(1, int(round(lab.accel_window_s / dt)))
    for i, (path, name) in enumerate(zip(paths, names)):
        pos = path.at(times)
        outside = ((pos[:, 0] < xmin) | (pos[:, 0] > xmax) | (pos[:, 1] < ymin) | (pos[:, 1] > ymax)
                   | (pos[:, 2] > lab.ceiling_m))
        if outside.any():
            k = int(np.argmax(outside))
            x, y, z = pos[k]
            out.append(Violation("geofence", f"{name} at ({x:.2f}, {y:.2f}, {z:.2f}) m leaves the lab's geofence "
                                 f"[{xmin:.2f}, {xmax:.2f}] x [{ymin:.2f}, {ymax:.2f}] x [0, {lab.ceiling_m:.2f}] m",
                                 float(times[k]), name))
        vel = np.diff(pos, axis=0) / dt
        speed = np.linalg.norm(vel, axis=-1)
        fast = speed > lab.max_speed_mps + 1e-9
        if fast.any():
            k = int(np.argmax(fast))
            value, limit = _pair(speed[k], lab.max_speed_mps, 2)
            out.append(Violation("speed", f"{name} flies at {value} m/s (limit {limit} m/s)", float(times[k]), name))
        # The velocity's total variation over every window of w samples: changes of direction add up.
        change = np.linalg.norm(np.diff(vel, axis=0), axis=-1)
        if change.size:
            span = min(w, change.size)
            total = np.concatenate([[0.0], np.cumsum(change)])
            acc = (total[span:] - total[:-span]) / (w * dt)
            hard = acc > lab.max_accel_mps2 + 1e-9
            if hard.any():
                k = int(np.argmax(hard))
                value, limit = _pair(acc[k], lab.max_accel_mps2, 2)
                out.append(Violation("acceleration", f"{name} accelerates at {value} m/s^2 over {w * dt:g} s, counting "
                                     f"every change of velocity (limit {limit} m/s^2)", float(times[k + span]), name))
        # The motors run from take-off until the landing ends, whatever height the plan says.
        flying = times[1:] <= plan.drones[i].land_at_s + plan.land_s
        power = np.asarray(preset.power.power_w(np.minimum(np.linalg.norm(vel[:, :2], axis=-1), 5.0)))
        energy = float((power * flying).sum() * dt)
        if energy > lab.usable_j:
            need, usable = _pair(energy, lab.usable_j, 0)
            out.append(Violation("battery", f"{name} needs {need} J, {usable} J are usable ({_battery_words(lab)})",
                                 float(times[-1]), name))
    return out + _check_pairs(paths, names, times, lab)


def _check_pairs(paths, names: list[str], times: np.ndarray, lab: Lab) -> list[Violation]:
    """The first separation and the first downwash violation, a block of samples at a time."""
    n = len(paths)
    if n < 2:
        return []
    iu, ju = np.triu_indices(n, 1)
    sep = lab.min_separation_m
    block = max(1, _MAX_PAIR_SAMPLES // len(iu))
    found: dict[str, Violation] = {}
    for a in range(0, len(times), block):
        t = times[a:a + block]
        pos = np.stack([path.at(t) for path in paths], axis=1)  # (block, N, 3)
        airborne = pos[..., 2] > AIRBORNE_M
        gap = pos[:, iu] - pos[:, ju]
        across = np.hypot(gap[..., 0], gap[..., 1])
        distance = np.hypot(across, gap[..., 2])
        either = airborne[:, iu] | airborne[:, ju]
        close = (distance < sep) & either
        # Downwash: less than DOWNWASH_HEIGHT_M above or below another, a drone keeps the separation across.
        under = (across < sep) & (np.abs(gap[..., 2]) < DOWNWASH_HEIGHT_M) & either & ~close
        if "separation" not in found and close.any():
            k, q = np.argwhere(close)[0]
            value, limit = _pair(distance[k, q], sep, 3)
            found["separation"] = Violation("separation", f"{names[iu[q]]} and {names[ju[q]]} are {value} m apart "
                                            f"(minimum {limit} m)", float(t[k]), names[iu[q]])
        if "downwash" not in found and under.any():
            k, q = np.argwhere(under)[0]
            upper, lower = (iu[q], ju[q]) if gap[k, q, 2] > 0 else (ju[q], iu[q])
            value, limit = _pair(across[k, q], sep, 3)
            found["downwash"] = Violation(
                "downwash", f"{names[upper]} is {abs(gap[k, q, 2]):.2f} m above {names[lower]} and {value} m from it "
                f"across (less than {DOWNWASH_HEIGHT_M:g} m above or below another, a drone keeps the {limit} m "
                "separation across)", float(t[k]), names[lower])
        if len(found) == 2:
            break
    return list(found.values())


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
            value, limit = _pair(speed[k], lab.max_speed_mps, 2)
            out.append(Violation("speed", f"{d.agent}'s {what} {k} commands {value} m/s (limit {limit} m/s)",
                                 float(begin[k]), d.agent))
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
            value, limit = _pair(err[k], lab.max_deviation_m, 3)
            out.append(Violation("deviation", f"{d.agent} would fly {value} m from its recorded position "
                                 f"(the lab allows {limit} m): its "
                                 f"{'setpoints do not produce' if plan.mode == 'setpoints' else 'legs do not follow'}"
                                 " the recorded path", float(d.reference[k, 0]), d.agent))
    return out
