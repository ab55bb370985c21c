"""Flying a plan: the command schedule, the logs and the safety behaviour.

:func:`fly` first validates the plan in the lab (:func:`~mset_env.hardware.validate.check_plan`;
a refused plan raises :class:`~mset_env.hardware.validate.PlanRejected` before any log is opened
or any command is sent), opens the logs (a folder that cannot be written, that holds an earlier
flight's logs, or whose log names are links or special files even with ``overwrite_log``, raises
:class:`FlightRefused` before anything moves), connects, and checks every
drone's position estimate against its planned start before arming any (the pre-arm check: on its
pad, within the lab's ``max_deviation_m``; else :class:`FlightRefused` and nothing is armed). Then
it arms every drone, takes off, sends each drone's ``go_to`` legs (or velocity setpoints) at their
times, lands each drone at its landing time, and stops when all have landed.

The loop ticks every ``Safety.period_s`` (:data:`~mset_env.hardware.plan.FLIGHT_PERIOD_S`): it
first takes the drones' telemetry up to now, acts on it, then sends the commands due; plans put
every command on a tick (the validator refuses any that are not), so each one is sent on time and
acts from then on, as the validator assumed. Two CSV logs are written line by line (each line
flushed, so a crash loses nothing already logged):

- ``telemetry.csv``: ``t_s,drone,uri,vbat_v,x_m,y_m,z_m`` from the drones' logs (10 Hz default);
- ``events.csv``: ``t_s,drone,uri,event,detail``: every command sent and every safety action.

Times are the clock's; the flight's t = 0 (take-off) is the ``start`` event's time.

Safety (:class:`Safety`):

- any exception, or Ctrl-C (``KeyboardInterrupt``), lands every drone still flying and the flight
  waits for the landings while logging; a second Ctrl-C during that wait sends an emergency stop to
  every drone; the exception is raised again once the drones are down;
- a drone whose ``vbat`` stays below ``low_battery_v`` for ``low_battery_s`` lands at once (the
  rest fly on);
- a lost link is logged; with ``on_link_lost="land"`` every other drone lands, with ``"continue"``
  the rest continue (the lost drone gets no more commands);
- a drone whose position estimate leaves the lab's geofence, or strays from its recorded path by
  more than the lab's ``max_deviation_m`` while it follows its plan, lands every drone; the flight
  ends with that failure named (:attr:`FlightResult.failures`). A dry run that does not fly its
  plan as validated fails the same way.
"""

from __future__ import annotations

import csv
import math
import os
import threading
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from ..files import open_output, read_text, shown
from .backends import Backend
from .battery import MAX_LOG_BYTES
from .plan import FLIGHT_PERIOD_S, FlightPlan
from .validate import AIRBORNE_M, TESTBED_LAB, Lab, check_plan

__all__ = ["SAFETY_RANGES", "Safety", "FlightRefused", "FlightLog", "FlightResult", "fly", "schedule",
           "TelemetryError", "load_telemetry", "tracking_error"]

# The physical range of every numeric safety setting: (low, high, unit).
SAFETY_RANGES: dict[str, tuple[float, float, str]] = {
    "low_battery_v": (2.8, 4.2, "V"),  # a 1S LiPo: empty under load to full at rest
    "low_battery_s": (0.1, 10.0, "s"),
    "period_s": (0.01, 0.1, "s"),
    "pre_arm_timeout_s": (0.1, 60.0, "s"),
}


@dataclass(frozen=True)
class Safety:
    """Run-time safety settings, each in its range of :data:`SAFETY_RANGES`: land a drone whose
    ``vbat`` stays below ``low_battery_v`` for ``low_battery_s``; what a lost link does
    (``on_link_lost``); the flight loop's tick (``period_s``); how long the pre-arm check waits for
    every drone's first position estimate (``pre_arm_timeout_s``)."""

    low_battery_v: float = 3.0
    low_battery_s: float = 1.0
    on_link_lost: str = "land"  # or "continue"
    period_s: float = FLIGHT_PERIOD_S
    pre_arm_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        if self.on_link_lost not in ("land", "continue"):
            raise ValueError(f"on_link_lost must be 'land' or 'continue', got {self.on_link_lost!r}")
        for f in fields(self):
            if f.name not in SAFETY_RANGES:
                continue
            low, high, unit = SAFETY_RANGES[f.name]
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
                raise ValueError(f"{f.name} must be a number in [{low:g}, {high:g}] {unit}, got {value!r}")


class FlightRefused(ValueError):
    """A flight stopped before anything moved: the log folder cannot be used, or a drone failed the
    pre-arm check. Nothing was armed."""


class FlightLog:
    """The two CSV logs of a flight, written and flushed line by line (thread-safe). A folder that
    already holds files is refused unless ``overwrite``; a log name that is a symbolic link, a
    special file or a file of several names (a hard link) is refused even then, before either log
    is emptied (:func:`~mset_env.files.open_output`): a log is never written through a link."""

    def __init__(self, folder: str | os.PathLike, uris: list[str], overwrite: bool = False) -> None:
        self.folder = Path(folder)
        self.uris = uris
        self._lock = threading.Lock()
        handles = []
        try:
            if self.folder.exists() and not self.folder.is_dir():
                kind = "a file" if self.folder.is_file() else "a pipe, a device or a socket"
                raise FlightRefused(f"the log folder {self.folder} is {kind}, not a folder; nothing flew")
            if self.folder.is_dir() and not overwrite and any(self.folder.iterdir()):
                raise FlightRefused(f"the log folder {self.folder} is not empty (an earlier flight's logs?); "
                                    "choose another folder or overwrite it (mset fly --overwrite-log)")
            self.folder.mkdir(parents=True, exist_ok=True)
            # Opened to append, and emptied once both are known to be plain files: a refused name
            # leaves the earlier flight's other log as it was.
            for name in ("telemetry.csv", "events.csv"):
                handles.append(open_output(self.folder / name, "a", newline="", encoding="utf-8"))
            for handle in handles:
                handle.truncate(0)
        except OSError as exc:
            for handle in handles:
                handle.close()
            where = f": {exc.filename}" if exc.filename and Path(exc.filename) != self.folder else ""
            raise FlightRefused(f"cannot write the log folder {self.folder} ({exc.strerror or exc}{where}); nothing "
                                "flew") from None
        self._tel, self._ev = handles
        self._tel_w, self._ev_w = csv.writer(self._tel), csv.writer(self._ev)
        self._write(self._tel, self._tel_w, ["t_s", "drone", "uri", "vbat_v", "x_m", "y_m", "z_m"])
        self._write(self._ev, self._ev_w, ["t_s", "drone", "uri", "event", "detail"])

    def _write(self, handle, writer, row) -> None:
        with self._lock:
            if not handle.closed:
                writer.writerow(row)
                handle.flush()

    def telemetry(self, drone: int, t: float, vbat: float, x: float, y: float, z: float) -> None:
        self._write(self._tel, self._tel_w, [f"{t:.3f}", drone, self.uris[drone], f"{vbat:.4f}", f"{x:.4f}",
                                             f"{y:.4f}", f"{z:.4f}"])

    def event(self, t: float, drone: int | None, event: str, detail: str = "") -> None:
        uri = "" if drone is None else self.uris[drone]
        self._write(self._ev, self._ev_w, [f"{t:.3f}", "" if drone is None else drone, uri, event, detail])

    def close(self) -> None:
        with self._lock:
            self._tel.close()
            self._ev.close()


@dataclass
class FlightResult:
    """How a flight ended: ``completed`` if every drone flew its plan to the end; ``duration_s``
    from take-off (clock time ``start_s``) to the last landing; the drones landed early for low
    battery, the drones whose link was lost, and every failure of the run-time checks (a drone out
    of the geofence or off its path), in the order they happened."""

    completed: bool
    duration_s: float
    landed_early: list[int]
    lost: list[int]
    log_folder: Path
    failures: list[str] = field(default_factory=list)
    start_s: float = 0.0


def schedule(plan: FlightPlan) -> list[tuple[float, int, str, tuple]]:
    """Every command of the plan as ``(t_s, drone, command, args)`` in time order."""
    out = []
    for i, d in enumerate(plan.drones):
        out.append((0.0, i, "arm", ()))
        out.append((0.0, i, "takeoff", (plan.altitude_m, plan.takeoff_s)))
        t = plan.takeoff_s
        if plan.mode == "waypoints":
            for leg in d.legs:
                out.append((t, i, "go_to", (leg.x, leg.y, leg.z, leg.duration_s, plan.linear)))
                t += leg.duration_s
        else:
            for k, (vx, vy) in enumerate(d.setpoints if d.setpoints is not None else []):
                out.append((plan.takeoff_s + k * plan.dt_s, i, "velocity", (float(vx), float(vy))))
        out.append((d.land_at_s, i, "land", (plan.land_s,)))
    order = {"arm": 0, "takeoff": 1, "go_to": 2, "velocity": 2, "land": 3}
    return sorted(out, key=lambda c: (c[0], order[c[2]], c[1]))


def _strayed(plan: FlightPlan, lab: Lab, i: int, t: float, position, following: bool) -> str | None:
    """What is wrong with drone ``i`` at flight time ``t`` and ``position``, if anything: out of the
    geofence, or (while ``following`` its plan) too far from its recorded path."""
    d = plan.drones[i]
    x, y, z = position
    xmin, ymin, xmax, ymax = lab.geofence
    if not (xmin <= x <= xmax and ymin <= y <= ymax and z <= lab.ceiling_m):
        return (f"{d.agent} at ({x:.2f}, {y:.2f}, {z:.2f}) m left the lab's geofence [{xmin:.2f}, {xmax:.2f}] x "
                f"[{ymin:.2f}, {ymax:.2f}] x [0, {lab.ceiling_m:.2f}] m at t = {t:.2f} s")
    ref = d.reference
    if following and ref is not None and len(ref) and ref[0, 0] <= t <= ref[-1, 0]:
        err = math.hypot(x - np.interp(t, ref[:, 0], ref[:, 1]), y - np.interp(t, ref[:, 0], ref[:, 2]))
        if err > lab.max_deviation_m:
            return (f"{d.agent} is {err:.3f} m from its recorded path at t = {t:.2f} s (the lab allows "
                    f"{lab.max_deviation_m:.3f} m)")
    return None


def fly(plan: FlightPlan, backend: Backend, log_folder: str | os.PathLike, safety: Safety = Safety(),
        clock=None, lab: Lab = TESTBED_LAB, allow_separation_below_floor: bool = False,
        overwrite_log: bool = False) -> FlightResult:
    """Fly ``plan`` on ``backend`` once it passes the checks of ``lab`` (see the module docstring)."""
    clock = clock or backend.clock
    n = plan.n_drones
    if backend.n_drones != n:
        raise ValueError(f"the backend has {backend.n_drones} drones, the plan {n}")
    check_plan(plan, backend.uris, lab, allow_separation_below_floor=allow_separation_below_floor,
               period_s=safety.period_s)
    log = FlightLog(log_folder, backend.uris, overwrite=overwrite_log)
    flying = [False] * n  # took off and not yet told to land
    landing_until = [0.0] * n
    lost: list[int] = []
    early: list[int] = []
    failures: list[str] = []
    low_since: dict[int, float] = {}
    pending_lost: list[tuple[int, str]] = []
    pending_failures: list[tuple[int, str]] = []  # filled from the telemetry threads, acted on in the loop
    latest: list[tuple[float, float, float] | None] = [None] * n  # the latest position estimates
    done_for: set[int] = set()  # drones that get no more scheduled commands
    t0: float | None = None  # the clock's time at take-off, once the pre-arm check has passed
    failed: set[int] = set()

    def on_telemetry(i, t, vbat, x, y, z):
        log.telemetry(i, t, vbat, x, y, z)
        latest[i] = (x, y, z)
        if vbat < safety.low_battery_v and flying[i]:
            low_since.setdefault(i, t)
        else:
            low_since.pop(i, None)
        if t0 is not None and i not in failed:
            problem = _strayed(plan, lab, i, t - t0, (x, y, z), flying[i] and i not in done_for)
            if problem:
                failed.add(i)
                pending_failures.append((i, problem))

    def on_link_lost(i, message):
        pending_lost.append((i, message))

    def send(i, name, args):
        log.event(clock.now(), i, name, " ".join(f"{a:.4f}" if isinstance(a, float) else str(a) for a in args))
        getattr(backend, name)(i, *args)
        if name == "takeoff":
            flying[i] = True
        elif name == "land":
            flying[i] = False
            landing_until[i] = clock.now() + plan.land_s

    def land_all(reason: str) -> None:
        for i in range(n):
            if flying[i] and i not in lost:
                log.event(clock.now(), i, "safety", reason)
                try:
                    send(i, "land", (plan.land_s,))
                except Exception as exc:  # noqa: BLE001 - keep landing the others
                    log.event(clock.now(), i, "error", f"land failed: {exc}")

    def take_failures() -> None:
        while pending_failures:
            i, message = pending_failures.pop(0)
            failures.append(message)
            log.event(clock.now(), i, "failure", message)

    def wait_landed() -> None:
        end = max(landing_until, default=0.0)
        while clock.now() < end:
            backend.poll(clock.now())
            clock.sleep(safety.period_s)
        backend.poll(clock.now())
        take_failures()

    def land_and_wait(reason: str) -> None:
        """Land every flying drone and wait for it; a (further) Ctrl-C meanwhile stops the motors."""
        land_all(reason)
        try:
            wait_landed()
        except KeyboardInterrupt:
            log.event(clock.now(), None, "interrupt", "second Ctrl-C: emergency stop")
            for i in range(n):
                try:
                    log.event(clock.now(), i, "emergency_stop", "")
                    backend.emergency_stop(i)
                except Exception as exc:  # noqa: BLE001 - stop the others anyway
                    log.event(clock.now(), i, "error", f"emergency stop failed: {exc}")

    def pre_arm() -> None:
        """Wait for every drone's position estimate; refuse unless each is on its pad at its start."""
        since = clock.now()
        backend.poll(since)
        while None in latest and clock.now() - since < safety.pre_arm_timeout_s:
            clock.sleep(safety.period_s)
            backend.poll(clock.now())
        problems = []
        for i, d in enumerate(plan.drones):
            name = f"{d.agent} ({backend.uris[i]})"
            if latest[i] is None:
                problems.append(f"no position estimate from {name} within {safety.pre_arm_timeout_s:g} s")
                continue
            x, y, z = latest[i]
            off = math.hypot(x - d.start[0], y - d.start[1])
            if not (off <= lab.max_deviation_m and z <= AIRBORNE_M):
                problems.append(f"{name} is at ({x:.2f}, {y:.2f}, {z:.2f}) m, {off:.3f} m from its pad at "
                                f"({d.start[0]:.2f}, {d.start[1]:.2f}) m (the lab allows {lab.max_deviation_m:.3f} m "
                                f"and a height of at most {AIRBORNE_M:g} m)")
        if problems:
            raise FlightRefused(f"pre-arm check: {'; '.join(problems)}; nothing was armed")

    commands = schedule(plan)
    k = 0
    try:
        backend.open(on_telemetry, on_link_lost)
        pre_arm()
        t0 = clock.now()
        log.event(t0, None, "start", f"{plan.mode}, {n} drones, {plan.duration_s:.1f} s planned")
        tick = 0
        while True:
            now = clock.now()
            backend.poll(now)  # the drones' state up to now, before anything is sent
            while pending_lost:
                i, message = pending_lost.pop(0)
                if i in lost:
                    continue
                lost.append(i)
                done_for.add(i)
                flying[i] = False
                log.event(clock.now(), i, "link_lost", message)
                if safety.on_link_lost == "land":
                    land_all(f"link to drone {i} lost")
                    done_for.update(range(n))
            if pending_failures:
                take_failures()
                land_all(f"{failures[-1]}: landing every drone")
                done_for.update(range(n))
            for i, since in list(low_since.items()):
                if flying[i] and clock.now() - since >= safety.low_battery_s:
                    log.event(clock.now(), i, "safety", f"battery below {safety.low_battery_v} V for "
                                                        f"{safety.low_battery_s} s: landing")
                    send(i, "land", (plan.land_s,))
                    done_for.add(i)
                    early.append(i)
                    low_since.pop(i, None)
            while k < len(commands) and t0 + commands[k][0] <= now + 1e-9:
                _, i, name, args = commands[k]
                k += 1
                if i not in done_for:
                    send(i, name, args)
                    if name == "land":
                        done_for.add(i)
            if k >= len(commands) or len(done_for) == n:
                if not any(flying) and clock.now() >= max(landing_until, default=0.0):
                    break
            tick += 1
            clock.sleep(t0 + tick * safety.period_s - clock.now())  # ticks on a fixed grid: no drift
        wait_landed()
        completed = not early and not lost and not failures
        log.event(clock.now(), None, "end", "completed" if completed else "ended early")
        return FlightResult(completed, clock.now() - t0, early, lost, Path(log_folder), failures, t0)
    except FlightRefused as exc:
        log.event(clock.now(), None, "refused", str(exc))
        raise
    except KeyboardInterrupt:
        log.event(clock.now(), None, "interrupt", "Ctrl-C: landing every drone")
        land_and_wait("interrupted")
        raise
    except BaseException as exc:
        log.event(clock.now(), None, "error", f"{type(exc).__name__}: {exc}: landing every drone")
        land_and_wait(f"{type(exc).__name__}")
        raise
    finally:
        try:
            backend.close()
        finally:
            log.close()


class TelemetryError(ValueError):
    """A ``telemetry.csv`` that cannot be read; the message names the file, the line and the problem."""


_TELEMETRY_COLUMNS = ("t_s", "drone", "uri", "vbat_v", "x_m", "y_m", "z_m")


def load_telemetry(path: str | os.PathLike) -> dict[int, np.ndarray]:
    """Per drone, the rows ``(t_s, vbat_v, x_m, y_m, z_m)`` of a ``telemetry.csv`` (as
    :class:`FlightLog` writes it). A file that is not a regular text file of at most
    :data:`~mset_env.hardware.battery.MAX_LOG_BYTES`, a header other than the log's or a row
    that is not a drone number and finite numbers raises :class:`TelemetryError` naming it."""
    text = read_text(path, MAX_LOG_BYTES, "the telemetry", TelemetryError)
    rows = csv.reader(text.splitlines())
    header = next(rows, None)
    if header is None or tuple(header) != _TELEMETRY_COLUMNS:
        raise TelemetryError(f"{path}:1: expected the header {','.join(_TELEMETRY_COLUMNS)}, got "
                             f"{shown(','.join(header or []))}")
    out: dict[int, list] = {}
    for lineno, row in enumerate(rows, start=2):
        try:
            if len(row) != len(_TELEMETRY_COLUMNS) or not row[1].isascii() or not row[1].isdigit():
                raise ValueError
            values = [float(row[k]) for k in (0, 3, 4, 5, 6)]
            if not all(map(math.isfinite, values)):
                raise ValueError
        except ValueError:
            raise TelemetryError(f"{path}:{lineno}: expected a drone number and finite numbers under "
                                 f"{','.join(_TELEMETRY_COLUMNS)}, got {shown(','.join(row))}") from None
        out.setdefault(int(row[1]), []).append(values)
    return {i: np.array(rows) for i, rows in sorted(out.items())}


def tracking_error(trace, plan: FlightPlan, telemetry: dict[int, np.ndarray],
                   start_s: float = 0.0) -> dict[str, dict[str, float]]:
    """Horizontal RMS and largest distance (m) between logged positions and the trace, per drone,
    over the part of the flight that replays the trace (after take-off, before landing);
    ``start_s`` is the clock's time at take-off (:attr:`FlightResult.start_s`)."""
    out = {}
    for i, d in enumerate(plan.drones):
        rows = telemetry.get(i)
        if rows is None or not len(rows):
            continue
        t = rows[:, 0] - start_s
        sel = (t >= plan.takeoff_s) & (t <= d.land_at_s)
        tau = t[sel] - plan.takeoff_s + trace.times[0]
        ref = np.column_stack([np.interp(tau, trace.times, trace.positions[:, i, k]) for k in (0, 1)])
        err = np.hypot(*(rows[sel][:, 2:4] - ref).T)
        out[d.agent] = {"rms_m": float(np.sqrt(np.mean(err**2))) if err.size else float("nan"),
                        "max_m": float(err.max()) if err.size else float("nan"), "samples": int(err.size)}
    return out
