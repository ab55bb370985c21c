"""The simulated M-SET world: pymunk drones, walls and obstacles, energy, sensing and collision risk.

Pure simulation on NumPy arrays; it knows nothing of reinforcement learning. One call to
:meth:`World.step` advances one control period with a commanded velocity per drone.

Physics. Each drone is a pymunk dynamic disc. A kinematic "control body" per drone moves at the
commanded velocity and drags the disc through a pivot joint with no positional correction
(``max_bias = 0``) and a force limit of ``mass * accel_limit``: the disc tracks the commanded velocity
with a bounded acceleration, and contacts push it like any physical body (Chipmunk's top-down
control idiom). Walls and obstacles are static shapes. Contacts are counted in collision handlers.

Energy. Each control step a flying drone spends ``P(|v_air|) * dt`` joules, ``P`` from the preset's
power model and ``v_air`` the mean ground velocity over the step minus the wind. A drone whose usable
battery (capacity minus a reserve) runs out lands where it is.

Sensing. A flying drone senses cell ``c`` while its centre lies in ``c`` and its speed is at or below
``hover_speed_mps``; sensing accrues as seconds times ``quality``.

Risk (SPEC 3.5). Each step the distance a drone travels adds to its total distance and, when another
flying drone is within ``risk_radius_m`` (centre to centre) or a wall or obstacle within
``wall_risk_m``, to its risk distance. A pair entering the risk radius is one event, classified when
it starts: ``multi`` if a third drone is within the radius of both, else ``destination_occupied`` if
exactly one of the two is hovering, else ``parallel`` if they fly head-on along roughly one line, else
``cross``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk
import pymunk.batch as pmb

from .energy import CRAZYFLIE_2_1, DronePreset, power_table
from .missions import Mission
from .spatial import DENSE_LIMIT, CellIndex, pairs_within

__all__ = ["WorldConfig", "World", "RISK_TYPES"]

RISK_TYPES = ("cross", "parallel", "destination_occupied", "multi")

_DRONE = 1
_WALL = 2
_LANDED_FILTER_MASK = 0
# Headings within this angle of opposite (and of the line joining the drones) count as head-on.
_HEAD_ON_COS = math.cos(math.radians(30))
# Above this many drones, commands are written through pymunk's batch API instead of a loop.
_BATCH_MIN = 24
_POS_VEL = pmb.BodyFields.POSITION | pmb.BodyFields.VELOCITY


@dataclass(frozen=True)
class WorldConfig:
    """Simulation settings (SI units). Every field can be passed to the environment as a keyword."""

    dt_s: float = 0.1
    substeps: int = 4
    risk_radius_m: float = 0.25
    wall_risk_m: float = 0.125
    near_miss_m: float = 0.15
    neighbor_radius_m: float = 1.0
    hover_speed_mps: float = 0.02
    landing_radius_m: float = 0.05
    battery_reserve: float = 0.0
    quality: float = 1.0
    wind_mps: tuple[float, float] = (0.0, 0.0)
    gust_std_mps: float = 0.0
    gust_tau_s: float = 2.0
    deadlock_window_s: float = 5.0
    actuation_noise_mps: float = 0.002
    goal_tolerance_m: float = 0.05
    collision_slop_m: float = 1e-3
    wall_thickness_m: float = 0.01

    def __post_init__(self) -> None:
        positive = ("dt_s", "risk_radius_m", "neighbor_radius_m", "landing_radius_m", "gust_tau_s",
                    "deadlock_window_s", "goal_tolerance_m", "collision_slop_m", "wall_thickness_m")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {self.substeps!r}")
        if not 0.0 <= self.battery_reserve < 1.0:
            raise ValueError(f"battery_reserve must be in [0, 1), got {self.battery_reserve!r}")
        for name in ("wall_risk_m", "near_miss_m", "hover_speed_mps", "gust_std_mps", "quality",
                     "actuation_noise_mps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")


class _ContactLog:
    """pymunk collision callbacks; a plain object so the space stays picklable."""

    def __init__(self, n: int) -> None:
        self.drone_drone = 0
        self.drone_wall = 0
        self.by_drone = np.zeros(n, dtype=np.int64)
        self.step_new = 0

    def drones(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        a, b = arbiter.shapes
        self.drone_drone += 1
        self.step_new += 1
        self.by_drone[a.filter.group - 1] += 1
        self.by_drone[b.filter.group - 1] += 1

    def wall(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        for s in arbiter.shapes:
            if s.collision_type == _DRONE:
                self.by_drone[s.filter.group - 1] += 1
        self.drone_wall += 1
        self.step_new += 1


class Neighbours:
    """Flying drones near each other after the last step.

    ``closest`` is the smallest pairwise distance (inf when no pair is within the search radius);
    ``dense`` is the full ``(N, N)`` distance matrix for small swarms (inf on the diagonal and for
    landed drones), None for large ones; :meth:`within` lists the pairs closer than a radius.
    """

    __slots__ = ("closest", "dense", "_pairs", "_triu")

    def __init__(self, closest: float, dense: np.ndarray | None = None,
                 pairs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                 triu: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self.closest = closest
        self.dense = dense
        self._pairs = pairs
        self._triu = triu

    def within(self, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pairs ``(i, j, d)`` with ``i < j`` and ``d < radius`` (up to the search radius)."""
        if self.dense is not None:
            iu, ju = self._triu
            d = self.dense[iu, ju]
        else:
            iu, ju, d = self._pairs
        keep = d < radius
        return iu[keep], ju[keep], d[keep]


class World:
    """A drone swarm on a mission.

    Args:
        mission: the arena, cells, bases and obstacles.
        n_drones: number of drones; drone ``i`` starts hovering over base ``i mod B`` (drones that
            share a base are spread on a hexagonal pattern around it).
        preset: the drone type.
        config: simulation settings.
        seed: seeds the wind gusts and the actuation noise (the world's only randomness).
    """

    def __init__(self, mission: Mission, n_drones: int, preset: DronePreset = CRAZYFLIE_2_1,
                 config: WorldConfig | None = None, seed: int | None = None) -> None:
        if not (isinstance(n_drones, (int, np.integer)) and n_drones >= 1):
            raise ValueError(f"n_drones must be an integer >= 1, got {n_drones!r}")
        self.mission = mission
        self.n = int(n_drones)
        self.preset = preset
        self.config = config or WorldConfig()
        self.rng = np.random.default_rng(seed)
        cfg = self.config
        self.home_base = np.arange(self.n) % mission.n_bases
        self.pads = start_positions(mission, self.n, preset.radius_m)
        self._query_radius = max(cfg.risk_radius_m, cfg.near_miss_m, cfg.neighbor_radius_m)
        max_air = 2 * preset.max_speed_mps + np.hypot(*cfg.wind_mps) + 6 * cfg.gust_std_mps + 1.0
        self._power_v, power_w = power_table(preset.power, max_air)
        self._power_w_dt = power_w * cfg.dt_s  # joules per control step at each airspeed
        self._substep_s = cfg.dt_s / cfg.substeps
        self._inv_battery_j = 1.0 / preset.battery_j
        self._sense_step = cfg.dt_s * cfg.quality
        cells = mission.cell_bounds()
        self._cell_lo = cells[:, :2]
        self._cell_hi = cells[:, 2:]
        # Few cells: one comparison against all of them is cheapest; many: a bucket index.
        self._cell_index = CellIndex(self._cell_lo, self._cell_hi) if mission.n_cells > 16 else None
        self._obstacle_edges = _polygon_edges(mission.obstacles)
        xmin, ymin, xmax, ymax = mission.arena
        self._arena_centre = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
        self._arena_half = np.array([(xmax - xmin) / 2, (ymax - ymin) / 2])
        self._wind_on = cfg.gust_std_mps > 0 or tuple(cfg.wind_mps) != (0.0, 0.0)
        self._iu, self._ju = np.triu_indices(self.n, k=1)
        self._wall_free = self._arena_half - cfg.wall_risk_m
        self._zeros = np.zeros(self.n)
        self._zeros.setflags(write=False)
        self._build_space()
        self._reset_state()

    # ------------------------------------------------------------------ construction

    def _build_space(self) -> None:
        cfg, p = self.config, self.preset
        space = pymunk.Space()
        space.collision_slop = cfg.collision_slop_m
        space.damping = 1.0
        xmin, ymin, xmax, ymax = self.mission.arena
        half = cfg.wall_thickness_m
        corners = [(xmin - half, ymin - half), (xmax + half, ymin - half),
                   (xmax + half, ymax + half), (xmin - half, ymax + half)]
        statics = []
        for k in range(4):
            seg = pymunk.Segment(space.static_body, corners[k], corners[(k + 1) % 4], half)
            statics.append(seg)
        for poly in self.mission.obstacles:
            statics.append(pymunk.Poly(space.static_body, [tuple(v) for v in poly]))
        for s in statics:
            s.collision_type = _WALL
            s.friction = 0.0
            s.elasticity = 0.0
        space.add(*statics)
        self.bodies, self.shapes, self.controls = [], [], []
        for i in range(self.n):
            body = pymunk.Body(p.mass_kg, math.inf)
            body.position = tuple(self.pads[i])
            shape = pymunk.Circle(body, p.radius_m)
            shape.collision_type = _DRONE
            shape.friction = 0.0
            shape.elasticity = 0.2
            shape.filter = pymunk.ShapeFilter(group=i + 1)
            ctrl = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            ctrl.position = body.position
            joint = pymunk.PivotJoint(ctrl, body, (0, 0), (0, 0))
            joint.max_bias = 0.0
            joint.max_force = p.mass_kg * p.accel_limit_mps2
            space.add(body, shape, ctrl, joint)
            self.bodies.append(body)
            self.shapes.append(shape)
            self.controls.append(ctrl)
        self.contacts = _ContactLog(self.n)
        space.on_collision(_DRONE, _DRONE, begin=self.contacts.drones)
        space.on_collision(_DRONE, _WALL, begin=self.contacts.wall)
        self.space = space
        self._batch = None

    def _reset_state(self) -> None:
        n, m = self.n, self.mission.n_cells
        self.time_s = 0.0
        self._any_landed = False
        self._all_departed = False
        self._risk_set: set[int] = set()
        self._near_set: set[int] = set()
        self.steps = 0
        self.last_command = np.zeros((n, 2))
        self.state = np.hstack([self.pads, np.zeros((n, 2))])
        self.pos, self.vel = self.state[:, :2], self.state[:, 2:]
        self.landed = np.zeros(n, bool)
        self.flying = np.ones(n, bool)
        # Added to the dense distance matrix: inf on the diagonal and for landed drones.
        self._mask_inf = np.diag(np.full(n, np.inf)) if n <= DENSE_LIMIT else None
        self.landed_at_base = np.zeros(n, bool)
        self.depleted = np.zeros(n, bool)
        self.departed = np.zeros(n, bool)
        self.hovering = np.ones(n, bool)
        self.at_spot = np.ones(n, bool)
        self.energy_j = np.zeros(n)
        self.usable_j = self.preset.battery_j * (1.0 - self.config.battery_reserve)
        self.distance_m = np.zeros(n)
        self.risk_distance_m = np.zeros(n)
        self.step_distance_m = np.zeros(n)
        self.step_risk_m = np.zeros(n)
        self.step_energy_j = np.zeros(n)
        self.sensed_this_step = False
        self.sensing_s = np.zeros(m)
        self.sensing_by_drone_s = np.zeros((n, m))
        self.cell_of = np.full(n, -1)
        self.risk_events = dict.fromkeys(RISK_TYPES, 0)
        self.events: list[tuple[float, int, int, str]] = []
        self.near_misses = 0
        self.min_separation_m = math.inf
        self.goals = np.full((n, 2), np.nan)
        self._has_goals = False
        self._goal_best = np.full(n, np.inf)
        self._goal_since = np.zeros(n)
        self.deadlock_s = np.zeros(n)
        self.gust = np.zeros(2)
        self.neighbours = self._find_neighbours()

    # ------------------------------------------------------------------ public API

    @property
    def all_landed(self) -> bool:
        return bool(self.landed.all())

    @property
    def battery_fraction(self) -> np.ndarray:
        return np.maximum(1.0 - self.energy_j * self._inv_battery_j, 0.0)

    @property
    def wind_mps(self) -> np.ndarray:
        return np.asarray(self.config.wind_mps, dtype=np.float64) + self.gust

    def set_goals(self, goals: np.ndarray) -> None:
        """Tell the world where each drone is heading (``(N, 2)``, NaN rows for none).

        Only used for the deadlock metric; it does not steer anything.
        """
        goals = np.asarray(goals, dtype=np.float64).reshape(self.n, 2)
        changed = ~np.all((goals == self.goals) | (np.isnan(goals) & np.isnan(self.goals)), axis=1)
        if changed.any():
            self._goal_best[changed] = np.inf
            self._goal_since[changed] = 0.0
        self.goals = goals.copy()
        self._has_goals = bool(np.any(~np.isnan(goals[:, 0])))

    def land(self, which: np.ndarray) -> None:
        """Land the drones in the boolean mask ``which`` where they are. A drone counts as landed
        at a base when it is within ``landing_radius_m`` of one and its battery is not empty."""
        which = np.asarray(which, bool) & ~self.landed
        if not which.any():
            return
        near = self._spot_distance2() <= self.config.landing_radius_m ** 2
        self.landed_at_base |= which & near & ~self.depleted
        self.landed |= which
        self.flying = ~self.landed
        self._any_landed = True
        if self._mask_inf is not None:
            self._mask_inf[self.landed, :] = np.inf
            self._mask_inf[:, self.landed] = np.inf
        for i in np.flatnonzero(which):
            self.shapes[i].filter = pymunk.ShapeFilter(group=i + 1, categories=0,
                                                       mask=_LANDED_FILTER_MASK)
            self.controls[i].velocity = (0.0, 0.0)
            self.bodies[i].velocity = (0.0, 0.0)
        self.vel[which] = 0.0
        self.hovering[which] = False

    def step(self, velocity_cmd: np.ndarray, auto_land: bool = True) -> None:
        """Advance one control period.

        Args:
            velocity_cmd: ``(N, 2)`` commanded ground velocities in m/s (already limited by the
                caller to the drone's top speed); rows of landed drones are ignored.
            auto_land: land a drone that hovers within ``landing_radius_m`` of a base (or its own
                pad) after having left it.
        """
        cfg = self.config
        any_landed = self._any_landed
        self.last_command = velocity_cmd
        if cfg.actuation_noise_mps > 0:
            # No drone holds a commanded velocity exactly; the seeded jitter also keeps perfectly
            # symmetric stand-offs (two discs pushing head-on) from lasting forever.
            velocity_cmd = velocity_cmd + self.rng.normal(0.0, cfg.actuation_noise_mps, velocity_cmd.shape)
        self._command(velocity_cmd)
        self.contacts.step_new = 0
        step = self.space.step
        h = self._substep_s
        for _ in range(cfg.substeps):
            if self._wind_on:
                self._apply_wind(h)
            step(h)
        prev = self.pos
        state = self._read_state()  # landed drones sit still: zero velocity and no contacts
        pos = state[:, :2]
        self.state, self.pos, self.vel = state, pos, state[:, 2:]
        self.time_s += cfg.dt_s
        self.steps += 1

        # Displacement and velocity side by side: one pass gives distance and speed.
        motion = np.concatenate((pos - prev, state[:, 2:]), axis=1)
        motion *= motion
        norms = np.sqrt(motion[:, 0::2] + motion[:, 1::2])
        dist, speed = norms[:, 0], norms[:, 1]
        hovering = speed <= cfg.hover_speed_mps
        if any_landed:
            hovering &= self.flying
        self.hovering = hovering

        # Energy from the mean air velocity over the step.
        if self._wind_on:
            air = (pos - prev) / cfg.dt_s - self.wind_mps
            airspeed = np.hypot(air[:, 0], air[:, 1])
        else:
            airspeed = dist / cfg.dt_s
        energy = np.interp(airspeed, self._power_v, self._power_w_dt)
        if any_landed:
            energy *= self.flying
        self.energy_j += energy
        self.step_energy_j = energy
        self.distance_m += dist
        self.step_distance_m = dist

        self.sensed_this_step = hovering.any() and self._sense(hovering)
        self.neighbours = self._find_neighbours()
        self._account_risk(dist)
        if self._has_goals:
            self._track_deadlock()

        out = self.energy_j >= self.usable_j
        if out.any():
            out &= self.flying
            self.depleted |= out
            self.land(out)
        self._update_spots()
        if auto_land:
            self._auto_land()

    # ------------------------------------------------------------------ internals

    def _command(self, cmd: np.ndarray) -> None:
        if self.n < _BATCH_MIN:
            rows = cmd.tolist()
            if self._any_landed:
                for i in np.flatnonzero(self.flying).tolist():
                    self.controls[i].velocity = rows[i]
            else:
                for ctrl, v in zip(self.controls, rows):
                    ctrl.velocity = v
            return
        if self._any_landed:
            cmd = cmd * self.flying[:, None]
        self._batch_rows()
        buf = self._batch["vel"]
        buf.clear()
        pmb.get_space_bodies(self.space, pmb.BodyFields.VELOCITY, buf)
        vel = np.frombuffer(buf.float_buf(), dtype=np.float64).reshape(-1, 2).copy()
        vel[self._batch["ctrl_rows"]] = cmd
        self._batch["set_arr"] = vel.ravel()
        out = self._batch["set"]
        out.set_float_buf(self._batch["set_arr"])
        pmb.set_space_bodies(self.space, pmb.BodyFields.VELOCITY, out)

    def _read_state(self) -> np.ndarray:
        """``(N, 4)`` rows of ``x, y, vx, vy`` (a fresh array)."""
        rows, _ = self._batch_rows()
        buf = self._batch["state"]
        buf.clear()
        pmb.get_space_bodies(self.space, _POS_VEL, buf)
        state = np.frombuffer(buf.float_buf(), dtype=np.float64).reshape(-1, 4)[rows]
        return state.copy() if isinstance(rows, slice) else state

    def _batch_rows(self):
        """Rows of the drones and control bodies in pymunk's native body order."""
        if self._batch is None:
            buf = pmb.Buffer()
            pmb.get_space_bodies(self.space, pmb.BodyFields.BODY_ID, buf)
            ids = list(memoryview(buf.int_buf()).cast("P"))
            row = {bid: k for k, bid in enumerate(ids)}
            rows = np.array([row[b.id] for b in self.bodies])
            step = int(rows[1] - rows[0]) if len(rows) > 1 else 1
            if step > 0 and np.array_equal(rows, rows[0] + step * np.arange(len(rows))):
                rows = slice(int(rows[0]), int(rows[-1]) + 1, step)  # a view; copied by the caller
            self._batch = {
                "rows": rows,
                "ctrl_rows": np.array([row[c.id] for c in self.controls]),
                "vel": pmb.Buffer(), "state": pmb.Buffer(), "set": pmb.Buffer(), "force": pmb.Buffer(),
                "n_rows": len(ids),
            }
        return self._batch["rows"], self._batch["ctrl_rows"]

    def _apply_wind(self, h: float) -> None:
        cfg, p = self.config, self.preset
        if cfg.gust_std_mps > 0:
            # Ornstein-Uhlenbeck gust around the mean wind, seeded by the world's RNG.
            a = math.exp(-h / cfg.gust_tau_s)
            self.gust = a * self.gust + cfg.gust_std_mps * math.sqrt(1 - a * a) * self.rng.standard_normal(2)
        wind = self.wind_mps
        rows, _ = self._batch_rows()
        rel = wind - self.vel
        speed = np.linalg.norm(rel, axis=1, keepdims=True)
        coef = 0.5 * p.power.air_density_kgm3 * p.power.drag_coefficient * p.power.frontal_area_m2
        force = np.zeros((self._batch["n_rows"], 2))
        force[rows] = coef * speed * rel * (~self.landed)[:, None]
        buf = self._batch["force"]
        self._batch["force_arr"] = force.ravel()
        buf.set_float_buf(self._batch["force_arr"])
        pmb.set_space_bodies(self.space, pmb.BodyFields.FORCE, buf)

    def _sense(self, hovering: np.ndarray) -> bool:
        """Accrue sensing for hovering drones inside a cell; True when any did."""
        if self._cell_index is None:
            p = self.pos[:, None, :]
            inside = (p > self._cell_lo) & (p < self._cell_hi)
            inside = inside[..., 0] & inside[..., 1] & hovering[:, None]
            if not inside.any():
                return False
            drone, cell = np.nonzero(inside)  # cells do not overlap: at most one per drone
        else:
            drone = np.flatnonzero(hovering)
            cell = self._cell_index.locate(self.pos[drone])
            drone, cell = drone[cell >= 0], cell[cell >= 0]
            if not drone.size:
                return False
        self.sensing_by_drone_s[drone, cell] += self._sense_step
        self.sensing_s += np.bincount(cell, minlength=len(self.sensing_s)) * self._sense_step
        return True

    def _find_neighbours(self) -> Neighbours:
        if self.n <= DENSE_LIMIT:
            x, y = self.pos[:, 0], self.pos[:, 1]
            dense = np.hypot(x[:, None] - x, y[:, None] - y)
            dense += self._mask_inf
            return Neighbours(float(dense.min()), dense=dense, triu=(self._iu, self._ju))
        idx = np.flatnonzero(self.flying)
        i, j, d = pairs_within(self.pos[idx], self._query_radius)
        return Neighbours(float(d.min()) if d.size else math.inf, pairs=(idx[i], idx[j], d))

    def _account_risk(self, dist: np.ndarray) -> None:
        cfg = self.config
        nb = self.neighbours
        risky = self._near_wall()
        closest = nb.closest
        if closest < self.min_separation_m:
            self.min_separation_m = closest
        if closest < cfg.risk_radius_m:
            ri, rj, _ = nb.within(cfg.risk_radius_m)
            if risky is None:
                risky = np.zeros(self.n, bool)
            risky[ri] = True
            risky[rj] = True
            keys = set((ri * self.n + rj).tolist())
            new = keys - self._risk_set
            if new:
                self._classify(sorted(new), ri, rj)
            self._risk_set = keys
        elif self._risk_set:
            self._risk_set = set()
        if closest < cfg.near_miss_m:
            ni, nj, _ = nb.within(cfg.near_miss_m)
            keys = set((ni * self.n + nj).tolist())
            self.near_misses += len(keys - self._near_set)
            self._near_set = keys
        elif self._near_set:
            self._near_set = set()
        if risky is None:
            self.step_risk_m = self._zeros
            return
        if self._any_landed:
            risky &= self.flying
        step_risk = dist * risky
        self.risk_distance_m += step_risk
        self.step_risk_m = step_risk

    def _near_wall(self) -> np.ndarray | None:
        """Drones within ``wall_risk_m`` of a wall or obstacle, or None when there is none."""
        far = np.abs(self.pos - self._arena_centre) > self._wall_free
        near = far.any(axis=1) if far.any() else None
        if self._obstacle_edges is not None:
            close = _distance_to_edges(self.pos, self._obstacle_edges) < self.config.wall_risk_m
            near = close if near is None else near | close
        return near

    def _classify(self, new_keys: list[int], ri: np.ndarray, rj: np.ndarray) -> None:
        adjacency: dict[int, set[int]] = {}
        for a, b in zip(ri.tolist(), rj.tolist()):
            adjacency.setdefault(a, set()).add(b)
            adjacency.setdefault(b, set()).add(a)
        for key in new_keys:
            a, b = divmod(key, self.n)
            kind = "multi" if adjacency[a] & adjacency[b] else self._pair_kind(a, b)
            self.risk_events[kind] += 1
            self.events.append((round(self.time_s, 9), a, b, kind))

    def _pair_kind(self, a: int, b: int) -> str:
        ha, hb = bool(self.hovering[a]), bool(self.hovering[b])
        if ha != hb:
            return "destination_occupied"
        va, vb = self.vel[a], self.vel[b]
        sa, sb = np.linalg.norm(va), np.linalg.norm(vb)
        if sa > 0 and sb > 0:
            ua, ub = va / sa, vb / sb
            line = self.pos[b] - self.pos[a]
            ln = np.linalg.norm(line)
            if ln > 0 and ua @ ub < -_HEAD_ON_COS and (ua @ line) / ln > _HEAD_ON_COS:
                return "parallel"
        return "cross"

    def _track_deadlock(self) -> None:
        cfg = self.config
        has_goal = ~np.isnan(self.goals[:, 0]) & ~self.landed
        dist = np.linalg.norm(self.pos - np.nan_to_num(self.goals), axis=1)
        at_goal = dist <= cfg.goal_tolerance_m
        improved = dist < self._goal_best - 0.01
        self._goal_best = np.where(improved | at_goal, dist, self._goal_best)
        self._goal_since = np.where(improved | at_goal | ~has_goal, 0.0, self._goal_since + cfg.dt_s)
        stuck = has_goal & ~at_goal & (self._goal_since >= cfg.deadlock_window_s)
        self.deadlock_s += stuck * cfg.dt_s

    def _spot_distance2(self) -> np.ndarray:
        """``(N,)`` squared distance from each drone to the nearest base or its own start pad."""
        bases = self.mission.bases
        dx = self.pos[:, 0:1] - bases[:, 0]
        dy = self.pos[:, 1:2] - bases[:, 1]
        pad = self.pos - self.pads
        return np.minimum((dx * dx + dy * dy).min(axis=1), (pad * pad).sum(axis=1))

    def _update_spots(self) -> None:
        d2 = self._spot_distance2()
        r2 = self.config.landing_radius_m ** 2
        self.at_spot = d2 <= r2
        if not self._all_departed:
            away = d2 > 4 * r2
            if self._any_landed:
                away &= self.flying
            self.departed |= away
            self._all_departed = bool(self.departed.all())

    def _auto_land(self) -> None:
        home = self.departed & self.hovering & self.at_spot
        if home.any():
            self.land(home)

    # ------------------------------------------------------------------ pickling

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_batch"] = None  # cffi buffers are rebuilt on demand
        return state


def start_positions(mission: Mission, n: int, radius_m: float) -> np.ndarray:
    """Hover positions over the bases: drone ``i`` at base ``i mod B``; drones sharing a base are
    placed on a hexagonal lattice around it (spacing 2.5 radii), nearest free points first, inside
    the arena and clear of obstacles."""
    bases = mission.bases
    xmin, ymin, xmax, ymax = mission.arena
    spacing = 2.5 * radius_m
    lattice = _hex_lattice(int(math.ceil(math.sqrt(n / len(bases)))) + 3) * spacing
    pads = np.empty((n, 2))
    taken: list[np.ndarray] = []
    edges = _polygon_edges(mission.obstacles)
    for i in range(n):
        base = bases[i % len(bases)]
        for offset in lattice:
            p = base + offset
            if not (xmin + radius_m <= p[0] <= xmax - radius_m and ymin + radius_m <= p[1] <= ymax - radius_m):
                continue
            if edges is not None and _distance_to_edges(p[None], edges)[0] < radius_m:
                continue
            if taken and np.min(np.linalg.norm(np.asarray(taken) - p, axis=1)) < spacing - 1e-9:
                continue
            pads[i] = p
            taken.append(p)
            break
        else:
            raise ValueError(f"no room to place drone {i} near base {i % len(bases)}; use fewer "
                             f"drones or a mission with more bases")
    return pads


def _hex_lattice(rings: int) -> np.ndarray:
    pts = []
    for q in range(-rings, rings + 1):
        for r in range(-rings, rings + 1):
            pts.append((q + r / 2, r * math.sqrt(3) / 2))
    pts = np.asarray(pts)
    order = np.lexsort((np.arctan2(pts[:, 1], pts[:, 0]), np.round(np.linalg.norm(pts, axis=1), 9)))
    return pts[order]


def _polygon_edges(polys) -> np.ndarray | None:
    if not polys:
        return None
    edges = [np.hstack([p, np.roll(p, -1, axis=0)]) for p in polys]
    return np.vstack(edges)


def _distance_to_edges(pos: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest of the segments ``(x0, y0, x1, y1)``."""
    a, b = edges[:, :2], edges[:, 2:]
    ab = b - a
    ap = pos[:, None, :] - a[None]
    t = np.clip(np.einsum("nek,ek->ne", ap, ab) / np.maximum(np.einsum("ek,ek->e", ab, ab), 1e-12), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(pos[:, None, :] - closest, axis=2).min(axis=1)
