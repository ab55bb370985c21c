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
   model's least power. This bounds the work below to a few hundred seconds of flight per drone,
   whatever the trace claims;
4. on the timed trajectories of :meth:`FlightPlan.trajectory` (what the dry run flies; in
   setpoints mode the setpoints integrated, not the recorded positions), drone by drone: the
   geofence (the lab's arena plus its margin, below its ceiling) at every ``sample_hz`` sample and
   every knot, so exactly (between two knots a drone stays on the straight line joining them);
   speed at the samples, and the commanded speeds exactly (each ``go_to`` leg's, 15/8 of its mean
   for smooth legs, and each setpoint's, so fast commands between samples cannot hide); the
   acceleration on the commanded velocity at the command tick: the velocity's total variation
   within every ``accel_window_s`` starting on a tick, over the window, counting every jump
   between commands and, exactly, the rise of a minimum-jerk motion's velocity to 15/8 of its
   mean and its fall back to rest (so back-and-forth commands cannot cancel out, and short smooth
   legs cannot hide between samples); the battery (the power model over each drone's whole
   flight, at the samples); and how far each drone strays from the recorded positions it replays
   (``max_deviation_m``). The samples are ``sample_hz`` apart, or a tick apart if the flight
   loop's tick is finer;
5. between every pair of drones, continuously in time, not at samples: the minimum separation
   while at least one of the two is airborne (above :data:`AIRBORNE_M`); and downwash (for the
   same pairs, outside that sphere, the minimum separation horizontally while one is less than
   :data:`DOWNWASH_HEIGHT_M` above the other: the separation is a vertical cylinder, not only a
   sphere). On every interval between the drones' knots where both fly straight at constant
   speed (or hover), the closest approach is exact, in closed form. Where either follows a
   minimum-jerk motion (take-off, landing, smooth legs) the interval is bisected under a proven
   bound (the distance can fall no faster than the pair's relative speed, itself bounded by its
   value at the middle plus the motions' peak accelerations) until the bound clears the
   separation or the pair is found closer than it: every pass found closer than the separation
   is real, and a pass is accepted only if it keeps the separation to within 1 micrometre. The
   first encounter of each rule is named with its pair and the time and distance of its closest
   approach (the earliest such moment, when the distance stays the same). The intervals are
   checked a block at a time, so memory stays bounded whatever the number of drones the lab
   allows. A plan with a command faster than the lab's speed limit is refused for it without the
   pair checks (the limit is what bounds their work).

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

from ..sim.energy import CRAZYFLIE_2_1, DronePreset
from ..files import load_json, shown
from .plan import FLIGHT_PERIOD_S, FlightPlan, Trajectory, on_ticks, smoothstep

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
_PAIR_VALUES = 1 << 16  # the pairs' closest approaches are computed in blocks of this many (interval, pair) values
# Where a minimum-jerk motion is involved, a closest approach is found to within this (m), and
# moments this close to a closest approach count as reaching it (the earliest one is named).
_SEPARATION_TOLERANCE_M = 1e-6
# Distances within this of the separation are the separation (their last digits are rounding: a
# formation spaced exactly 0.25 m apart computes as 0.24999999999999997 m in places).
_ROUNDING_M = 1e-9
_TIE_M = 1e-6
# A minimum-jerk motion (smoothstep) peaks at 15/8 of its mean speed, and its acceleration at
# 10 / sqrt(3) times its length over its duration squared.
_PEAK_SPEED = 15 / 8
_PEAK_ACCEL = 10 / math.sqrt(3)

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
    "sample_hz": (1.0 / FLIGHT_PERIOD_S, 100.0, True, "Hz"),  # never coarser than the command tick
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
        sample_hz: the rate at which the trajectories are sampled for speed and battery
            ([20, 100] Hz: never coarser than the flight loop's 20 Hz command tick); the geofence,
            the separation and the acceleration are checked exactly, not at the samples.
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
        value, floor = _pair(lab.min_separation_m, SEPARATION_FLOOR_M, 3)
        out.append(Violation("separation", f"the minimum separation {value} m is below the "
                             f"{floor} m floor at which Crazyflies touch propellers; allow it "
                             f"explicitly (mset fly --allow-separation-below-floor) to fly it anyway"))
    if not out:
        out += _check_flight_length(plan, lab, preset)
    if not out:
        paths = [plan.trajectory(i) for i in range(plan.n_drones)]
        speeds = _check_commanded_speeds(plan, lab)
        out += _check_drones(plan, paths, lab, preset, period_s) + speeds + _check_deviation(plan, lab)
        if not speeds:  # within the speed limit, the intervals the pairs are checked on are bounded in number
            out += _check_pairs(paths, [d.agent for d in plan.drones], lab)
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


def _box(b, decimals: int = 2) -> str:
    return f"[{_num(b[0], decimals)}, {_num(b[2], decimals)}] x [{_num(b[1], decimals)}, {_num(b[3], decimals)}] m"


def _boxes(a, b) -> tuple[str, str]:
    """Two boxes as :func:`_box` shows them, with as many decimals as tell them apart."""
    for decimals in range(2, 13):
        shown = _box(a, decimals), _box(b, decimals)
        if shown[0] != shown[1]:
            break
    return shown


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
        trace_box, lab_box = _boxes(arena, room)
        bad(f"the trace's arena {trace_box} does not lie inside the lab's arena {lab_box} (the "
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


def _check_drones(plan: FlightPlan, paths: list[Trajectory], lab: Lab, preset: DronePreset,
                  period_s: float) -> list[Violation]:
    """Geofence, speed, acceleration and battery, drone by drone."""
    out = []
    dt = min(1.0 / lab.sample_hz, period_s)  # never coarser than the command tick
    times = np.arange(0.0, plan.duration_s + dt / 2, dt)
    xmin, ymin, xmax, ymax = lab.geofence
    for d, path in zip(plan.drones, paths):
        name = d.agent
        # Between two knots a drone stays on the straight line joining them, so the samples and the
        # knots together find every exit from the (convex) geofence.
        at = np.union1d(times, path.times)
        pos = path.at(at)
        outside = ((pos[:, 0] < xmin) | (pos[:, 0] > xmax) | (pos[:, 1] < ymin) | (pos[:, 1] > ymax)
                   | (pos[:, 2] > lab.ceiling_m))
        if outside.any():
            k = int(np.argmax(outside))
            x, y, z = pos[k]
            out.append(Violation("geofence", f"{name} at ({x:.2f}, {y:.2f}, {z:.2f}) m leaves the lab's geofence "
                                 f"[{xmin:.2f}, {xmax:.2f}] x [{ymin:.2f}, {ymax:.2f}] x [0, {lab.ceiling_m:.2f}] m",
                                 float(at[k]), name))
        pos = path.at(times)
        vel = np.diff(pos, axis=0) / dt
        speed = np.linalg.norm(vel, axis=-1)
        fast = speed > lab.max_speed_mps + 1e-9
        if fast.any():
            k = int(np.argmax(fast))
            value, limit = _pair(speed[k], lab.max_speed_mps, 2)
            out.append(Violation("speed", f"{name} flies at {value} m/s (limit {limit} m/s)", float(times[k]), name))
        out += _check_acceleration(path, name, plan.duration_s, lab, period_s)
        # The motors run from take-off until the landing ends, whatever height the plan says.
        flying = times[1:] <= d.land_at_s + plan.land_s
        power = np.asarray(preset.power.power_w(np.minimum(np.linalg.norm(vel[:, :2], axis=-1), 5.0)))
        energy = float((power * flying).sum() * dt)
        if energy > lab.usable_j:
            need, usable = _pair(energy, lab.usable_j, 0)
            out.append(Violation("battery", f"{name} needs {need} J, {usable} J are usable ({_battery_words(lab)})",
                                 float(times[-1]), name))
    return out


def _smooth_rate(s: np.ndarray) -> np.ndarray:
    """The derivative of :func:`smoothstep`: a minimum-jerk motion's speed over its mean, at ``s``."""
    return 30 * s * s * (1 - s) ** 2


def _smooth_variation(s: np.ndarray) -> np.ndarray:
    """The total variation of :func:`_smooth_rate` from 0 to ``s``: it rises to 15/8 at s = 1/2 and
    falls back to 0, 15/4 in all."""
    s = np.clip(s, 0.0, 1.0)
    return np.where(s <= 0.5, _smooth_rate(s), 2 * _PEAK_SPEED - _smooth_rate(s))


def _check_acceleration(path: Trajectory, name: str, duration_s: float, lab: Lab, period_s: float) -> list[Violation]:
    """The total variation of the commanded velocity within every window of ``accel_window_s``
    starting on a command tick, over the window: every jump between two commands counts, and so
    does the rise and fall of the velocity inside a minimum-jerk motion."""
    t, p = path.times, path.points
    span = np.maximum(np.diff(t), 1e-12)
    rate = np.diff(p, axis=0) / span[:, None]  # the mean velocity of each motion (m/s)
    smooth = path.smooth[1:]
    # A minimum-jerk motion starts and ends at rest; the drone is at rest before and after its flight.
    ends = np.where(smooth[:, None], 0.0, rate)
    rest = np.zeros((1, 3))
    jump = np.linalg.norm(np.vstack([ends, rest]) - np.vstack([rest, ends]), axis=1)  # (K,) at each knot
    speed = np.linalg.norm(rate, axis=1)
    inside = np.concatenate([[0.0], np.cumsum(np.where(smooth, 2 * _PEAK_SPEED * speed, 0.0))])  # up to each knot
    cells = max(1, int(np.ceil(duration_s / period_s - 1e-6)))
    ticks = period_s * np.arange(cells + 1)
    k = np.clip(np.searchsorted(t, ticks, side="right"), 1, len(t) - 1)  # the motion at each tick
    within = inside[k - 1] + np.where(smooth[k - 1], speed[k - 1] * _smooth_variation((ticks - t[k - 1]) / span[k - 1]),
                                      0.0)
    # Tick cell c spans (c, c + 1] ticks: a jump on a tick ends the cell before it (knots lie on
    # ticks up to rounding, hence the tolerance).
    cell = np.clip(np.ceil(t / period_s - 1e-6).astype(np.int64) - 1, 0, cells - 1)
    change = np.diff(within) + np.bincount(cell, weights=jump, minlength=cells)
    # A window of accel_window_s holds the jumps of at most this many ticks (its length need not be
    # a whole number of ticks: 0.176 s holds up to four); what they add up to is divided by the
    # window's own length.
    window = lab.accel_window_s
    w = max(1, int(math.ceil(window / period_s - 1e-9)))
    total = np.concatenate([[0.0], np.cumsum(change)])
    width = min(w, cells)
    acc = (total[width:] - total[:-width]) / window
    hard = acc > lab.max_accel_mps2 + 1e-9
    if not hard.any():
        return []
    first = int(np.argmax(hard))
    last = first + int(np.argmin(hard[first:])) if not hard[first:].all() else len(hard)
    # The hardest window of the first stretch over the limit (the first of equals, to rounding).
    worst = first + int(np.argmax(acc[first:last] >= acc[first:last].max() - 1e-9))
    value, limit = _pair(acc[worst], lab.max_accel_mps2, 2)
    return [Violation("acceleration", f"{name} accelerates at {value} m/s^2 over {window:g} s, counting every "
                      f"change of velocity (limit {limit} m/s^2)", float(ticks[worst + width]), name)]


class _Fleet:
    """Every drone's :class:`Trajectory` at once: positions and motions for many (drone, time)
    pairs in a few array operations."""

    def __init__(self, paths: list[Trajectory]) -> None:
        self.n = len(paths)
        sizes = np.array([len(p.times) for p in paths])
        self.first = np.concatenate([[0], np.cumsum(sizes)[:-1]])  # each drone's first knot (flat index)
        self.last = self.first + sizes - 1
        self.times = np.concatenate([p.times for p in paths])
        self.points = np.concatenate([p.points for p in paths])
        self.smooth = np.concatenate([p.smooth for p in paths])
        # One sorted key for all knots: drone d's times shifted by d * offset.
        self.offset = float(self.times.max()) + 1.0
        self.key = self.times + np.repeat(np.arange(self.n), sizes) * self.offset

    def motion(self, drones: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For ``drones[m]`` at ``t[m]``: the knot it moves into (flat index; the motion runs from
        the knot before), the fraction of that motion done, and whether it is moving at all (not
        before its first knot or after its last)."""
        k = np.searchsorted(self.key, t + drones * self.offset, side="right")
        moving = (k > self.first[drones]) & (k <= self.last[drones])
        k = np.clip(k, self.first[drones] + 1, self.last[drones])
        s = np.clip((t - self.times[k - 1]) / self._span(k), 0.0, 1.0)
        return k, s, moving

    def _span(self, k: np.ndarray) -> np.ndarray:
        return np.maximum(self.times[k] - self.times[k - 1], 1e-12)

    def at(self, drones: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Positions ``(len(t), 3)`` of ``drones[m]`` at ``t[m]``."""
        k, s, _ = self.motion(drones, t)
        s = np.where(self.smooth[k], smoothstep(s), s)
        return self.points[k - 1] + (self.points[k] - self.points[k - 1]) * s[:, None]

    def all_at(self, t: np.ndarray) -> np.ndarray:
        """Positions ``(len(t), N, 3)`` of every drone."""
        drones = np.repeat(np.arange(self.n), len(t))
        return self.at(drones, np.tile(t, self.n)).reshape(self.n, len(t), 3).transpose(1, 0, 2)

    def curved(self, t: np.ndarray) -> np.ndarray:
        """``(len(t), N)``: whether each drone follows a minimum-jerk motion at each of ``t``."""
        k, _, moving = self.motion(np.repeat(np.arange(self.n), len(t)), np.tile(t, self.n))
        return (self.smooth[k] & moving).reshape(self.n, len(t)).T

    def velocity_bound(self, i: np.ndarray, j: np.ndarray, ta: np.ndarray, tb: np.ndarray) -> np.ndarray:
        """A bound (m/s) on the speed of ``i`` relative to ``j`` over ``[ta, tb]``, an interval in which
        each moves in one motion: the relative velocity at the middle, plus the most each
        velocity can change in half the interval."""
        mid = (ta + tb) / 2
        vel, change = [], 0.0
        for d in (i, j):
            k, s, moving = self.motion(d, mid)
            span = self._span(k)
            rate = (self.points[k] - self.points[k - 1]) / span[:, None]
            smooth = self.smooth[k] & moving
            vel.append(rate * (np.where(smooth, _smooth_rate(s), 1.0) * moving)[:, None])
            change = change + np.where(smooth, _PEAK_ACCEL / span, 0.0) * np.linalg.norm(rate, axis=1)
        return np.linalg.norm(vel[0] - vel[1], axis=1) + change * (tb - ta) / 2

    def grid(self, spacing_m: float) -> np.ndarray:
        """Every drone's knots, and between them, where some drone follows a minimum-jerk motion,
        times close enough that no drone moves more than ``spacing_m / 2`` from one to the next."""
        knots = np.unique(self.times)
        mid = (knots[:-1] + knots[1:]) / 2
        fastest = np.zeros(len(mid))
        curved = np.zeros(len(mid), bool)
        for d in range(self.n):  # a drone at a time: memory grows with the knots, not knots x drones
            k, _, moving = self.motion(np.full(len(mid), d), mid)
            smooth = self.smooth[k] & moving
            speed = np.linalg.norm(self.points[k] - self.points[k - 1], axis=1) / self._span(k) * moving
            fastest = np.maximum(fastest, np.where(smooth, _PEAK_SPEED, 1.0) * speed)
            curved |= smooth
        parts = np.where(curved, np.ceil(2 * fastest * np.diff(knots) / spacing_m), 1).astype(np.int64)
        parts = np.maximum(parts, 1)
        start = np.repeat(knots[:-1], parts)
        step = np.repeat(np.diff(knots) / parts, parts)
        index = np.arange(len(start)) - np.repeat(np.cumsum(parts) - parts, parts)
        return np.concatenate([start + index * step, knots[-1:]])


_RULES = ("separation", "downwash")


def _closest(fleet: _Fleet, t: np.ndarray, iu: np.ndarray, ju: np.ndarray, sep: float, locate: bool,
             rules: tuple[str, ...] = _RULES) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """For each interval ``[t[b], t[b + 1]]`` (inside one motion of every drone) and pair ``q``:
    per rule, the least distance (separation) or distance across (downwash) over the moments the
    rule applies to, ``(B, P)``, and the earliest moment within :data:`_TIE_M` of it (nan unless
    ``locate``); inf where the rule never applies or the pair stays clear of ``sep``.

    Exact, in closed form, where both drones fly straight at constant speed (or hover) and neither
    takes off or lands. Elsewhere by :func:`_refine`: to within :data:`_SEPARATION_TOLERANCE_M`
    when ``locate``, else only as far as to tell whether it is below ``sep``."""
    pos = fleet.all_at(t)  # (B + 1, N, 3)
    air = pos[..., 2] > AIRBORNE_M
    # A straight motion's height is monotone: airborne all along, or never, if so at both ends.
    straight = ~fleet.curved((t[:-1] + t[1:]) / 2) & (air[:-1] == air[1:])
    exact = straight[:, iu] & straight[:, ju]
    gap = pos[:, iu] - pos[:, ju]  # (B + 1, P, 3)
    either = (air[:, iu] | air[:, ju])[:-1]
    across = np.hypot(gap[..., 0], gap[..., 1])
    length = np.hypot(across, gap[..., 2])
    move = np.diff(gap, axis=0)  # on a straight interval the gap is gap[b] + move[b] * u, u in [0, 1]
    reach_across = np.hypot(move[..., 0], move[..., 1])
    reach = np.hypot(reach_across, move[..., 2])
    # Only the pairs that the bound (ends' mean less half the move) does not clear are solved.
    near = {"separation": exact & either & ((length[:-1] + length[1:] - reach) / 2 < sep),
            # Downwash needs a height difference (at the same height the sphere is the cylinder), and
            # somewhere outside the separation sphere.
            "downwash": exact & either & ((across[:-1] + across[1:] - reach_across) / 2 < sep)
            & ((gap[:-1, :, 2] != 0) | (gap[1:, :, 2] != 0)) & ((length[:-1] + length[1:] + reach) / 2 >= sep)}
    h = np.diff(t)
    out = {}
    for rule in rules:
        value, when = np.full(exact.shape, np.inf), np.full(exact.shape, np.nan)
        b, q = np.nonzero(near[rule])
        if len(b):
            found, u = _on_line(gap[b, q], move[b, q], rule, sep, locate)
            value[b, q], when[b, q] = found, t[b] + h[b] * u
        b, q = np.nonzero(~exact)
        if len(b):
            value[b, q], when[b, q] = _refine(fleet, iu[q], ju[q], t[b], t[b + 1], rule, sep, locate)
        out[rule] = (value, when)
    return out


def _on_line(a: np.ndarray, w: np.ndarray, rule: str, sep: float, locate: bool) -> tuple[np.ndarray, np.ndarray]:
    """The rule's least distance along straight gaps ``a + w u``, u in [0, 1] (``a``, ``w`` of shape
    ``(M, 3)``), and the earliest ``u`` within :data:`_TIE_M` of it (nan unless ``locate``)."""
    if rule == "separation":
        pieces = [(np.zeros(len(a)), np.ones(len(a)))]
        dims = slice(0, 3)
    else:
        # Downwash applies while |dz| < DOWNWASH_HEIGHT_M (an interval of u: dz is linear in u), outside
        # the separation sphere (|a + w u| < sep between two roots of a quadratic in u).
        dz0, rise = a[:, 2], w[:, 2]
        flat = rise == 0
        with np.errstate(divide="ignore", invalid="ignore"):
            ua, ub = (-DOWNWASH_HEIGHT_M - dz0) / rise, (DOWNWASH_HEIGHT_M - dz0) / rise
        inside = np.abs(dz0) < DOWNWASH_HEIGHT_M
        low = np.where(flat, np.where(inside, 0.0, 2.0), np.clip(np.minimum(ua, ub), 0.0, 1.0))
        high = np.where(flat, np.where(inside, 1.0, -1.0), np.clip(np.maximum(ua, ub), 0.0, 1.0))
        r1, r2 = _sphere(a, w, sep)
        pieces = [(low, np.minimum(high, r1)), (np.maximum(low, r2), high)]
        dims = slice(0, 2)
    value, first = np.full(len(a), np.inf), np.full(len(a), np.nan)
    for u0, u1 in pieces:
        v, u = _closest_on_line(a[:, dims], w[:, dims], u0, u1)
        if rule == "downwash":  # outside the sphere the distance across is at least sqrt(sep^2 - dz^2)
            g = a + w * u[:, None]
            v = np.sqrt(np.maximum(np.maximum(np.einsum("mk,mk->m", g, g), sep * sep) - g[:, 2] ** 2, 0.0))
        v = np.where(u0 <= u1, v, np.inf)
        if locate:  # a later piece is named only if it comes closer
            e = _earliest_within(a[:, dims], w[:, dims], u0, u, np.where(np.isfinite(v), v, 0.0))
            first = np.where(v < value - _TIE_M, e, first)
        value = np.minimum(value, v)
    return value, first


def _sphere(a: np.ndarray, w: np.ndarray, sep: float) -> tuple[np.ndarray, np.ndarray]:
    """The ``u`` interval ``(r1, r2)`` over which ``|a + w u| < sep`` (``(2, 2)``, beyond [0, 1], if never)."""
    ww = np.einsum("mk,mk->m", w, w)
    b = np.einsum("mk,mk->m", a, w)
    c = np.einsum("mk,mk->m", a, a) - sep * sep
    disc = b * b - ww * c
    cross = (ww > 0) & (disc > 0)
    always = (ww == 0) & (c < 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.sqrt(np.where(cross, disc, 0.0))
        r1 = np.where(cross, (-b - root) / ww, np.where(always, -1.0, 2.0))
        r2 = np.where(cross, (-b + root) / ww, 2.0)
    return r1, r2


def _closest_on_line(a: np.ndarray, w: np.ndarray, u0: np.ndarray, u1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The least ``|a + w u|`` for ``u`` in ``[u0, u1]``, and the ``u`` where it is reached."""
    ww = np.einsum("mk,mk->m", w, w)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(ww > 0, -np.einsum("mk,mk->m", a, w) / ww, 0.0)
    u = np.clip(u, u0, u1)
    return np.linalg.norm(a + w * u[:, None], axis=1), u


def _earliest_within(a: np.ndarray, w: np.ndarray, u0: np.ndarray, u: np.ndarray, value: np.ndarray) -> np.ndarray:
    """The least ``v`` in ``[u0, u]`` with ``|a + w v| <= value + _TIE_M``: the first moment a
    closest approach is reached, so that a pair keeping a constant distance is named where it starts."""
    a0 = a + w * u0[:, None]
    ww = np.einsum("mk,mk->m", w, w)
    bw = 2 * np.einsum("mk,mk->m", a0, w)
    c = np.einsum("mk,mk->m", a0, a0) - (value + _TIE_M) ** 2
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        v = 2 * c / (-bw + np.sqrt(np.maximum(bw * bw - 4 * ww * c, 0.0)))  # the smaller root, computed stably
    return np.where(c <= 0, u0, np.clip(u0 + np.nan_to_num(v, nan=0.0, posinf=0.0), u0, u))


def _rule_at(fleet: _Fleet, i: np.ndarray, j: np.ndarray, t: np.ndarray, rule: str, sep: float):
    """At the moments ``t[m]``, for drones ``i[m]`` and ``j[m]``: the rule's value (their distance,
    or their distance across for downwash), whether the rule applies then (either is airborne; for
    downwash also less than :data:`DOWNWASH_HEIGHT_M` apart in height and outside the separation
    sphere), their distance across, their height difference and whether either is airborne."""
    pi, pj = fleet.at(i, t), fleet.at(j, t)
    gap = pi - pj
    across = np.hypot(gap[:, 0], gap[:, 1])
    distance = np.hypot(across, gap[:, 2])
    air = (pi[:, 2] > AIRBORNE_M) | (pj[:, 2] > AIRBORNE_M)
    if rule == "separation":
        return distance, air, across, gap[:, 2], air
    applies = air & (np.abs(gap[:, 2]) < DOWNWASH_HEIGHT_M) & (distance >= sep)
    return across, applies, across, gap[:, 2], air


def _refine(fleet: _Fleet, i: np.ndarray, j: np.ndarray, ta: np.ndarray, tb: np.ndarray, rule: str, sep: float,
            locate: bool) -> tuple[np.ndarray, np.ndarray]:
    """The least distance (or distance across) of pairs ``(i[m], j[m])`` over ``[ta[m], tb[m]]`` at
    the moments ``rule`` applies, by bisection with a proven bound: over an interval of length h
    in which the pair's relative speed is at most V, a distance never falls below the mean of its
    two ends less V h / 2 (nor rises above their mean plus V h / 2). Intervals whose bound clears
    the target (``sep``; when ``locate``, the least value found so far) are dropped, the others
    halved, down to V h <= :data:`_SEPARATION_TOLERANCE_M`.

    Every value returned is the distance at a real moment. When ``locate``, the least over all the
    intervals is found to within :data:`_SEPARATION_TOLERANCE_M`, with the earliest moment within
    :data:`_TIE_M` of each interval's value; otherwise each interval's search stops at the first
    moment below ``sep``, and a value at or above ``sep`` means the rule holds there to within
    that tolerance. inf where the rule never applies."""
    n = len(ta)
    best = np.full(n, np.inf)
    seen: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (seed, t, value) of every moment the rule applies

    def sample(seed, t):
        """The distance across, the height difference and whether either drone is airborne at ``t``."""
        value, applies, across, dz, air = _rule_at(fleet, i[seed], j[seed], t, rule, sep)
        np.minimum.at(best, seed[applies], value[applies])
        if locate:
            seen.append((seed[applies], t[applies], value[applies]))
        return across, dz, air

    seed = np.arange(n)
    (xa, za, aa), (xb, zb, ab) = sample(seed, ta), sample(seed, tb)
    while len(seed):
        reach = fleet.velocity_bound(i[seed], j[seed], ta, tb) * (tb - ta)
        da, db = np.hypot(xa, za), np.hypot(xb, zb)
        low = (da + db - reach) / 2 if rule == "separation" else (xa + xb - reach) / 2
        target = min(sep, float(best.min())) - _SEPARATION_TOLERANCE_M if locate else sep
        # A drone's height is monotone within one motion: airborne somewhere only if at an end.
        more = (low < target) & (aa | ab) & (reach > _SEPARATION_TOLERANCE_M)
        if rule == "downwash":  # within the downwash height, and outside the separation sphere, somewhere
            more &= ((np.abs(za) + np.abs(zb) - reach) / 2 < DOWNWASH_HEIGHT_M) & ((da + db + reach) / 2 >= sep)
        if not locate:
            more &= best[seed] >= sep  # found already
        seed, ta, tb, xa, xb, za, zb, aa, ab = (x[more] for x in (seed, ta, tb, xa, xb, za, zb, aa, ab))
        tm = (ta + tb) / 2
        xm, zm, am = sample(seed, tm)
        seed = np.concatenate([seed, seed])
        ta, tb = np.concatenate([ta, tm]), np.concatenate([tm, tb])
        xa, xb = np.concatenate([xa, xm]), np.concatenate([xm, xb])
        za, zb = np.concatenate([za, zm]), np.concatenate([zm, zb])
        aa, ab = np.concatenate([aa, am]), np.concatenate([am, ab])
    when = np.full(n, np.nan)
    if locate and seen:
        s, t, v = (np.concatenate(x) for x in zip(*seen))
        near = v <= best[s] + _TIE_M
        when = np.full(n, np.inf)
        np.minimum.at(when, s[near], t[near])
        when[~np.isfinite(best)] = np.nan
    return best, when


def _check_pairs(paths: list[Trajectory], names: list[str], lab: Lab) -> list[Violation]:
    """The first separation and the first downwash violation, each at the closest approach of its
    encounter; the intervals of every pair a block at a time, so memory stays bounded."""
    n = len(paths)
    if n < 2:
        return []
    sep = lab.min_separation_m - _ROUNDING_M
    fleet = _Fleet(paths)
    # A pair further apart than 1.25 separations is cleared on these intervals without refining.
    grid = fleet.grid(max(sep / 2, 0.05))
    iu, ju = np.triu_indices(n, 1)
    block = max(1, _PAIR_VALUES // len(iu))
    first: dict[str, tuple[int, int]] = {}
    for a in range(0, len(grid) - 1, block):
        for rule, (value, _) in _closest(fleet, grid[a:a + block + 1], iu, ju, sep, False).items():
            hit = value < sep
            if rule not in first and hit.any():
                b, q = np.argwhere(hit)[0]
                first[rule] = (a + int(b), int(q))
        if len(first) == len(_RULES):
            break
    return [_encounter(fleet, grid, b, int(iu[q]), int(ju[q]), rule, names, sep, lab.min_separation_m)
            for rule, (b, q) in first.items()]


def _encounter(fleet: _Fleet, grid: np.ndarray, b: int, i: int, j: int, rule: str, names: list[str],
               sep: float, limit_m: float) -> Violation:
    """The closest approach of drones ``i`` and ``j`` while they break ``rule`` (closer than
    ``sep``) in the encounter that starts in interval ``b`` of ``grid``: the intervals from ``b`` on
    for as long as each breaks it and the pair is still too close where the next begins (a pair
    that parts and meets again in the next interval is a second encounter). ``limit_m`` is the
    separation the message names."""
    pair = np.array([i]), np.array([j])
    end = b
    while end < len(grid) - 1:
        chunk = grid[end:end + _PAIR_VALUES + 1]
        value = _closest(fleet, chunk, *pair, sep, False, (rule,))[rule][0][:, 0]
        starts, applies = _rule_at(fleet, np.full(len(chunk) - 1, i), np.full(len(chunk) - 1, j), chunk[:-1], rule,
                                   sep)[:2]
        joined = applies & (starts < sep)
        joined[0] |= end == b  # the encounter may begin inside its first interval
        hit = (value < sep) & joined
        stop = len(hit) if hit.all() else int(np.argmin(hit))
        end += stop
        if stop < len(hit):
            break
    end = max(end, b + 1)
    value, when = (x[:, 0] for x in _closest(fleet, grid[b:end + 1], *pair, sep, True, (rule,))[rule])
    closest = float(value.min())
    k = int(np.argmax(value <= closest + _TIE_M))  # the first interval that comes that close
    t = float(when[k])
    shown, limit = _pair(closest, limit_m, 3)
    if rule == "separation":
        return Violation("separation", f"{names[i]} and {names[j]} are {shown} m apart at their closest (minimum "
                         f"{limit} m)", t, names[i])
    zi, zj = fleet.at(np.array([i, j]), np.array([t, t]))[:, 2]
    upper, lower = (i, j) if zi > zj else (j, i)
    height = abs(float(zi - zj))  # not 0: outside the separation sphere yet closer than it across
    above = _num(height, min(6, max(2, -math.floor(math.log10(max(height, 1e-6))))))
    return Violation("downwash", f"{names[upper]} is {above} m above {names[lower]} and {shown} m from it "
                     f"across at their closest (less than {DOWNWASH_HEIGHT_M:g} m above or below another, a drone "
                     f"keeps the {limit} m separation across)", t, names[lower])


def _check_commanded_speeds(plan: FlightPlan, lab: Lab) -> list[Violation]:
    """The speed of every command, exactly: a fast setpoint or short leg between samples still
    counts, and so do the take-off and the landing (minimum-jerk climbs and descents of the flight
    altitude, whose speed peaks at 15/8 of their mean)."""
    out = []
    landing_s = min(d.land_at_s for d in plan.drones)
    for what, duration, begin, option in (("take-off", plan.takeoff_s, 0.0, "--takeoff-s"),
                                          ("landing", plan.land_s, landing_s, "--land-s")):
        speed = _PEAK_SPEED * plan.altitude_m / duration
        if speed > lab.max_speed_mps + 1e-9:
            value, limit = _pair(speed, lab.max_speed_mps, 2)
            out.append(Violation("speed", f"the {what} of {_num(plan.altitude_m, 2)} m in {duration:g} s moves at "
                                 f"{value} m/s at its fastest, 15/8 of its mean (limit {limit} m/s); give it more "
                                 f"time ({option})", begin + duration / 2))
    for d in plan.drones:
        if plan.mode == "waypoints":
            ends = np.array([(leg.x, leg.y, leg.z) for leg in d.legs]).reshape(-1, 3)
            starts = np.vstack([(*d.start, plan.altitude_m), ends[:-1]])
            durations = np.array([leg.duration_s for leg in d.legs])
            peak = 1.0 if plan.linear else _PEAK_SPEED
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
