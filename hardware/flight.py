"""Flying a plan: the command schedule, the logs and the safety behaviour.

:func:`fly` first validates the plan in the lab (:func:`~mset_env.hardware.validate.check_plan`;
a refused plan raises :class:`~mset_env.hardware.validate.PlanRejected` before any log is opened
or any command is sent), then arms every drone, takes off, sends each drone's ``go_to`` legs (or
velocity setpoints) at their times, lands each drone at its landing time, and stops when all have
landed. Two CSV logs are written line by line (each line flushed, so a crash loses nothing
already logged):

- ``telemetry.csv``: ``t_s,drone,uri,vbat_v,x_m,y_m,z_m`` from the drones' logs (10 Hz default);
- ``events.csv``: ``t_s,drone,uri,event,detail``: every command sent and every safety action.

Safety (:class:`Safety`):

- any exception, or Ctrl-C (``KeyboardInterrupt``), lands every drone still flying and the flight
  waits for the landings while logging; a second Ctrl-C during that wait sends an emergency stop to
  every drone; the exception is raised again once the drones are down;
- a drone whose ``vbat`` stays below ``low_battery_v`` for ``low_battery_s`` lands at once (the
  rest fly on);
- a lost link is logged; with ``on_link_lost="land"`` every other drone lands, with ``"continue"``
  the rest continue (the lost drone gets no more commands).
"""

from __future__ import annotations

import csv
import os
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .backends import Backend
from .plan import FlightPlan
from .validate import TESTBED_LAB, Lab, check_plan

__all__ = ["Safety", "FlightLog", "FlightResult", "fly", "schedule", "load_telemetry", "tracking_error"]


@dataclass(frozen=True)
class Safety:
    low_battery_v: float = 3.0
    low_battery_s: float = 1.0
    on_link_lost: str = "land"  # or "continue"
    period_s: float = 0.05  # the flight loop's tick

    def __post_init__(self) -> None:
        if self.on_link_lost not in ("land", "continue"):
            raise ValueError(f"on_link_lost must be 'land' or 'continue', got {self.on_link_lost!r}")


class FlightLog:
    """The two CSV logs of a flight, written and flushed line by line (thread-safe)."""

    def __init__(self, folder: str | os.PathLike, uris: list[str]) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.uris = uris
        self._lock = threading.Lock()
        self._tel = (self.folder / "telemetry.csv").open("w", newline="", encoding="utf-8")
        self._ev = (self.folder / "events.csv").open("w", newline="", encoding="utf-8")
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
    completed: bool
    duration_s: float
    landed_early: list[int]
    lost: list[int]
    log_folder: Path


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


def fly(plan: FlightPlan, backend: Backend, log_folder: str | os.PathLike, safety: Safety = Safety(),
        clock=None, lab: Lab = TESTBED_LAB, allow_separation_below_floor: bool = False) -> FlightResult:
    """Fly ``plan`` on ``backend`` once it passes the checks of ``lab`` (see the module docstring)."""
    clock = clock or backend.clock
    n = plan.n_drones
    if backend.n_drones != n:
        raise ValueError(f"the backend has {backend.n_drones} drones, the plan {n}")
    check_plan(plan, backend.uris, lab, allow_separation_below_floor=allow_separation_below_floor)
    log = FlightLog(log_folder, backend.uris)
    flying = [False] * n  # took off and not yet told to land
    landing_until = [0.0] * n
    lost: list[int] = []
    early: list[int] = []
    low_since: dict[int, float] = {}
    pending_lost: list[tuple[int, str]] = []

    def on_telemetry(i, t, vbat, x, y, z):
        log.telemetry(i, t, vbat, x, y, z)
        if vbat < safety.low_battery_v and flying[i]:
            low_since.setdefault(i, t)
        else:
            low_since.pop(i, None)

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

    def wait_landed() -> None:
        end = max(landing_until, default=0.0)
        while clock.now() < end:
            backend.poll(clock.now())
            clock.sleep(safety.period_s)
        backend.poll(clock.now())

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

    commands = schedule(plan)
    k = 0
    done_for = set()  # drones that get no more scheduled commands
    log.event(clock.now(), None, "start", f"{plan.mode}, {n} drones, {plan.duration_s:.1f} s planned")
    try:
        backend.open(on_telemetry, on_link_lost)
        while True:
            now = clock.now()
            while k < len(commands) and commands[k][0] <= now + 1e-9:
                _, i, name, args = commands[k]
                k += 1
                if i not in done_for:
                    send(i, name, args)
                    if name == "land":
                        done_for.add(i)
            backend.poll(clock.now())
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
            for i, since in list(low_since.items()):
                if flying[i] and clock.now() - since >= safety.low_battery_s:
                    log.event(clock.now(), i, "safety", f"battery below {safety.low_battery_v} V for "
                                                        f"{safety.low_battery_s} s: landing")
                    send(i, "land", (plan.land_s,))
                    done_for.add(i)
                    early.append(i)
                    low_since.pop(i, None)
            if k >= len(commands) or len(done_for) == n:
                if not any(flying) and clock.now() >= max(landing_until, default=0.0):
                    break
            clock.sleep(safety.period_s)
        wait_landed()
        completed = not early and not lost
        log.event(clock.now(), None, "end", "completed" if completed else "ended early")
        return FlightResult(completed, clock.now(), early, lost, Path(log_folder))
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


def load_telemetry(path: str | os.PathLike) -> dict[int, np.ndarray]:
    """Per drone, the rows ``(t_s, vbat_v, x_m, y_m, z_m)`` of a ``telemetry.csv``."""
    out: dict[int, list] = {}
    with Path(path).open(newline="", encoding="utf-8") as handle:
        for row in csv.DictReader(handle):
            out.setdefault(int(row["drone"]), []).append(
                [float(row[k]) for k in ("t_s", "vbat_v", "x_m", "y_m", "z_m")])
    return {i: np.array(rows) for i, rows in sorted(out.items())}


def tracking_error(trace, plan: FlightPlan, telemetry: dict[int, np.ndarray]) -> dict[str, dict[str, float]]:
    """Horizontal RMS and largest distance (m) between logged positions and the trace, per drone,
    over the part of the flight that replays the trace (after take-off, before landing)."""
    out = {}
    for i, d in enumerate(plan.drones):
        rows = telemetry.get(i)
        if rows is None or not len(rows):
            continue
        t = rows[:, 0]
        sel = (t >= plan.takeoff_s) & (t <= d.land_at_s)
        tau = t[sel] - plan.takeoff_s + trace.times[0]
        ref = np.column_stack([np.interp(tau, trace.times, trace.positions[:, i, k]) for k in (0, 1)])
        err = np.hypot(*(rows[sel][:, 2:4] - ref).T)
        out[d.agent] = {"rms_m": float(np.sqrt(np.mean(err**2))) if err.size else float("nan"),
                        "max_m": float(err.max()) if err.size else float("nan"), "samples": int(err.size)}
    return out
