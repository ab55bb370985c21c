"""Backends: the same commands to real Crazyflies (cflib) or to a simulated swarm (dry run).

A backend drives drones by index ``0..N-1`` and reports telemetry through the callbacks given to
:meth:`open`: ``on_telemetry(drone, t_s, vbat_v, x_m, y_m, z_m)`` at the log period (10 Hz by
default) and ``on_link_lost(drone, message)``.

- :class:`DryRunBackend` executes the commands on kinematic models with a simulated clock
  (:class:`SimulatedClock`, which advances when the flight loop sleeps): take-off and landing with
  the minimum-jerk profile, ``go_to`` legs straight at constant speed (``linear=True``, the plan's
  default) or with the minimum-jerk profile, velocity setpoints integrated. The battery drains by the preset's power
  model, and ``vbat`` is the loaded LiPo voltage of :mod:`mset_env.hardware.battery`. Links can be
  made to fail at given times (``fail_links={drone: t_s}``) to rehearse that case.
- :class:`CflibBackend` opens a cflib ``Swarm`` (``factory`` and ``swarm_cls`` can be replaced,
  e.g. by fakes in tests), waits for the position estimators to settle, arms each drone, sends ``HighLevelCommander`` take-off / ``go_to`` /
  land, world-frame velocity setpoints, emergency stops, and logs ``pm.vbat`` and the position
  estimate with a ``LogConfig``.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from ..sim.energy import CRAZYFLIE_2_1, DronePreset
from .battery import capacity_c, loaded_voltage
from .plan import smoothstep

__all__ = ["Clock", "WallClock", "SimulatedClock", "Backend", "DryRunBackend", "CflibBackend"]


class Clock:
    def now(self) -> float:  # pragma: no cover - interface
        raise NotImplementedError

    def sleep(self, seconds: float) -> None:  # pragma: no cover - interface
        raise NotImplementedError


class WallClock(Clock):
    """Real time since construction."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class SimulatedClock(Clock):
    """A clock that only moves when someone sleeps: a dry run takes no real time."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t = round(self.t + max(float(seconds), 0.0), 9)  # no drift over thousands of ticks


class Backend:
    """The commands a flight sends; see the module docstring."""

    n_drones: int
    uris: list[str]

    def open(self, on_telemetry: Callable, on_link_lost: Callable) -> None: ...
    def arm(self, i: int) -> None: ...
    def takeoff(self, i: int, height_m: float, duration_s: float) -> None: ...
    def go_to(self, i: int, x: float, y: float, z: float, duration_s: float, linear: bool) -> None: ...
    def velocity(self, i: int, vx: float, vy: float) -> None: ...
    def land(self, i: int, duration_s: float) -> None: ...
    def emergency_stop(self, i: int) -> None: ...
    def poll(self, now: float) -> None: ...
    def close(self) -> None: ...


class _Motion:
    """One commanded motion of a simulated drone: from ``p0`` at ``t0`` to ``p1`` at ``t1``."""

    def __init__(self, t0, p0, t1, p1, smooth: bool) -> None:
        self.t0, self.p0, self.t1, self.p1, self.smooth = t0, np.asarray(p0, float), t1, np.asarray(p1, float), smooth

    def at(self, t: float) -> np.ndarray:
        s = min(max((t - self.t0) / max(self.t1 - self.t0, 1e-12), 0.0), 1.0)
        if self.smooth:
            s = float(smoothstep(s))
        return self.p0 + (self.p1 - self.p0) * s


class DryRunBackend(Backend):
    """Simulated Crazyflies with a simulated clock (the default backend of ``mset fly``)."""

    def __init__(self, uris: list[str], start_positions, clock: SimulatedClock | None = None,
                 preset: DronePreset = CRAZYFLIE_2_1, log_period_s: float = 0.1,
                 battery_fraction=None, internal_resistance_ohm: float = 0.2,
                 fail_links: dict[int, float] | None = None) -> None:
        self.uris = list(uris)
        self.n_drones = len(self.uris)
        self.clock = clock or SimulatedClock()
        self.preset, self.period = preset, float(log_period_s)
        start = np.asarray(start_positions, dtype=np.float64).reshape(self.n_drones, 2)
        self.pos = np.column_stack([start, np.zeros(self.n_drones)])
        self.motion: list[_Motion | None] = [None] * self.n_drones
        self.vel_cmd = np.zeros((self.n_drones, 2))
        self.streaming = np.zeros(self.n_drones, bool)
        self.stopped = np.zeros(self.n_drones, bool)
        self.lost = np.zeros(self.n_drones, bool)
        # State of charge: a full cell unless given (mset fly gives the lab's assumed start charge).
        self.soc = np.ones(self.n_drones) if battery_fraction is None else np.asarray(battery_fraction, float)
        self.resistance = float(internal_resistance_ohm)
        self._charge_c = capacity_c(preset)
        self.fail_links = dict(fail_links or {})
        self.commands: list[tuple[float, int, str, tuple]] = []
        self._t = 0.0
        self._next_log = 0.0
        self._on_telemetry = self._on_link_lost = None

    def open(self, on_telemetry, on_link_lost) -> None:
        """Connect: the first telemetry (every drone on its pad, at rest) is reported at once."""
        self._on_telemetry, self._on_link_lost = on_telemetry, on_link_lost
        self._t = self.clock.now()
        self._report(self._t, loaded_voltage(self.soc, 0.0, self.resistance))
        self._next_log = self._t + self.period

    def _report(self, t: float, vbat: np.ndarray) -> None:
        for i in range(self.n_drones):
            if not self.lost[i]:
                self._on_telemetry(i, t, float(vbat[i]), *self.pos[i])

    def _record(self, i: int, name: str, *args) -> None:
        if self.lost[i]:
            raise ConnectionError(f"link to drone {i} ({self.uris[i]}) is lost")
        self.commands.append((self.clock.now(), i, name, args))

    def arm(self, i):
        self._record(i, "arm")

    def _move(self, i, target, duration_s, smooth):
        now = self.clock.now()
        self.streaming[i] = False
        self.motion[i] = _Motion(now, self.pos[i].copy(), now + float(duration_s), target, smooth)

    def takeoff(self, i, height_m, duration_s):
        self._record(i, "takeoff", height_m, duration_s)
        self._move(i, (self.pos[i, 0], self.pos[i, 1], height_m), duration_s, True)

    def go_to(self, i, x, y, z, duration_s, linear):
        self._record(i, "go_to", x, y, z, duration_s, linear)
        self._move(i, (x, y, z), duration_s, not linear)

    def velocity(self, i, vx, vy):
        self._record(i, "velocity", vx, vy)
        self.motion[i] = None
        self.streaming[i] = True
        self.vel_cmd[i] = (vx, vy)

    def land(self, i, duration_s):
        self._record(i, "land", duration_s)
        self._move(i, (self.pos[i, 0], self.pos[i, 1], 0.0), duration_s, True)

    def emergency_stop(self, i):
        self.commands.append((self.clock.now(), i, "emergency_stop", ()))
        self.stopped[i] = True
        self.motion[i] = None
        self.streaming[i] = False
        self.pos[i, 2] = 0.0  # motors off: it drops

    def poll(self, now: float) -> None:
        """Advance the simulation to ``now`` in log periods, reporting telemetry."""
        while self._t < now - 1e-12:
            t = min(self._next_log, now)  # step to the next log time
            dt = t - self._t
            prev = self.pos.copy()
            for i in range(self.n_drones):
                if self.stopped[i]:
                    continue
                if self.streaming[i]:
                    self.pos[i, :2] += self.vel_cmd[i] * dt
                elif self.motion[i] is not None:
                    self.pos[i] = self.motion[i].at(t)
            self._t = t
            speed = np.linalg.norm((self.pos - prev)[:, :2], axis=1) / max(dt, 1e-12)
            airborne = (self.pos[:, 2] > 0.01) | (prev[:, 2] > 0.01)
            power = np.where(airborne, np.asarray(self.preset.power.power_w(np.minimum(speed, 5.0))), 0.0)
            vbat = loaded_voltage(self.soc, power, self.resistance)  # the voltage over this interval
            self.soc -= power / vbat * dt / self._charge_c
            for i, t_fail in list(self.fail_links.items()):
                if t >= t_fail and not self.lost[i]:
                    self.lost[i] = True
                    self.motion[i] = _Motion(t, self.pos[i].copy(), t + 2.0, (*self.pos[i, :2], 0.0), True)
                    self._on_link_lost(i, "simulated link failure")
            if t >= self._next_log - 1e-12:
                self._report(t, vbat)
                self._next_log += self.period

    def close(self) -> None:
        pass


class CflibBackend(Backend):
    """Real Crazyflies through cflib (needs the ``hardware`` extra)."""

    def __init__(self, uris: list[str], factory=None, swarm_cls=None, log_period_ms: int = 100,
                 cache_dir: str = "./cache", clock: Clock | None = None, reset_estimators: bool = True) -> None:
        try:
            from cflib.crazyflie.swarm import CachedCfFactory, Swarm
        except ImportError as exc:
            raise ImportError("live flight needs cflib: pip install 'mset-env[hardware]'") from exc
        if factory is None:
            import cflib.crtp

            cflib.crtp.init_drivers()
            factory = CachedCfFactory(rw_cache=cache_dir)
        self.uris = list(uris)
        self.n_drones = len(self.uris)
        self.log_period_ms = int(log_period_ms)
        self.swarm = (swarm_cls or Swarm)(self.uris, factory=factory)
        self.scfs = [self.swarm._cfs[u] for u in self.uris]
        self.clock = clock or WallClock()
        self.reset_estimators = reset_estimators
        self._logs = []

    def open(self, on_telemetry, on_link_lost) -> None:
        from cflib.crazyflie.log import LogConfig

        self.swarm.open_links()
        if self.reset_estimators:
            self.swarm.reset_estimators()  # blocks until every position estimate has settled
        for i, scf in enumerate(self.scfs):
            cf = scf.cf
            cf.connection_lost.add_callback(lambda uri, msg, i=i: on_link_lost(i, f"{uri}: {msg}"))
            conf = LogConfig(name="mset", period_in_ms=self.log_period_ms)
            for var in ("pm.vbat", "stateEstimate.x", "stateEstimate.y", "stateEstimate.z"):
                conf.add_variable(var, "float")
            cf.log.add_config(conf)

            def received(timestamp, data, logconf, i=i):
                on_telemetry(i, self.clock.now(), data["pm.vbat"], data["stateEstimate.x"],
                             data["stateEstimate.y"], data["stateEstimate.z"])

            conf.data_received_cb.add_callback(received)
            conf.start()
            self._logs.append(conf)

    def _cf(self, i):
        return self.scfs[i].cf

    def arm(self, i):
        self._cf(i).platform.send_arming_request(True)

    def takeoff(self, i, height_m, duration_s):
        self._cf(i).high_level_commander.takeoff(height_m, duration_s)

    def go_to(self, i, x, y, z, duration_s, linear):
        self._cf(i).high_level_commander.go_to(x, y, z, 0.0, duration_s, relative=False, linear=linear)

    def velocity(self, i, vx, vy):
        self._cf(i).commander.send_velocity_world_setpoint(vx, vy, 0.0, 0.0)

    def land(self, i, duration_s):
        cf = self._cf(i)
        cf.commander.send_notify_setpoint_stop()  # hand control back to the high-level commander
        cf.high_level_commander.land(0.0, duration_s)

    def emergency_stop(self, i):
        self._cf(i).loc.send_emergency_stop()

    def poll(self, now: float) -> None:
        pass  # telemetry arrives on cflib's threads

    def close(self) -> None:
        for conf in self._logs:
            try:
                conf.stop()
            except Exception:  # noqa: BLE001 - a dead link cannot stop its log
                pass
        self.swarm.close_links()
