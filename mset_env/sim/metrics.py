"""What a mission is scored on, read from the world's state: risk, encounters, separation, deadlock.

Risk (SPEC 3.5). Each step the distance a drone travels adds to its total distance (the world's) and,
when another flying drone is within ``risk_radius_m`` (centre to centre) or a wall or obstacle within
``wall_risk_m``, to its risk distance. A pair entering the risk radius is one event, classified when
it starts by :func:`classify_encounter` (``multi`` when a third drone is within the radius of both).
Pairs entering ``near_miss_m`` are near misses; the smallest distance between flying drones is the
minimum separation (from the world's pairs, :class:`~mset_env.sim.world.Neighbours`: in swarms above
``spatial.DENSE_LIMIT`` drones, where pairs come from the bucketed search, only pairs within the
search radius, ``max(risk, near-miss, neighbour radius)``, count: a large swarm whose drones never
come that close reports none).

Deadlock, from the state alone (the same rule for every policy, planned or learned): a flying drone
that is neither sensing nor at a base and has stayed within ``deadlock_distance_m`` of one point for
``deadlock_window_s`` is deadlocked; every further second counts into its ``deadlock_s`` until it moves
away, senses, reaches a base or lands.

Batched like the world: every array is ``(B, N, ...)``; :meth:`Metrics.update` accounts the worlds
that just stepped. NumPy only.
"""

from __future__ import annotations

import math

import numpy as np

from .geometry import distance_to_edges
from ..missions import Mission
from .report import RISK_TYPES, MissionReport, mismatch_pct, mismatch_rss, under_over_pct
from .spatial import expand_ranges
from .world import World, _add_at

__all__ = ["RISK_TYPES", "HEAD_ON_COS", "classify_encounter", "Metrics"]

# Headings within 30 degrees of opposite (and of the line joining the drones) count as head-on.
HEAD_ON_COS = math.cos(math.radians(30))


def classify_encounter(pos_a, pos_b, vel_a, vel_b, hover_a, hover_b, *, rule: str = "head-on",
                       head_on_cos: float = HEAD_ON_COS, parallel_needs_motion: bool = False) -> np.ndarray:
    """Type of the encounters of drone pairs ``(a, b)`` as they start: ``destination_occupied`` when
    exactly one of the two hovers (one waits or senses, the other arrives), ``parallel`` by
    ``rule``, else ``cross``. Headings are opposite when within ``acos(head_on_cos)`` of opposite.

    Rules for ``parallel``:

    - ``"head-on"`` (the metrics' risk events): opposite headings, ``a`` heading along the line to
      ``b``;
    - ``"opposing"`` (the scheduler's conflicts, as M-SET types them): opposite headings, whatever
      the line between the two: drones within the radius on opposite headings fly the same
      stretch both ways, so their paths overlap.

    ``parallel_needs_motion=True``: two hovering drones are never parallel. Arrays ``(P, 2)`` and
    ``(P,)``; returns ``(P,)`` strings."""
    if rule not in ("head-on", "opposing"):
        raise ValueError(f"unknown encounter rule {rule!r}; use 'head-on' or 'opposing'")
    pos_a, pos_b = np.atleast_2d(pos_a), np.atleast_2d(pos_b)
    vel_a, vel_b = np.atleast_2d(vel_a), np.atleast_2d(vel_b)
    hover_a, hover_b = np.atleast_1d(hover_a), np.atleast_1d(hover_b)
    sa = np.linalg.norm(vel_a, axis=1)
    sb = np.linalg.norm(vel_b, axis=1)
    line = pos_b - pos_a
    ln = np.linalg.norm(line, axis=1)
    moving = (sa > 0) & (sb > 0)
    if parallel_needs_motion:
        moving &= ~hover_a & ~hover_b
    with np.errstate(invalid="ignore", divide="ignore"):
        ua = vel_a / sa[:, None]
        ub = vel_b / sb[:, None]
        parallel = moving & (np.einsum("pk,pk->p", ua, ub) < -head_on_cos)
        if rule == "head-on":
            parallel &= (ln > 0) & (np.einsum("pk,pk->p", ua, line) / ln > head_on_cos)
    kind = np.where(parallel, "parallel", "cross").astype(object)
    kind[hover_a != hover_b] = "destination_occupied"
    return kind


class Metrics:
    """Risk, encounters, separation and deadlock of ``B`` worlds (see the module docstring)."""

    def __init__(self, world: World) -> None:
        self.world = world
        b, n = world.b, world.n
        cfg = world.config
        self._wall_free = world.arena_half - cfg.wall_risk_m
        self._deadlock_d2 = cfg.deadlock_distance_m ** 2
        self.risk_distance_m = np.zeros((b, n))
        self.step_risk_m = np.zeros((b, n))
        self.any_risk = False  # whether any drone of the last stepped worlds accrued risk
        self.risk_events = np.zeros((b, len(RISK_TYPES)), np.int64)
        self.near_misses = np.zeros(b, np.int64)
        self.min_separation_m = np.full(b, np.inf)
        self._deadlock_steps = np.zeros((b, n), np.int64)
        self._anchor = np.zeros((b, n, 2))
        self._still_steps = np.zeros((b, n), np.int64)
        # A drone idle this many steps in a row is deadlocked (window / control period, rounded).
        self._window_steps = max(1, int(round(cfg.deadlock_window_s / cfg.dt_s)))
        # Whether step_risk_m may hold something else than 0 (else clearing it again is skipped).
        self._step_risk_set = True
        # An upper bound of every drone's idle-step count (while at most the window, no drone is
        # deadlocked and the comparison is skipped).
        self._still_bound = 0
        # The pairs within the risk and near-miss radii after the last step, as sorted keys
        # (world * N + i) * N + j, i < j: a pair entering a radius is one event.
        self._risk_keys = np.empty(0, np.int64)
        self._near_keys = np.empty(0, np.int64)

    def reset(self, worlds) -> None:
        worlds = np.atleast_1d(np.asarray(worlds, dtype=np.int64))
        for arr in (self.risk_distance_m, self.step_risk_m, self.risk_events, self.near_misses,
                    self._deadlock_steps, self._still_steps):
            arr[worlds] = 0
        # The closest approach counts from the start: the drones hover there, in the air.
        self.min_separation_m[worlds] = self._closest(worlds)
        self._anchor[worlds] = self.world.pos[worlds]
        self._risk_keys = self._drop_worlds(self._risk_keys, worlds)
        self._near_keys = self._drop_worlds(self._near_keys, worlds)

    def _drop_worlds(self, keys: np.ndarray, worlds: np.ndarray) -> np.ndarray:
        if not len(keys):
            return keys
        if len(worlds) == self.world.b:
            return keys[:0]
        n = self.world.n
        return keys[~np.isin(keys // (n * n), worlds)]

    # ------------------------------------------------------------------ per step

    def update(self, rows) -> None:
        """Account the last step of the worlds ``rows`` (a slice or an index array)."""
        w = self.world
        every = isinstance(rows, slice) and rows == slice(None)  # the update covers every world
        risky = self._near_wall(w.pos[rows])
        closest = self._pair_update(rows, risky)
        if every:
            np.minimum(self.min_separation_m, closest, out=self.min_separation_m)
        else:
            self.min_separation_m[rows] = np.minimum(self.min_separation_m[rows], closest)
        if w.any_landed:
            risky &= w.was_flying[rows]
        self.any_risk = bool(np.count_nonzero(risky))
        if self.any_risk:
            step_risk = w.step_distance_m[rows] * risky
            _add_at(self.risk_distance_m, rows, step_risk)
            self.step_risk_m[rows] = step_risk
            self._step_risk_set = True
        elif self._step_risk_set:
            self.step_risk_m[rows] = 0.0
            self._step_risk_set = not every
        self._track_deadlock(rows, every)

    def _near_obstacle(self, pos: np.ndarray) -> np.ndarray:
        """``(b * N,)``: drones within ``wall_risk_m`` of an obstacle's edge."""
        w = self.world
        return distance_to_edges(pos.reshape(-1, 2), w.obstacle_edges) < w.config.wall_risk_m

    def _near_wall(self, pos: np.ndarray) -> np.ndarray:
        """``(b, N)``: drones within ``wall_risk_m`` of a wall or obstacle."""
        w = self.world
        near = np.logical_or.reduce(np.abs(pos - w.arena_centre) > self._wall_free, axis=-1)
        if w.obstacle_edges is not None:
            near |= self._near_obstacle(pos).reshape(near.shape)
        return near

    def _record(self, world_of: np.ndarray, a: np.ndarray, b: np.ndarray, multi: np.ndarray) -> None:
        w = self.world
        kinds = classify_encounter(w.pos[world_of, a], w.pos[world_of, b], w.vel[world_of, a],
                                   w.vel[world_of, b], w.hovering[world_of, a], w.hovering[world_of, b])
        kinds[multi] = "multi"
        for wo, kind in zip(world_of.tolist(), kinds):
            self.risk_events[wo, RISK_TYPES.index(kind)] += 1

    def _closest(self, worlds: np.ndarray) -> np.ndarray:
        """``(k,)`` the distance of the closest flying pair of each of the worlds ``worlds`` now
        (inf for none within the neighbour search)."""
        nb = self.world.neighbours
        local = nb.local_world(worlds, self.world.b)
        mine = local >= 0
        closest = np.full(len(worlds), np.inf)
        np.minimum.at(closest, local[mine], nb.d[mine])
        return closest

    def _pair_update(self, rows, risky: np.ndarray) -> np.ndarray:
        """Risk events and near misses from the world's pairs of the stepped worlds ``rows``.
        Returns the closest distance per stepped world and marks the risky drones in ``risky``
        (``(b, N)``)."""
        w, cfg, nb = self.world, self.world.config, self.world.neighbours
        n = w.n
        if isinstance(rows, slice):  # every world stepped: every pair is theirs
            stepped = None
            pw, pi, pj, pd, pk = nb.world, nb.i, nb.j, nb.d, nb.key
            lw = pw
            count = w.b
            first, second = nb.first, nb.second  # rows of the (b * N) drones
        else:
            local = nb.local_world(rows, w.b)
            mine = local >= 0
            pw, pi, pj, pd, pk = nb.world[mine], nb.i[mine], nb.j[mine], nb.d[mine], nb.key[mine]
            lw = local[mine]
            stepped, count = rows, len(rows)
            first = lw * n + pi
            second = first + (pj - pi)
        if count == 1:  # one world: its closest pair is the smallest distance
            closest = np.minimum.reduce(pd, initial=np.inf, keepdims=True)
        else:
            closest = np.full(count, np.inf)
            if len(pd):
                np.minimum.at(closest, lw, pd)
        r = pd < cfg.risk_radius_m
        keys = pk[r]  # sorted, as the pairs are
        if len(keys):
            risky.put(first[r], True)  # by flat index: row * N + drone
            risky.put(second[r], True)
        new, self._risk_keys = self._entered(self._risk_keys, keys, stepped)
        if len(new):
            world_of, rest = np.divmod(new, n * n)
            a, b = np.divmod(rest, n)
            self._record(world_of, a, b, _has_common_neighbour(world_of, a, b, pw[r], pi[r], pj[r], n))
        fresh, self._near_keys = self._entered(self._near_keys, pk[pd < cfg.near_miss_m], stepped)
        if len(fresh):
            np.add.at(self.near_misses, fresh // (n * n), 1)
        return closest

    def _entered(self, before: np.ndarray, now: np.ndarray, stepped) -> tuple[np.ndarray, np.ndarray]:
        """``(keys of now not in before, the keys to keep)``: ``before`` and ``now`` are sorted pair
        keys; ``now`` replaces the keys of the worlds ``stepped`` (None: of every world)."""
        if stepped is not None and len(before):
            n2 = self.world.n * self.world.n
            theirs = np.isin(before // n2, stepped)
            kept, before = before[~theirs], before[theirs]
        else:
            kept = None
        if not len(now):
            new = now
        elif not len(before):
            new = now
        else:
            at = before.searchsorted(now)
            np.minimum(at, len(before) - 1, out=at)
            new = now[before[at] != now]
        keep = now if kept is None or not len(kept) else np.union1d(kept, now)
        return new, keep

    def _track_deadlock(self, rows, every: bool) -> None:
        """Advance the idle clocks of the worlds ``rows`` (``every``: all of them)."""
        w = self.world
        pos = w.pos[rows]
        anchor = self._anchor[rows]  # a view for all worlds, a copy for some
        away = pos - anchor
        away *= away
        # Restart the clock of drones that moved on, sense, are at a base or have landed.
        restart = np.add.reduce(away, axis=-1) > self._deadlock_d2  # dx^2 + dy^2
        restart |= w.busy[rows]
        np.copyto(anchor, pos, where=restart[..., None])
        still = self._still_steps[rows]
        still += 1
        np.copyto(still, 0, where=restart)
        self._still_bound += 1
        if self._still_bound > self._window_steps:
            _add_at(self._deadlock_steps, rows, still > self._window_steps)  # the time beyond the window
            if every:
                self._still_bound = int(np.maximum.reduce(still, axis=None, initial=0))
        if not isinstance(rows, slice):
            self._anchor[rows], self._still_steps[rows] = anchor, still

    @property
    def deadlock_s(self) -> np.ndarray:
        """``(B, N)`` seconds each drone has spent deadlocked (see the module docstring)."""
        return self._deadlock_steps * self.world.config.dt_s

    # ------------------------------------------------------------------ the report

    def report(self, b: int, mission: Mission, names: list[str] | None = None) -> MissionReport:
        """The mission report of world ``b`` so far; ``mission`` gives its requirements."""
        w = self.world
        names = names or [f"drone_{i}" for i in range(w.n)]
        sensing = w.sensing_s[b] / mission.seconds_per_unit
        req = mission.requirements
        dist = float(w.distance_m[b].sum())
        risk = float(self.risk_distance_m[b].sum())
        under, over = under_over_pct(sensing, req)
        min_sep = float(self.min_separation_m[b])
        return MissionReport(
            mission=mission.name,
            n_drones=w.n,
            duration_s=round(float(w.time_s[b]), 9),
            energy_j=float(w.energy_j[b].sum()),
            energy_per_drone_j=w.energy_j[b].tolist(),
            distance_m=dist,
            distance_per_drone_m=w.distance_m[b].tolist(),
            risk_distance_m=risk,
            risk_ratio=risk / dist if dist > 0 else 0.0,
            risk_events={k: int(v) for k, v in zip(RISK_TYPES, self.risk_events[b])},
            contacts=int(w.contacts.drone_drone[b]),
            wall_contacts=int(w.contacts.drone_wall[b]),
            min_separation_m=None if math.isinf(min_sep) else min_sep,
            near_misses=int(self.near_misses[b]),
            deadlock_s=float(self.deadlock_s[b].sum()),
            sensing=sensing.tolist(),
            requirement=req.tolist(),
            mismatch_rss=mismatch_rss(sensing, req),
            mismatch_pct=mismatch_pct(sensing, req),
            under_pct=under,
            over_pct=over,
            completed=bool(w.landed_at_base[b].all()),
            landed_at_base=w.landed_at_base[b].tolist(),
            battery_depleted=[names[i] for i in np.flatnonzero(w.depleted[b])],
        )


def _has_common_neighbour(world_of, a, b, pw, pi, pj, n: int) -> np.ndarray:
    """For pairs ``(a, b)`` of worlds ``world_of``: is some third drone a neighbour of both, in the
    neighbour relation given by the pairs ``(pw, pi, pj)``? Vectorised over the neighbours of ``a``."""
    owner = np.concatenate([pw * n + pi, pw * n + pj])
    other = np.concatenate([pj, pi])
    order = np.argsort(owner, kind="stable")
    owner, other = owner[order], other[order]
    keys = np.sort(owner * n + other)
    first = world_of * n + a
    lo = np.searchsorted(owner, first, side="left")
    hi = np.searchsorted(owner, first, side="right")
    pair, c = expand_ranges(np.arange(len(a)), lo, hi, other)
    probe = (world_of[pair] * n + b[pair]) * n + c
    pos = np.minimum(np.searchsorted(keys, probe), len(keys) - 1)
    hit = (keys[pos] == probe) & (c != b[pair])
    out = np.zeros(len(a), bool)
    out[pair[hit]] = True
    return out
