"""The simulated M-SET world, batched: B independent worlds of N pymunk drones each.

Physics only: drones, walls and obstacles, energy and battery, sensing, landing. It knows nothing of
rewards, observations or reinforcement learning, and imports neither PettingZoo nor Gymnasium. One
call to :meth:`World.step` advances every active world by one control period, from a commanded
velocity per drone; every per-drone quantity is an array shaped ``(B, N, ...)`` and is computed for
all ``B x N`` drones in one NumPy call. World ``b`` evolves exactly as a world of its own would
(``B = 1``), bit for bit: nothing a world computes depends on the others or on ``B``.

Physics. Each world is its own pymunk space, stepped in turn (pymunk's real contacts; a GPU backend
would replace this loop). Each drone is a dynamic disc. A kinematic "control body" per drone moves at
the commanded velocity and drags the disc through a pivot joint with no positional correction
(``max_bias = 0``) and a force limit of ``mass * accel_limit``: the disc tracks the commanded velocity
with a bounded acceleration, and contacts push it like any physical body (Chipmunk's top-down control
idiom). Walls and obstacles are static shapes. Contacts are counted in collision handlers. Commands
are written and states read with ``pymunk.batch``, one call per world.

Walls. pymunk finds contacts only between overlapping shapes, so a drone that moves too far in one
physics substep passes through a wall, and long substeps let a crowd push one through. The
settings are bounded so that neither happens (:class:`WorldConfig`, :func:`min_substeps`); should a
drone leave the arena all the same (a crowd of very agile drones), :meth:`World.step` raises
``RuntimeError`` instead of carrying on with drones outside the walls.

Energy. Each control step a flying drone spends ``P(|v_air|) * dt`` joules, ``P`` from the preset's
power model and ``v_air`` the mean ground velocity over the step minus the wind. A drone whose usable
battery (capacity minus a reserve) runs out lands where it is.

Sensing. A flying drone senses cell ``c`` while its centre lies inside ``c`` and its speed is at or
below ``hover_speed_mps``; sensing accrues as seconds times ``quality``. :attr:`World.cell_of` says
which cell each drone sensed in the last step (-1 for none).

Randomness. Each world has its own seeded streams: the actuation noise (drawn in blocks of
``_NOISE_BLOCK`` steps) and the wind gusts.
"""

from __future__ import annotations

import math
from dataclasses import field, fields, make_dataclass
from typing import Any

import numpy as np
import pymunk
import pymunk.batch as pmb

from .checks import check_count, check_real, show
from .energy import CRAZYFLIE_2_1, DronePreset, power_table
from .geometry import polygon_edges, start_positions
from ..missions import Mission
from .settings import MAX_SPEED_MPS, MAX_SUBSTEP_S, MAX_SUBSTEPS, SUBSTEP_RADII, WORLD_SETTINGS, markdown_table
from .spatial import DENSE_LIMIT, CellIndex, pairs_within

__all__ = ["WorldConfig", "World", "WorldView", "Neighbours", "min_substeps", "top_speed_mps"]

_DRONE = 1
_WALL = 2
_POS_VEL = pmb.BodyFields.POSITION | pmb.BodyFields.VELOCITY
_NOISE_BLOCK = 64  # actuation-noise steps drawn at once per world
_EVERY = slice(None)  # the rows of every world
_SLACK_MARGIN_M = 1e-9  # covers the rounding of distances computed in different ways


def _world_config() -> type:
    """:class:`WorldConfig`, a frozen dataclass with a field per :data:`~mset_env.sim.settings.WORLD_SETTINGS`
    entry, each value checked (and kept as the check returns it: Python numbers) when made."""

    def __post_init__(self) -> None:
        for setting in WORLD_SETTINGS:
            object.__setattr__(self, setting.name, setting.check(setting.name, getattr(self, setting.name)))

    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    doc = """Simulation settings (SI units). Every field can be passed to the environments as a keyword.

    Every value is checked when the config is made, against these bounds (a ``ValueError`` names
    the field and its range); together with the substep rule below they keep every run finite
    and every drone inside the walls (the table is :data:`mset_env.sim.settings.WORLD_SETTINGS`):

    """ + markdown_table(WORLD_SETTINGS).replace("\n", "\n    ") + """

    Numbers are Python or NumPy integers and floats (not bools or strings). The substep rule
    (checked by :class:`World`, which knows the drone): a physics substep, ``dt_s / substeps``,
    lasts at most 0.1 s and moves a drone at most half its radius at the top speed it can
    reach, the larger of ``max_speed_mps + 3 actuation_noise_mps`` and ``|wind_mps| + 3
    gust_std_mps`` less the wind it can hold against (:func:`top_speed_mps`;
    :func:`min_substeps` gives the fewest substeps that satisfy it). At the defaults a substep is
    0.025 s and moves a Crazyflie at most 0.0027 m.
    """
    cls = make_dataclass("WorldConfig", [(s.name, Any, field(default=s.default)) for s in WORLD_SETTINGS],
                         frozen=True, namespace={"__post_init__": __post_init__, "field_names": classmethod(field_names),
                                                 "__doc__": doc})
    cls.__module__ = __name__  # pickles by name, as a class written here would
    return cls


WorldConfig = _world_config()


def drag_coefficient(preset: DronePreset) -> float:
    """``0.5 rho C_D A_f`` in kg/m: the wind's force on a drone is this times ``|v_air| v_air``."""
    p = preset.power
    return 0.5 * p.air_density_kgm3 * p.drag_coefficient * p.frontal_area_m2


def top_speed_mps(preset: DronePreset, config: WorldConfig) -> float:
    """The fastest a drone of ``preset`` flies over ground under ``config``, in m/s: its top speed
    plus three standard deviations of the actuation noise, or, in a stronger wind, the mean wind
    plus three gust deviations less the airspeed the drone holds against (where its acceleration
    limit balances the drag: 3.23 m/s for the Crazyflie 2.1)."""
    drag = drag_coefficient(preset)
    hold = math.sqrt(preset.mass_kg * preset.accel_limit_mps2 / drag) if drag > 0 else math.inf
    blown = math.hypot(*config.wind_mps) + 3 * config.gust_std_mps - hold
    return max(preset.max_speed_mps + 3 * config.actuation_noise_mps, blown)


def min_substeps(preset: DronePreset, config: WorldConfig) -> int:
    """The fewest physics substeps per control step that keep a drone of ``preset`` inside the
    walls under ``config``: a substep lasts at most :data:`MAX_SUBSTEP_S` and moves the drone at
    most :data:`SUBSTEP_RADII` radii at :func:`top_speed_mps`. Longer substeps let a drone pass
    through a wall in one substep, or a crowd push one through."""
    longest_s = min(MAX_SUBSTEP_S, SUBSTEP_RADII * preset.radius_m / top_speed_mps(preset, config))
    return max(1, math.ceil(config.dt_s / longest_s * (1 - 1e-12)))


def check_physics(preset: DronePreset, config: WorldConfig) -> None:
    """Raise ``ValueError`` unless drones of ``preset`` fly within the bounds under ``config``: a
    top speed of at most :data:`MAX_SPEED_MPS`, and at least :func:`min_substeps` substeps."""
    check_real("the preset's max_speed_mps", preset.max_speed_mps, 0.0, MAX_SPEED_MPS, "m/s", low_open=True)
    need = min_substeps(preset, config)
    if config.substeps < need:
        fix = "raise substeps or lower dt_s" if need <= MAX_SUBSTEPS else \
            f"that is more than {MAX_SUBSTEPS}: lower dt_s, max_speed_mps, wind_mps or gust_std_mps"
        raise ValueError(f"substeps must be at least {show(need)} with dt_s = {show(config.dt_s)} s and drones "
                         f"reaching {top_speed_mps(preset, config):.3g} m/s, got {show(config.substeps)}: a physics "
                         f"substep may last at most {show(MAX_SUBSTEP_S)} s and move a drone at most "
                         f"{show(SUBSTEP_RADII)} of its radius (see WorldConfig); {fix}")


class _Contacts:
    """Contact counters of all worlds, filled by the pymunk collision handlers."""

    def __init__(self, b: int, n: int) -> None:
        self.drone_drone = np.zeros(b, np.int64)  # contacts started, per world
        self.drone_wall = np.zeros(b, np.int64)
        self.pair_by_drone = np.zeros((b, n), np.int64)  # drone-drone contacts each drone was in
        self.wall_by_drone = np.zeros((b, n), np.int64)
        self.any_new = False

    def clear_world(self, b: int) -> None:
        for arr in (self.drone_drone, self.drone_wall, self.pair_by_drone, self.wall_by_drone):
            arr[b] = 0


class _ContactLog:
    """The collision callbacks of one world's space; a plain object so the space stays picklable."""

    def __init__(self, counts: _Contacts, world: int, shapes: list[pymunk.Circle]) -> None:
        self.counts = counts
        self.world = world
        self.drone_of = {shape: i for i, shape in enumerate(shapes)}

    def drones(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        a, b = arbiter.shapes
        c, w = self.counts, self.world
        c.drone_drone[w] += 1
        c.pair_by_drone[w, self.drone_of[a]] += 1
        c.pair_by_drone[w, self.drone_of[b]] += 1
        c.any_new = True

    def wall(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        # The handler is (drone, wall): its arbiter lists the drone's shape first.
        c, w = self.counts, self.world
        c.wall_by_drone[w, self.drone_of[arbiter.shapes[0]]] += 1
        c.drone_wall[w] += 1
        c.any_new = True


class Neighbours:
    """The pairs of flying drones after the last step, in every world: ``(world, i, j, d)`` with
    ``i < j``, sorted by world, ``i`` and ``j``. Swarms of up to ``DENSE_LIMIT`` drones list every
    flying pair (from their coordinate differences, so the closest approach is exact at any
    distance); larger ones the pairs closer than the search radius (bucketed), so that the pair
    search does not grow as ``N^2``.

    Each pair also carries its drones' flat indices ``first = world * N + i`` and ``second =
    world * N + j`` (rows of ``(B * N, ...)`` arrays) and its ``key = first * N + j``, which grows
    with the sort order, so that a pair is one integer from one step to the next."""

    __slots__ = ("world", "i", "j", "d", "first", "second", "key")

    def __init__(self, world=None, i=None, j=None, d=None, n: int | None = None) -> None:
        """The pairs ``(world, i, j, d)`` of worlds of ``n`` drones (none without arguments)."""
        if world is None:
            world = i = j = np.empty(0, np.int64)
            d, n = np.empty(0), 1
        first = world * n + i
        self._set(world, i, j, d, first, first + (j - i), first * n + j)

    def _set(self, world, i, j, d, first, second, key) -> "Neighbours":
        self.world, self.i, self.j, self.d = world, i, j, d
        self.first, self.second, self.key = first, second, key
        return self

    def _fields(self) -> tuple[np.ndarray, ...]:
        return self.world, self.i, self.j, self.d, self.first, self.second, self.key

    def take(self, index: np.ndarray, d: np.ndarray | None = None) -> "Neighbours":
        """The pairs ``index`` of these (at the distances ``d``, default their own)."""
        fields = [f[index] for f in self._fields()]
        if d is not None:
            fields[3] = d
        return object.__new__(Neighbours)._set(*fields)

    def with_distances(self, d: np.ndarray) -> "Neighbours":
        """These pairs at the distances ``d``."""
        return object.__new__(Neighbours)._set(self.world, self.i, self.j, d, self.first, self.second, self.key)

    def joined(self, other: "Neighbours") -> "Neighbours":
        """These pairs and ``other`` (of other worlds) in one list, sorted by key."""
        fields = [np.concatenate((a, b)) for a, b in zip(self._fields(), other._fields())]
        return object.__new__(Neighbours)._set(*fields).take(np.argsort(fields[6], kind="stable"))

    def local_world(self, rows, b: int) -> np.ndarray:
        """Each pair's world as its position in ``rows`` (an index array of the ``b`` worlds), -1
        for the pairs of the other worlds."""
        local = np.full(b, -1)
        local[rows] = np.arange(len(rows))
        return local[self.world]

    def within(self, radius: float, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pairs ``(i, j, d)`` of world ``b`` with ``i < j`` and ``d < radius``."""
        keep = (self.world == b) & (self.d < radius)
        return self.i[keep], self.j[keep], self.d[keep]


class World:
    """``B`` independent worlds of the same mission geometry, ``N`` drones each.

    Args:
        mission: the arena, cells, bases and obstacles (requirements are not the world's business).
        n_drones: drones per world; drone ``i`` starts hovering over base ``i mod`` (number of
            bases), spread on a hexagonal pattern when bases are shared.
        num_worlds: ``B``.
        preset: the drone type.
        config: simulation settings.

    Every world is built by :meth:`reset` (until then it holds no pymunk space). Arrays of state
    (``pos``, ``vel``, ``landed``, ``energy_j``, ...) are shaped ``(B, N, ...)``; ``time_s`` ``(B,)``.
    """

    def __init__(self, mission: Mission, n_drones: int, num_worlds: int = 1,
                 preset: DronePreset = CRAZYFLIE_2_1, config: WorldConfig | None = None) -> None:
        self.n = check_count("n_drones", n_drones, 1)
        self.b = check_count("num_worlds", num_worlds, 1)
        self.mission = mission
        self.preset = preset
        self.config = cfg = config or WorldConfig()
        check_physics(preset, cfg)
        self.home_base = np.arange(self.n) % mission.n_bases
        self.pads = start_positions(mission, self.n, preset.radius_m)
        self.pads.setflags(write=False)
        self._query_radius = max(cfg.risk_radius_m, cfg.near_miss_m, cfg.neighbor_radius_m)
        max_air = 2 * preset.max_speed_mps + math.hypot(*cfg.wind_mps) + 6 * cfg.gust_std_mps + 1.0
        self._power_v, power_w = power_table(preset.power, max_air)
        self._power_w_dt = power_w * cfg.dt_s  # joules per control step at each airspeed
        self._substep_s = cfg.dt_s / cfg.substeps
        self._inv_battery_j = 1.0 / preset.battery_j
        self.usable_j = preset.battery_j * (1.0 - cfg.battery_reserve)
        self._sense_step = cfg.dt_s * cfg.quality
        self._landing_r2 = cfg.landing_radius_m ** 2
        # Control steps after which some battery may be empty: each step costs at most the table's
        # largest energy (airspeeds beyond the table cost its last entry); one step of margin.
        self._battery_safe_steps = int(self.usable_j / max(float(self._power_w_dt.max()), 1e-300)) - 1
        self._steps_since_full_reset = 0  # world steps since every world was last reset
        cells = mission.cell_bounds()
        self._cell_lo, self._cell_hi = cells[:, :2], cells[:, 2:]
        # A bucket index finds each drone's cell (a drone in two cells, which missions may overlap
        # by up to the loader's tolerance of 1e-9 m, senses the lowest-numbered one).
        self._cell_index = CellIndex(self._cell_lo, self._cell_hi)
        self.obstacle_edges = polygon_edges(mission.obstacles)
        xmin, ymin, xmax, ymax = mission.arena
        self.arena_centre = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
        self.arena_half = np.array([(xmax - xmin) / 2, (ymax - ymin) / 2])
        self._wind_on = cfg.gust_std_mps > 0 or tuple(cfg.wind_mps) != (0.0, 0.0)
        # Where drone i may land: any base, or its own pad (the last entry), ``(N, bases + 1, 2)``.
        self._spots = np.concatenate([np.broadcast_to(mission.bases, (self.n, mission.n_bases, 2)),
                                      self.pads[:, None, :]], axis=1)
        b, n, m = self.b, self.n, mission.n_cells
        self.spaces: list[pymunk.Space | None] = [None] * b
        self._shapes: list[list[pymunk.Circle]] = [[] for _ in range(b)]
        self._bodies: list[list[pymunk.Body]] = [[] for _ in range(b)]
        self._controls: list[list[pymunk.Body]] = [[] for _ in range(b)]
        self._io: list[_SpaceIO | None] = [None] * b
        self._force_io: dict[int, tuple[np.ndarray, pmb.Buffer]] = {}  # wind forces, per world
        # Velocities written to pymunk: drone rows (unchanged) and control rows (the commands), in
        # pymunk's native body order (found when the first space is built; the same in every
        # world), one block per world, shared with pymunk.batch without copies.
        self._vel_out: np.ndarray | None = None
        self._drone_rows = self._ctrl_rows = None
        self.contacts = _Contacts(b, n)
        self._noise_rng: list[np.random.Generator | None] = [None] * b
        self._gust_rng: list[np.random.Generator | None] = [None] * b
        # World w's block of noise draws is rows w * _NOISE_BLOCK ... of `_noise`; `_noise_row` is
        # the row each world draws next (one take per step for every world).
        self._noise = np.zeros((b * _NOISE_BLOCK, n, 2))
        self._noise_first = np.arange(b) * _NOISE_BLOCK
        self._noise_row = self._noise_first.copy()
        # (dx^2, dy^2, vx^2, vy^2) -> (dx^2 + dy^2, vx^2 + vy^2), as a matrix product's left factor.
        self._pair_sums = np.array([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
        self.state = np.zeros((b, n, 4))
        self.pos, self.vel = self.state[..., :2], self.state[..., 2:]
        self.time_s = np.zeros(b)
        self.last_command = np.zeros((b, n, 2))
        self.landed = np.zeros((b, n), bool)
        self.flying = np.ones((b, n), bool)
        self.any_landed = False  # some drone of some world has landed (else masks are skipped)
        self._noise_left = _NOISE_BLOCK  # steps until some world's noise block runs out
        self.was_flying = np.ones((b, n), bool)  # flying when the last step started
        self.landed_at_base = np.zeros((b, n), bool)
        self.depleted = np.zeros((b, n), bool)
        self.departed = np.zeros((b, n), bool)
        self.hovering = np.ones((b, n), bool)
        self.at_spot = np.ones((b, n), bool)
        # Metres each drone may still move before its distance to the nearest base or pad could
        # cross the landing radius (or, before it has departed, twice that), or before it could
        # reach the arena's edge: until then at_spot and departed cannot change and are not
        # recomputed, and no drone can have left the arena. 0 forces the next step to compute them.
        self._spot_slack = np.zeros((b, n))
        self.energy_j = np.zeros((b, n))
        self.distance_m = np.zeros((b, n))
        self.step_distance_m = np.zeros((b, n))
        self.step_energy_j = np.zeros((b, n))
        self.sensing_s = np.zeros((b, m))
        self.sensing_by_drone_s = np.zeros((b, n, m))
        self.cell_of = np.full((b, n), -1)
        self.busy = np.ones((b, n), bool)  # sensing, over a base or pad, or landed (last step)
        self.sensed_any = False  # whether any drone of the last stepped worlds sensed
        self.any_hovering = True  # whether any drone of the last stepped worlds hovered
        self.gust = np.zeros((b, 2))
        # Small swarms: every pair i < j of a world (triangle order), their distances computed at once.
        self._all_pairs = np.triu_indices(n, k=1) if n <= DENSE_LIMIT else None
        if self._all_pairs is not None:  # every world's pairs, in order (their distances filled each step)
            pi, pj = self._all_pairs
            self._every_pair = Neighbours(np.repeat(np.arange(b), len(pi)), np.tile(pi, b), np.tile(pj, b),
                                          np.zeros(b * len(pi)), n=n)
        self.neighbours = Neighbours()

    # ------------------------------------------------------------------ episodes

    def reset(self, worlds, seeds) -> None:
        """Start worlds ``worlds`` (indices) afresh, world ``worlds[k]`` seeded by ``seeds[k]``
        (its actuation noise and wind gusts); the other worlds are left as they are."""
        worlds = np.atleast_1d(np.asarray(worlds, dtype=np.int64))
        for w, seed in zip(worlds.tolist(), seeds):
            self._noise_rng[w] = np.random.default_rng(seed)
            self._gust_rng[w] = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
            self._build_space(w)
            self._refill_noise(w)
            self.contacts.clear_world(w)
        n = self.n
        self.state[worlds] = np.hstack([self.pads, np.zeros((n, 2))])
        for arr, value in ((self.time_s, 0.0), (self.last_command, 0.0),
                           (self.landed, False), (self.flying, True), (self.was_flying, True), (self.landed_at_base, False),
                           (self.depleted, False), (self.departed, False), (self.hovering, True),
                           (self.at_spot, True), (self.energy_j, 0.0), (self.distance_m, 0.0),
                           (self.step_distance_m, 0.0), (self.step_energy_j, 0.0), (self.sensing_s, 0.0),
                           (self.sensing_by_drone_s, 0.0), (self.cell_of, -1), (self.busy, True), (self.gust, 0.0),
                           (self._spot_slack, 0.0)):
            arr[worlds] = value
        self._vel_out[worlds] = 0.0  # allocated by the first _build_space above
        if len(np.unique(worlds)) == self.b:
            self._steps_since_full_reset = 0
        self.any_landed = bool(np.count_nonzero(self.landed))
        self._noise_left = self._noise_block_left()
        self._find_neighbours(worlds)

    def _build_space(self, w: int) -> None:
        cfg, p = self.config, self.preset
        old = self.spaces[w]
        if old is not None:
            # A space and its collision handlers refer to each other; broken here, the old space
            # is freed now instead of piling up until the cyclic collector runs.
            getattr(old, "_handlers", {}).clear()
        space = pymunk.Space()
        space.collision_slop = cfg.collision_slop_m
        space.damping = 1.0
        xmin, ymin, xmax, ymax = self.mission.arena
        half = cfg.wall_thickness_m
        corners = [(xmin - half, ymin - half), (xmax + half, ymin - half),
                   (xmax + half, ymax + half), (xmin - half, ymax + half)]
        statics = [pymunk.Segment(space.static_body, corners[k], corners[(k + 1) % 4], half) for k in range(4)]
        statics += [pymunk.Poly(space.static_body, [tuple(v) for v in poly]) for poly in self.mission.obstacles]
        for s in statics:
            s.collision_type = _WALL
            s.friction = 0.0
            s.elasticity = 0.0
        space.add(*statics)
        bodies, shapes, controls = [], [], []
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
            bodies.append(body)
            shapes.append(shape)
            controls.append(ctrl)
        log = _ContactLog(self.contacts, w, shapes)
        space.on_collision(_DRONE, _DRONE, begin=log.drones)
        space.on_collision(_DRONE, _WALL, begin=log.wall)
        space.step(0.0)  # pymunk's own first-step checks (body masses), before the fast path
        if self._vel_out is None:
            self._body_layout(space, bodies, controls)
        self.spaces[w] = space
        self._bodies[w], self._shapes[w], self._controls[w] = bodies, shapes, controls
        if self._io[w] is not None:  # the world's buffers serve its new space (pymunk never frees them)
            self._io[w].bind(space)

    def _body_layout(self, space: pymunk.Space, bodies, controls) -> None:
        buf = pmb.Buffer()
        pmb.get_space_bodies(space, pmb.BodyFields.BODY_ID, buf)
        ids = list(memoryview(buf.int_buf()).cast("P"))
        row = {bid: k for k, bid in enumerate(ids)}
        self._drone_rows = _as_slice(np.array([row[b.id] for b in bodies]))
        self._ctrl_rows = _as_slice(np.array([row[c.id] for c in controls]))
        if not isinstance(self._drone_rows, slice) or not isinstance(self._ctrl_rows, slice):
            # Bodies are added drone, control, drone, ... and pymunk keeps that order; indexing
            # (worlds, rows) with two index arrays would pair them up instead of crossing them.
            raise RuntimeError("unexpected pymunk body order; the world needs evenly spaced body rows")
        self._vel_out = np.zeros((self.b, len(ids), 2))

    def _space_io(self, w: int) -> "_SpaceIO":
        io = self._io[w]
        if io is None:
            io = self._io[w] = _SpaceIO(self.spaces[w], self._vel_out[w])
        return io

    def _refill_noise(self, w: int) -> None:
        cfg = self.config
        if cfg.actuation_noise_mps > 0:
            first = int(self._noise_first[w])
            self._noise[first:first + _NOISE_BLOCK] = self._noise_rng[w].normal(0.0, cfg.actuation_noise_mps,
                                                                                (_NOISE_BLOCK, self.n, 2))
        self._noise_row[w] = self._noise_first[w]

    def _noise_block_left(self) -> int:
        """Steps until the first world's block of noise draws runs out."""
        return int(_NOISE_BLOCK - (self._noise_row - self._noise_first).max())

    # ------------------------------------------------------------------ queries

    @property
    def all_landed(self) -> np.ndarray:
        """``(B,)``: every drone of the world has landed (a new array)."""
        if not self.any_landed:
            return np.zeros(self.b, bool)
        return np.logical_and.reduce(self.landed, axis=1)

    @property
    def battery_fraction(self) -> np.ndarray:
        """``(B, N)`` battery left as a fraction of capacity (0 once the usable part is spent)."""
        return np.maximum(1.0 - self.energy_j * self._inv_battery_j, 0.0)

    def wind_mps(self) -> np.ndarray:
        """``(B, 2)`` wind over each world now (mean plus gust)."""
        return np.asarray(self.config.wind_mps, dtype=np.float64) + self.gust

    def view(self, b: int = 0) -> "WorldView":
        """A read-only view of world ``b`` with unbatched arrays (``pos`` is ``(N, 2)``, ...)."""
        return WorldView(self, b)

    # ------------------------------------------------------------------ stepping

    def land(self, which: np.ndarray) -> None:
        """Land the drones in the ``(B, N)`` mask ``which`` where they are. A drone counts as
        landed at a base when it is within ``landing_radius_m`` of a base or its pad and its
        battery is not empty."""
        which = np.asarray(which, bool) & ~self.landed
        if not np.count_nonzero(which):
            return
        d2 = self._spot_distance2()
        self.landed_at_base |= which & (d2 <= self.config.landing_radius_m ** 2) & ~self.depleted
        self.landed |= which
        self.flying = ~self.landed
        self.any_landed = True
        for w, i in zip(*np.nonzero(which)):
            self._shapes[w][i].filter = pymunk.ShapeFilter(group=i + 1, categories=0, mask=0)
            self._controls[w][i].velocity = (0.0, 0.0)
            self._bodies[w][i].velocity = (0.0, 0.0)
        self.vel[which] = 0.0
        self.hovering[which] = False
        self.cell_of[which] = -1

    def step(self, velocity_cmd: np.ndarray, active: np.ndarray | None = None) -> None:
        """Advance the ``active`` worlds by one control period.

        Args:
            active: ``(B,)`` mask of the worlds to step (default: all); the others are left as
                they are.
            velocity_cmd: ``(B, N, 2)`` commanded ground velocities in m/s (already limited by the
                caller to the drone's top speed); rows of landed drones and of inactive worlds are
                ignored.
        """
        cfg = self.config
        if active is None or np.count_nonzero(active) == self.b:
            rows = _EVERY
            worlds = range(self.b)
        else:
            rows = np.flatnonzero(active)
            worlds = rows.tolist()
            if not worlds:
                return
        cmd = _at(velocity_cmd, rows)
        self.last_command[rows] = cmd
        flying = _at(self.flying, rows)
        if cfg.actuation_noise_mps > 0:
            # No drone holds a commanded velocity exactly; the seeded jitter also keeps perfectly
            # symmetric stand-offs (two discs pushing head-on) from lasting forever.
            cmd = cmd + self._noise.take(_at(self._noise_row, rows), axis=0)
            _add_at(self._noise_row, rows, 1)
        if self.any_landed:
            cmd = cmd * flying[..., None]  # landed drones' control bodies stay still
        out = self._vel_out
        out[rows, self._drone_rows] = _at(self.vel, rows)
        out[rows, self._ctrl_rows] = cmd
        ios = [self._io[w] or self._space_io(w) for w in worlds]
        self.contacts.any_new = False
        h = self._substep_s
        if self._wind_on:
            for io in ios:
                io.write()
            step = _CP_STEP or _wrapper_step
            for _ in range(cfg.substeps):
                self._apply_wind(worlds, h)
                for io in ios:
                    step(io.handle, h)
            raw = [io.read() for io in ios]
        else:  # each world in one call: write the commands, step, read the state
            substeps = cfg.substeps
            raw = [io.advance(h, substeps) for io in ios]
        if self.any_landed:
            self.was_flying[rows] = flying
        state = (raw[0][None] if len(raw) == 1 else np.stack(raw))[:, self._drone_rows]
        # Displacement and velocity side by side (a new array: `state` is pymunk's buffer).
        motion = state - _at(self.state, rows)
        motion[..., 2:] = state[..., 2:]
        self.state[rows] = state  # landed drones sit still: zero velocity and no contacts
        _add_at(self.time_s, rows, cfg.dt_s)
        self._noise_left -= 1
        if self._noise_left <= 0:  # some world has used up its block of actuation noise
            for w in np.flatnonzero(self._noise_row - self._noise_first >= _NOISE_BLOCK).tolist():
                self._refill_noise(w)
            self._noise_left = self._noise_block_left()

        pos = state[..., :2]
        disp = motion[..., :2].copy() if self._wind_on else None
        motion *= motion
        # One product sums the squares of each pair into two contiguous rows, the distance's and
        # the speed's (each a sum of two squares and exact zeros: the same as adding the pair).
        norms = self._pair_sums @ motion.reshape(-1, 4).T
        np.sqrt(norms, out=norms)
        norms = norms.reshape(2, *motion.shape[:2])
        dist, speed = norms[0], norms[1]
        hovering = speed <= cfg.hover_speed_mps
        if self.any_landed:
            hovering &= flying
        self.hovering[rows] = hovering

        # Energy from the mean air velocity over the step.
        if self._wind_on:
            air = disp / cfg.dt_s - self.wind_mps()[rows][:, None, :]
            airspeed = np.sqrt(air[..., 0] * air[..., 0] + air[..., 1] * air[..., 1])
        else:
            airspeed = dist / cfg.dt_s
        energy = _interp(airspeed, self._power_v, self._power_w_dt)
        if self.any_landed:
            energy *= flying
        _add_at(self.energy_j, rows, energy)
        self.step_energy_j[rows] = energy
        _add_at(self.distance_m, rows, dist)
        self.step_distance_m[rows] = dist

        sensing = self._sense(rows, pos, hovering)
        self._find_neighbours(rows)
        self._steps_since_full_reset += 1
        if self._steps_since_full_reset < self._battery_safe_steps:  # no battery can be empty yet
            out_of_battery = None
        else:
            out_of_battery = self.energy_j[rows] >= self.usable_j
            if self.any_landed:
                out_of_battery &= flying
        if out_of_battery is not None and np.count_nonzero(out_of_battery):
            depleted = np.zeros_like(self.landed)
            depleted[rows] = out_of_battery
            self.depleted |= depleted
            self.land(depleted)
        self._update_spots(rows, dist)
        # Neither deadlocked nor idle: sensing, over a base or pad, or landed (a drone whose
        # battery ran out in this step sensed, if it did, before it landed: busy either way).
        at_spot = _at(self.at_spot, rows)
        busy = at_spot if sensing is None else sensing | at_spot
        if self.any_landed:
            busy = busy | _at(self.landed, rows)
        self.busy[rows] = busy

    def _apply_wind(self, worlds, h: float) -> None:
        cfg = self.config
        coef = drag_coefficient(self.preset)
        mean = np.asarray(cfg.wind_mps, dtype=np.float64)
        a = math.exp(-h / cfg.gust_tau_s)
        for w in worlds:
            if cfg.gust_std_mps > 0:
                # Ornstein-Uhlenbeck gust around the mean wind, seeded per world.
                self.gust[w] = a * self.gust[w] + cfg.gust_std_mps * math.sqrt(1 - a * a) \
                    * self._gust_rng[w].standard_normal(2)
            rel = mean + self.gust[w] - self.vel[w]
            speed = np.sqrt(rel[:, 0] * rel[:, 0] + rel[:, 1] * rel[:, 1])[:, None]
            force, buf = self._force_io.get(w) or self._new_force_io(w)
            force[self._drone_rows] = coef * speed * rel * (~self.landed[w])[:, None]
            pmb.set_space_bodies(self.spaces[w], pmb.BodyFields.FORCE, buf)

    def _new_force_io(self, w: int) -> tuple[np.ndarray, pmb.Buffer]:
        """World ``w``'s force array and the buffer that shares it with pymunk, made once (pymunk
        never frees a buffer's native arrays); control bodies' rows stay zero."""
        force = np.zeros_like(self._vel_out[w])
        buf = pmb.Buffer()
        buf.set_float_buf(force)
        self._force_io[w] = (force, buf)
        return force, buf

    def _sense(self, rows, pos: np.ndarray, hovering: np.ndarray) -> np.ndarray | None:
        """Accrue sensing for hovering drones inside a cell and record each drone's cell. Returns
        the ``(b, N)`` mask of the drones that sensed, None when none hovered."""
        nb, n = pos.shape[0], self.n
        self.any_hovering = bool(np.count_nonzero(hovering))
        if not self.any_hovering:  # nobody hovers: nobody senses
            self.cell_of[rows] = -1
            self.sensed_any = False
            return None
        cell = self._cell_index.locate(pos.reshape(-1, 2)).reshape(nb, n)
        cell = np.where(hovering, cell, -1)
        self.cell_of[rows] = cell
        sensing = cell >= 0
        self.sensed_any = bool(np.count_nonzero(sensing))
        if not self.sensed_any:
            return sensing
        world, drone = np.nonzero(sensing)
        m = self.mission.n_cells
        c = cell[sensing]  # in the order of nonzero's
        count = np.bincount(world * m + c, minlength=nb * m).reshape(nb, m)
        _add_at(self.sensing_s, rows, count * self._sense_step)
        by_drone = _at(self.sensing_by_drone_s, rows)  # the array itself for every world, a copy for some
        by_drone[world, drone, c] += self._sense_step
        if rows is not _EVERY:
            self.sensing_by_drone_s[rows] = by_drone
        return sensing

    def _find_neighbours(self, rows) -> None:
        """:attr:`neighbours` of the worlds ``rows`` after their step (the others' are kept)."""
        nb, n = self.neighbours, self.n
        if self._all_pairs is not None:  # every flying pair, from the pairs' coordinate differences
            pi, pj = self._all_pairs
            pos = _at(self.pos, rows)
            diff = pos[:, pi] - pos[:, pj]
            d = np.hypot(diff[..., 0], diff[..., 1])
            if rows is _EVERY and not self.any_landed:  # every pair of every world flies
                new = self._every_pair.with_distances(d.reshape(-1))
            else:
                flying = _at(self.flying, rows)
                both = flying[:, pi] & flying[:, pj]
                worlds = np.arange(self.b)[rows]
                index = (worlds[:, None] * len(pi) + np.arange(len(pi)))[both]
                new = self._every_pair.take(index, d[both])
        else:  # large swarms: a bucketed pair search over the flying drones of every world at once
            worlds = np.arange(self.b)[rows]
            flying = self.flying[worlds]
            w_idx, d_idx = np.nonzero(flying)
            w_of = worlds[w_idx]
            i, j, d = pairs_within(self.pos[w_of, d_idx], self._query_radius, group=w_of)
            new = Neighbours(w_of[i], d_idx[i], d_idx[j], d, n=n)
        if rows is not _EVERY and len(nb.world):  # (`worlds` is set on every path that gets here)
            keep_old = ~np.isin(nb.world, worlds)
            if keep_old.any():
                new = nb.take(keep_old).joined(new)
        self.neighbours = new

    def _spot_distance2(self, rows=_EVERY) -> np.ndarray:
        """``(b, N)`` squared distance from each drone of the worlds ``rows`` to the nearest base
        or its own start pad."""
        pos = _at(self.pos, rows)
        d = pos[..., None, :] - self._spots  # (b, N, bases + 1, 2)
        d *= d
        return (d[..., 0] + d[..., 1]).min(axis=2)

    def _update_spots(self, rows, moved: np.ndarray) -> None:
        """``at_spot`` and ``departed`` after the drones of ``rows`` moved by ``moved`` ``(b, N)``
        metres, and a check that every drone is still inside the arena. A distance changes by at
        most the displacement (triangle inequality), so while every drone's slack covers what it
        moved, neither flag can change (a landed drone does not move, and ``departed``, once set,
        stays), no drone can have reached the edge, and the distances are not computed."""
        if rows is _EVERY:
            slack = self._spot_slack
            slack -= moved
        else:
            slack = self._spot_slack[rows] - moved
            self._spot_slack[rows] = slack
        if np.count_nonzero(slack > 0.0) == slack.size:  # every drone still has slack
            return
        d2 = self._spot_distance2(rows)
        r2 = self._landing_r2
        self.at_spot[rows] = d2 <= r2
        self.departed[rows] |= (d2 > 4 * r2) & self.flying[rows]
        # The new slack: the distance to the landing radius and, for drones yet to depart, to
        # twice it, and to the arena's edge, less a margin for rounding.
        r = self.config.landing_radius_m
        d = np.sqrt(d2)
        new = np.where(self.departed[rows], np.abs(d - r), np.minimum(np.abs(d - r), np.abs(d - 2 * r)))
        edge = (self.arena_half - np.abs(_at(self.pos, rows) - self.arena_centre)).min(axis=-1)
        if float(edge.min()) < 0.0:
            self._left_arena(rows, edge)
        self._spot_slack[rows] = np.minimum(new, edge) - _SLACK_MARGIN_M

    def _left_arena(self, rows, edge: np.ndarray) -> None:
        """Raise ``RuntimeError`` for the first drone of the worlds ``rows`` outside the arena
        (``edge``: each drone's distance inside it, negative outside). The walls hold every
        setting the bounds admit in the tests; a drone outside means the physics was too coarse
        for what pushed it (a crowd, or an agile preset), and its metrics would be garbage."""
        k, i = np.argwhere(edge < 0.0)[0]
        w = int(np.arange(self.b)[rows][k])
        x, y = self.pos[w, i].tolist()
        xmin, ymin, xmax, ymax = self.mission.arena
        cfg = self.config
        raise RuntimeError(f"drone_{i} of world {w} left the arena through a wall at t = {show(self.time_s[w])} s: "
                           f"it is at ({show(x)}, {show(y)}) m, outside x in [{show(xmin)}, {show(xmax)}], "
                           f"y in [{show(ymin)}, {show(ymax)}]; a physics substep of "
                           f"{show(cfg.dt_s / cfg.substeps)} s (dt_s / substeps) is too long for how hard "
                           f"these drones push: raise substeps")

    # ------------------------------------------------------------------ pickling

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_io"] = [None] * self.b  # cffi buffers are rebuilt on demand
        state["_force_io"] = {}
        del state["pos"], state["vel"]  # views of `state`, made again on unpickling
        return state

    def __setstate__(self, state) -> None:
        self.__dict__.update(state)
        self.pos, self.vel = self.state[..., :2], self.state[..., 2:]


def _at(arr: np.ndarray, rows) -> np.ndarray:
    """``arr[rows]``; ``arr`` itself for :data:`_EVERY` (the same memory, without making a view)."""
    return arr if rows is _EVERY else arr[rows]


def _add_at(arr: np.ndarray, rows, value) -> None:
    """``arr[rows] += value``, in place (``rows``: :data:`_EVERY` or an index array of distinct worlds).
    A one-element array and a number: a scalar's addition (the same sum, without an array
    operation's cost)."""
    if rows is _EVERY:
        if arr.shape == (1,) and isinstance(value, (int, float)):
            arr[0] += value
        else:
            arr += value
    else:
        arr[rows] += value


def _as_slice(rows: np.ndarray):
    """``rows`` as a slice when evenly spaced (cheaper to index with), else as they are."""
    if len(rows) > 1:
        step = int(rows[1] - rows[0])
        if step > 0 and np.array_equal(rows, rows[0] + step * np.arange(len(rows))):
            return slice(int(rows[0]), int(rows[-1]) + 1, step)
    elif len(rows) == 1:
        return slice(int(rows[0]), int(rows[0]) + 1)
    return rows


class _SpaceIO:
    """Velocity writes and state reads of one world's space through pymunk.batch.

    Writes take ``velocities`` (a ``(rows, 2)`` view, shared with pymunk without copies); reads
    return ``(rows, 4)`` positions and velocities in pymunk's native body order. When pymunk's
    batch library is reachable the iterator calls are made directly with buffers kept from call to
    call (what ``pymunk.batch.set_space_bodies`` / ``get_space_bodies`` do, without rebuilding
    their arguments each time); otherwise the public functions are used. Same data either way.

    A world keeps one for its lifetime and :meth:`bind` s it to each new space: pymunk never frees
    a ``pymunk.batch.Buffer``'s native arrays, so buffers made per episode would leak.
    """

    def __init__(self, space: pymunk.Space, velocities: np.ndarray) -> None:
        self.out = pmb.Buffer()
        self.out.set_float_buf(velocities)
        self.inp = pmb.Buffer()
        pmb.get_space_bodies(space, _POS_VEL, self.inp)  # sizes the read buffer once
        self.bind(space)
        self._view = None
        if _FAST_IO and _CP_STEP is not None:
            ffi, lib = pmb.ffi, pmb.lib
            self._each = lib.cpSpaceEachBody
            self._setter = ffi.addressof(lib, "pmSpaceBodySetIteratorFuncBatched")
            self._getter = ffi.addressof(lib, "pmSpaceBodyGetIteratorFuncBatched")
            self._set = ffi.new("pmBatchedData *")
            self._set.fields = pmb.BodyFields.VELOCITY.value
            self._set.floatArray = self.out._float_arr
            self._set.intArray = self.out._int_arr
            self._get = ffi.new("pmBatchedData *")
            self._get.fields = _POS_VEL.value
            self._get.floatArray = self.inp._float_arr
            self._get.intArray = self.inp._int_arr
            arr = self.inp._float_arr
            self._view = np.frombuffer(ffi.buffer(arr.arr, 8 * arr.num), dtype=np.float64).reshape(-1, 4)

    def bind(self, space: pymunk.Space) -> None:
        """Serve ``space`` (a world's new space, with as many bodies as the last) from now on."""
        self.space = space
        self.handle = space._space if _CP_STEP is not None else space

    def advance(self, h: float, substeps: int) -> np.ndarray:
        """Write the velocities, step ``substeps`` times by ``h`` seconds, read the state."""
        if self._view is None:
            self.write()
            for _ in range(substeps):
                _wrapper_step(self.space, h)
            return self.read()
        each, handle, step = self._each, self.space._space, _CP_STEP
        out = self.out._float_arr
        out.num = 0
        each(handle, self._setter, self._set)
        out.num = out.max
        if substeps == 4:  # the default, unrolled
            step(handle, h)
            step(handle, h)
            step(handle, h)
            step(handle, h)
        else:
            for _ in range(substeps):
                step(handle, h)
        self.inp._float_arr.num = 0
        each(handle, self._getter, self._get)
        return self._view

    def write(self) -> None:
        if self._view is None:
            pmb.set_space_bodies(self.space, pmb.BodyFields.VELOCITY, self.out)
            return
        arr = self.out._float_arr
        arr.num = 0  # the setter reads from the start of the array
        self._each(self.space._space, self._setter, self._set)
        arr.num = arr.max

    def read(self) -> np.ndarray:
        if self._view is None:
            self.inp.clear()
            pmb.get_space_bodies(self.space, _POS_VEL, self.inp)
            return np.frombuffer(self.inp.float_buf(), dtype=np.float64).reshape(-1, 4)
        arr = self.inp._float_arr
        arr.num = 0
        self._each(self.space._space, self._getter, self._get)
        return self._view  # the same memory: the array never grows past its first size


def _wrapper_step(space: pymunk.Space, h: float) -> None:
    space.step(h)


try:  # NumPy's compiled interpolation, without np.interp's argument checks (the same function)
    from numpy._core.multiarray import interp as _interp
except ImportError:  # pragma: no cover - depends on the NumPy version
    _interp = np.interp

try:  # the batch library behind pymunk.batch (pymunk 7), for _SpaceIO's direct calls
    _FAST_IO = all(hasattr(pmb.lib, name) for name in ("cpSpaceEachBody", "pmSpaceBodySetIteratorFuncBatched",
                                                       "pmSpaceBodyGetIteratorFuncBatched"))
except AttributeError:  # pragma: no cover - depends on the pymunk build
    _FAST_IO = False

# A substep calls Chipmunk's cpSpaceStep directly when pymunk exposes it: Space.step's Python
# bookkeeping serves bodies added or removed inside callbacks, which this world never does, and
# costs as much as the physics of a small world. Elsewhere Space.step is used (same physics).
try:
    from pymunk._chipmunk_cffi import lib as _cp_lib

    _CP_STEP = _cp_lib.cpSpaceStep
except (ImportError, AttributeError):  # pragma: no cover - depends on the pymunk build
    _CP_STEP = None


class WorldView:
    """World ``b`` of a :class:`World`, with its arrays unbatched (read-only by convention)."""

    def __init__(self, world: World, b: int) -> None:
        self._w, self.b = world, b

    mission = property(lambda self: self._w.mission)
    preset = property(lambda self: self._w.preset)
    config = property(lambda self: self._w.config)
    n = property(lambda self: self._w.n)
    pads = property(lambda self: self._w.pads)
    time_s = property(lambda self: float(self._w.time_s[self.b]))

    def __getattr__(self, name: str):
        if name in _PER_WORLD:
            return getattr(self._w, name)[self.b]
        raise AttributeError(name)

    @property
    def battery_fraction(self) -> np.ndarray:
        return self._w.battery_fraction[self.b]

    def pairs_within(self, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pairs ``(i, j, d)`` of flying drones closer than ``radius`` (up to the search radius)."""
        return self._w.neighbours.within(radius, self.b)


_PER_WORLD = frozenset({"busy", "state", "pos", "vel", "landed", "flying", "was_flying", "landed_at_base", "depleted", "departed",
                        "hovering", "at_spot", "energy_j", "distance_m", "step_distance_m", "step_energy_j",
                        "sensing_s", "sensing_by_drone_s", "cell_of", "last_command", "gust"})
