"""The sensing task on top of the world: what each drone observes, what it is rewarded, when the
episode ends. Functions on ``(B, N, ...)`` arrays (NumPy only), shared by every env adapter.

Observation of a drone (float32, the table of :class:`mset_env.envs.parallel.MsetParallelEnv`). Documented
saturations are part of the encoding: velocities (own and relative) beyond the scale are held at
+-1, the battery fraction at 0 once the usable battery is spent, sensed-so-far at 2 requirements.
Everything else lies in its bounds by construction (drones stay inside the walls, neighbours are
within ``neighbor_radius_m``); nothing is clipped afterwards.

Rewards (weights in :data:`DEFAULT_REWARD_WEIGHTS`). The team reward of a step is
``w_mismatch * (mismatch_before - mismatch_after) - w_energy * energy_j - w_risk * risk_distance_m
- w_contact * contacts``, summed over the swarm, with ``mismatch = sum_c |s_c - r_c| / sum r`` in
requirement units. The individual reward of a drone is its share: the improvement of the cells it
sensed in the step (a cell's improvement split equally among the drones that sensed it), its own
energy and risk distance, and its contacts (half of each drone-drone contact, all of a wall
contact), so the individual rewards of a step sum to the team reward.

The whole-mission task (``task="mission"``) adds, in the decision in which a drone's flight ends
(it lands, or its battery runs out), ``w_land`` if it landed at a base or its pad with battery
left, ``- w_stranded`` if its battery ran out (it is stranded where it came down), and, either way,
``- w_unmet * unmet``, ``unmet = sum_c max(r_c - s_c, 0) / sum r`` the fraction of the swarm's
requirement still unsensed when it ends (a drone that ends its flight early pays for what is left).
These terms go to the drone itself (individual rewards) or are summed into the team reward
(:func:`flight_end_reward`). The weights of both tasks live in :data:`DEFAULT_REWARD_WEIGHTS`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .world import World, _at

__all__ = ["DEFAULT_REWARD_WEIGHTS", "OWN", "NEIGHBOUR", "CELL", "ObservationLayout", "observation_bounds",
           "settings_bounds", "cells_observed", "cell_block", "waypoint_actions",
           "Observer", "mismatch", "unmet_fraction", "team_reward", "team_reward_of_sums", "individual_reward",
           "flight_end_reward",
           "episode_end"]

DEFAULT_REWARD_WEIGHTS = {"mismatch": 10.0, "energy": 1e-3, "risk": 1.0, "contact": 1.0,
                          # the whole-mission task's end-of-flight terms (unused by the sensing task)
                          "land": 1.0, "stranded": 5.0, "unmet": 5.0}
OWN = 11  # own-state entries before the per-cell blocks
NEIGHBOUR = 6  # entries per neighbour
CELL = 7  # entries per observed cell in the size-free observation
SENSED_CAP = 2.0  # sensed-so-far saturates at twice the requirement


def cells_observed(settings) -> int | None:
    """The cell slots of a size-free observation (``observation="local"``), None for the per-cell one."""
    return settings.n_cells_observed if settings.observation == "local" else None


def cell_block(n_cells: int, local_cells: int | None) -> int:
    """Entries of the cells' part of an observation."""
    return 2 * n_cells if local_cells is None else CELL * local_cells


def waypoint_actions(settings) -> int:
    """How many waypoint actions a drone has: hover, one per cell (per observed cell slot in the
    size-free observation), home."""
    local = cells_observed(settings)
    return (settings.mission.n_cells if local is None else local) + 2


def observation_bounds(n_cells: int, n_neighbors: int, local_cells: int | None = None,
                       sensed_cap: float = SENSED_CAP) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` float32 bounds of one drone's observation (``local_cells``: the slots of the
    size-free observation, None for the per-cell one; ``sensed_cap``: where sensed-so-far saturates)."""
    cells = cell_block(n_cells, local_cells)
    dim = OWN + cells + NEIGHBOUR * n_neighbors
    low = np.zeros(dim, np.float32)
    high = np.ones(dim, np.float32)
    low[0:6] = -1
    if local_cells is None:
        high[OWN + n_cells:OWN + 2 * n_cells] = sensed_cap
    else:
        for c in range(local_cells):
            low[OWN + CELL * c: OWN + CELL * c + 2] = -1  # the cell's centre relative to the drone
            high[OWN + CELL * c + 5] = sensed_cap
    nb = OWN + cells
    for k in range(n_neighbors):
        low[nb + NEIGHBOUR * k: nb + NEIGHBOUR * k + 4] = -1
    return low, high


def settings_bounds(settings) -> tuple[np.ndarray, np.ndarray]:
    """:func:`observation_bounds` of an env's settings."""
    return observation_bounds(settings.mission.n_cells, settings.n_neighbors, cells_observed(settings),
                              settings.sensed_cap)


@dataclass(frozen=True)
class ObservationLayout:
    """Turns observations back into SI quantities (the inverse of the observation table), so
    policies can run decentralised from their own observation."""

    centre: tuple[float, float]
    half: tuple[float, float]
    max_speed_mps: float
    n_cells: int
    n_neighbors: int
    neighbor_radius_m: float
    n_drones: int
    cells_observed: int | None = None  # the size-free observation's cell slots (None: one block per cell)

    def decode(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """``obs`` of shape ``(D,)`` or ``(..., D)`` -> position and velocity (m, m/s), vector to the
        pad (m), battery, time fraction, priority rank (1..N), at-base and landed flags,
        requirement (normalised), sensed fraction per cell, and neighbours: relative position
        (m), relative velocity (m/s), priority rank and presence (each ``(..., K)``). The size-free
        observation has, instead of the per-cell entries, each observed cell's centre relative to
        the drone (m), half-size (m), requirement left (normalised), sensed fraction and presence
        (``cell_position``, ``cell_half_size``, ``cell_left``, ``cell_sensed``, ``cell_present``)."""
        obs = np.asarray(obs, dtype=np.float64)
        centre, half = np.asarray(self.centre), np.asarray(self.half)
        m, k = self.n_cells, self.n_neighbors
        cells = cell_block(m, self.cells_observed)
        nb = obs[..., OWN + cells:].reshape(*obs.shape[:-1], k, NEIGHBOUR)
        own = {
            "position": obs[..., 0:2] * half + centre,
            "velocity": obs[..., 2:4] * self.max_speed_mps,
            "to_pad": obs[..., 4:6] * 2 * half,
            "battery": obs[..., 6],
            "time": obs[..., 7],
            "priority": obs[..., 8] * self.n_drones,
            "at_base": obs[..., 9] > 0.5,
            "landed": obs[..., 10] > 0.5,
            "neighbor_position": nb[..., 0:2] * self.neighbor_radius_m,
            "neighbor_velocity": nb[..., 2:4] * 2 * self.max_speed_mps,
            "neighbor_priority": nb[..., 4] * self.n_drones,
            "neighbor_present": nb[..., 5] > 0.5,
        }
        if self.cells_observed is None:
            own["requirement"] = obs[..., OWN:OWN + m]
            own["sensed"] = obs[..., OWN + m:OWN + 2 * m]
            return own
        block = obs[..., OWN:OWN + cells].reshape(*obs.shape[:-1], self.cells_observed, CELL)
        own["cell_position"] = block[..., 0:2] * 2 * half
        own["cell_half_size"] = block[..., 2:4] * half
        own["cell_left"] = block[..., 4]
        own["cell_sensed"] = block[..., 5]
        own["cell_present"] = block[..., 6] > 0.5
        return own


class _Grown:
    """The first ``count`` rows of one array ``make(length)``, made again (twice as long) when a
    count outgrows it: an array of the same values each step without making it each step."""

    def __init__(self, make, length: int) -> None:
        self.make, self.arr = make, make(length)

    def __call__(self, count: int) -> np.ndarray:
        if len(self.arr) < count:
            self.arr = self.make(max(count, 2 * len(self.arr)))
        return self.arr[:count]


def _ones_column(length: int) -> np.ndarray:
    return np.ones((length, 1))


class Observer:
    """Encodes the observations of the drones of a :class:`World` (see the module docstring)."""

    def __init__(self, world: World, n_neighbors: int, local_cells: int | None = None,
                 sensed_cap: float = SENSED_CAP) -> None:
        self.world = world
        self.sensed_cap = sensed_cap
        self.k = int(n_neighbors)
        self.m = world.mission.n_cells
        self.local = local_cells
        self.dim = OWN + cell_block(self.m, local_cells) + NEIGHBOUR * self.k
        if local_cells is not None:
            # The size-free observation: each drone's nearest cells, and which cell each slot is
            # (-1: no cell), as last observed, so that a waypoint action can name a slot.
            mission = world.mission
            self._cell_centres = mission.cell_centres
            self._cell_half = (mission.cell_sizes / 2) / world.arena_half  # (M, 2) in [0, 1]
            self._slots_shown = min(local_cells, self.m)
            self.slots = np.full((world.b, world.n, local_cells), -1, np.int64)
        p, cfg = world.preset, world.config
        self._inv_half = 1.0 / world.arena_half
        self._centre_scaled = world.arena_centre * self._inv_half
        self._inv_size = 1.0 / (2 * world.arena_half)
        self._pads_scaled = world.pads * self._inv_size
        self._inv_speed = 1.0 / p.max_speed_mps
        self._affine = np.zeros((4, 6))  # (x, y, vx, vy) -> position, velocity, vector to the pad
        self._affine[0, 0], self._affine[1, 1] = self._inv_half
        self._affine[2, 2] = self._affine[3, 3] = self._inv_speed
        self._affine[0, 4], self._affine[1, 5] = -self._inv_size
        offset = np.zeros((world.n, 6))
        offset[:, 0:2] = -self._centre_scaled
        offset[:, 4:6] = self._pads_scaled
        self._offset = np.broadcast_to(offset, (world.b, world.n, 6)).copy()  # every world's, for whole-array sums
        self._radius = cfg.neighbor_radius_m
        # Relative (x, y, vx, vy) of a neighbour -> observation entries.
        self._neighbour_scale = np.array([1 / self._radius, 1 / self._radius,
                                          0.5 * self._inv_speed, 0.5 * self._inv_speed])
        # np.arange(count) and (count, 1) ones (the neighbour flag), made once for the counts asked.
        self._drone_index = _Grown(np.arange, 2 * world.b * world.n)
        self._ones = _Grown(_ones_column, 2 * world.b * world.n)

    def layout(self) -> ObservationLayout:
        w = self.world
        return ObservationLayout(centre=tuple(w.arena_centre.tolist()), half=tuple(w.arena_half.tolist()),
                                 max_speed_mps=w.preset.max_speed_mps, n_cells=self.m, n_neighbors=self.k,
                                 neighbor_radius_m=self._radius, n_drones=w.n, cells_observed=self.local)

    def observe(self, rows, time_fraction: np.ndarray, priority_norm: np.ndarray, req_norm: np.ndarray,
                inv_req_s: np.ndarray) -> np.ndarray:
        """``(b, N, D)`` float32 observations of the worlds ``rows``.

        Args:
            time_fraction: ``(b,)`` decisions taken / ``max_cycles``.
            priority_norm: ``(b, N)`` priority rank / N.
            req_norm: ``(b, M)`` requirement / largest requirement.
            inv_req_s: ``(b, M)`` 1 / required seconds.
        """
        w, m = self.world, self.m
        state = _at(w.state, rows)
        nb, n = len(state), w.n
        obs = np.zeros((nb, n, self.dim), np.float32)  # float64 values are rounded once, on writing
        # Entries 0..5 are affine in (x, y, vx, vy): each is one product (the other terms are
        # exact zeros, so the result does not depend on how the product is summed) plus an offset.
        own = state @ self._affine
        own += _at(self._offset, rows)
        # Saturates the velocities; positions and vectors to the pad lie within +-1 already (the
        # drones are inside the walls), so the same bounds leave them as they are.
        np.maximum(own, -1.0, out=own)
        np.minimum(own, 1.0, out=own)
        obs[..., 0:6] = own
        obs[..., 6] = _at(w.battery_fraction, rows)
        obs[..., 7] = time_fraction[:, None]
        obs[..., 8] = priority_norm
        obs[..., 9] = _at(w.at_spot, rows)
        if w.any_landed:  # else every entry stays 0
            obs[..., 10] = _at(w.landed, rows)
        sensed = np.minimum(_at(w.sensing_s, rows) * inv_req_s, self.sensed_cap)
        if self.local is None:
            obs[..., OWN:OWN + m] = req_norm[:, None, :]
            obs[..., OWN + m:OWN + 2 * m] = sensed[:, None, :]
        else:
            self._nearest_cells(rows, state, req_norm, sensed, obs[..., OWN:OWN + CELL * self.local])
        if self.k and n > 1:
            self._neighbours(rows, state, priority_norm, obs[..., OWN + cell_block(m, self.local):])
        return obs

    def _nearest_cells(self, rows, state: np.ndarray, req_norm: np.ndarray, sensed: np.ndarray,
                       out: np.ndarray) -> None:
        """Fill ``out`` (``(b, N, C K_c)``) with each drone's nearest cells, nearest first (ties by
        cell index): centre relative to the drone (over the arena's size), half-size (over the
        arena's half-size), requirement left (``req_norm * max(1 - sensed, 0)``: the unsensed
        requirement over the largest), sensed fraction, 1; and record which cell each slot shows."""
        nb, n = state.shape[0], state.shape[1]
        kc = self._slots_shown
        rel = self._cell_centres[None, None, :, :] - state[:, :, None, 0:2]  # (b, N, M, 2)
        order = np.argsort(np.add.reduce(rel * rel, axis=-1), axis=-1, kind="stable")[..., :kc]
        block = out.reshape(nb, n, self.local, CELL)
        block[..., :kc, 0:2] = np.take_along_axis(rel, order[..., None], axis=2) * self._inv_size
        block[..., :kc, 2:4] = self._cell_half[order]
        left = req_norm * np.maximum(1.0 - sensed, 0.0)  # (b, M)
        block[..., :kc, 4] = np.take_along_axis(np.broadcast_to(left[:, None, :], order.shape[:2] + left.shape[1:]),
                                                order, axis=2)
        block[..., :kc, 5] = np.take_along_axis(np.broadcast_to(sensed[:, None, :], order.shape[:2] + sensed.shape[1:]),
                                                order, axis=2)
        block[..., :kc, 6] = 1.0
        self.slots[rows, :, :kc] = order

    def waypoints(self, actions: np.ndarray, rows) -> np.ndarray:
        """Size-free waypoint actions (``0`` hover, ``k`` in ``1..K_c`` the cell in slot ``k - 1`` of
        the drone's last observation, ``K_c + 1`` home) of the worlds ``rows`` as the mission's
        (``0``, cell ``c`` as ``c + 1``, home ``M + 1``); a slot that shows no cell (fewer cells
        than slots) is "hover"."""
        kc = self.local
        slots = _at(self.slots, rows)
        picked = np.take_along_axis(slots, np.clip(actions - 1, 0, kc - 1)[..., None], axis=-1)[..., 0]
        out = np.where((actions >= 1) & (actions <= kc) & (picked >= 0), picked + 1, 0)
        out[actions == kc + 1] = self.m + 1
        return out

    def _neighbours(self, rows, state: np.ndarray, priority_norm: np.ndarray, out: np.ndarray) -> None:
        """Fill ``out`` (``(b, N, 6K)``) with the K nearest flying neighbours of each drone."""
        w = self.world
        nb, n, k = out.shape[0], w.n, self.k
        block = out.reshape(nb, n, k, NEIGHBOUR)
        neighbours = w.neighbours
        keep = neighbours.d < self._radius
        if isinstance(rows, slice):  # every world: the pairs' drones are the rows
            first, second = neighbours.first, neighbours.second
        else:
            lw = neighbours.local_world(rows, w.b)
            keep &= lw >= 0
            first = lw * n + neighbours.i
            second = lw * n + neighbours.j
        count = np.count_nonzero(keep)
        if not count:  # nobody has a neighbour in range
            return
        pd = neighbours.d
        if count < len(pd):  # (else every pair is in range)
            first, second, pd = first[keep], second[keep], pd[keep]
        # Each pair once from either drone: sorted by the owner, then the distance, then the other.
        owner = np.concatenate((first, second))
        other = np.concatenate((second, first))
        idx = np.lexsort((other, np.concatenate((pd, pd)), owner))
        owner, other = owner[idx], other[idx]
        start = owner.searchsorted(self._drone_index(nb * n))
        slot = self._drone_index(len(owner)) - start[owner]  # rank among the owner's neighbours
        if k < n - 1:  # a drone may have more neighbours than slots: the nearest K fill them
            use = slot < k
            owner, other, slot = owner[use], other[use], slot[use]
        flat_state = state.reshape(nb * n, 4)
        flat = block.reshape(nb * n, k, NEIGHBOUR)
        rel = (flat_state[other] - flat_state[owner]) * self._neighbour_scale
        np.minimum(np.maximum(rel, -1.0, out=rel), 1.0, out=rel)  # neighbours are within range
        # Each slot's six entries in one write: the relative state, the priority, the flag.
        flat[owner, slot] = np.concatenate((rel, priority_norm.reshape(-1, 1)[other], self._ones(len(owner))), axis=1)


def mismatch(sensed_units: np.ndarray, requirements: np.ndarray, req_total: np.ndarray) -> np.ndarray:
    """``(b,)`` M-SET's mismatch ``sum |s - r| / sum r`` (requirement units; ``sum s`` when the
    requirements are all zero) from ``(b, M)`` sensing and requirements."""
    diff = np.abs(sensed_units - requirements).sum(axis=1)
    if (req_total > 0).all():
        return diff / req_total
    return np.where(req_total > 0, diff / np.where(req_total > 0, req_total, 1.0), sensed_units.sum(axis=1))


def unmet_fraction(sensed_units: np.ndarray, requirements: np.ndarray, req_total: np.ndarray) -> np.ndarray:
    """``(b,)`` the fraction of the requirement not sensed yet, ``sum max(r - s, 0) / sum r`` (0 when
    nothing is required)."""
    short = np.maximum(requirements - sensed_units, 0.0).sum(axis=1)
    return np.where(req_total > 0, short / np.where(req_total > 0, req_total, 1.0), 0.0)


def flight_end_reward(weights: dict, home: np.ndarray, stranded: np.ndarray, unmet: np.ndarray) -> np.ndarray:
    """``(b, N)`` the whole-mission task's terms for the drones whose flight ended in a decision:
    ``home`` ``(b, N)`` landed at a base or pad with battery left, ``stranded`` ``(b, N)`` battery
    out, ``unmet`` ``(b,)`` the swarm's unsensed fraction then."""
    ended = home | stranded
    return (weights["land"] * home - weights["stranded"] * stranded
            - weights["unmet"] * unmet[:, None] * ended)


def team_reward(weights: dict, improvement: np.ndarray, energy_j: np.ndarray, risk_m: np.ndarray,
                contacts: np.ndarray) -> np.ndarray:
    """``(b,)`` team reward of a step from the mismatch improvement ``(b,)``, the drones' energy
    and risk distance ``(b, N)`` (None: no risk in the step) and the contacts that started ``(b,)``."""
    return team_reward_of_sums(weights, improvement, np.add.reduce(energy_j, axis=1),
                               None if risk_m is None else np.add.reduce(risk_m, axis=1), contacts)


def team_reward_of_sums(weights: dict, improvement, energy_j, risk_m, contacts):
    """:func:`team_reward` from the swarm's sums: energy ``(b,)``, risk distance ``(b,)`` (None: no
    risk)."""
    reward = weights["mismatch"] * improvement - weights["energy"] * energy_j
    # Subtracting +0.0 leaves every number as it is (-0.0 included), so a term that is a plain
    # +0.0 is not subtracted: no risk (None), or no contact (the count 0 times a weight >= 0).
    if risk_m is not None:
        reward = reward - weights["risk"] * risk_m
    contact = weights["contact"] * contacts
    if not (isinstance(contact, float) and contact == 0.0 and math.copysign(1.0, contact) > 0):
        reward = reward - contact
    return reward


def individual_reward(weights: dict, cell_gain: np.ndarray, cell_of: np.ndarray, energy_j: np.ndarray,
                      risk_m: np.ndarray, contact_share: np.ndarray) -> np.ndarray:
    """``(b, N)`` each drone's share of the team reward.

    Args:
        cell_gain: ``(b, M)`` mismatch improvement of each cell in the step.
        cell_of: ``(b, N)`` the cell each drone sensed (-1 for none).
        contact_share: ``(b, N)`` half a count per drone-drone contact, one per wall contact.
    """
    sensed = cell_of >= 0
    world = np.broadcast_to(np.arange(len(cell_of))[:, None], cell_of.shape)
    count = np.zeros_like(cell_gain)
    np.add.at(count, (world[sensed], cell_of[sensed]), 1.0)
    credit = np.zeros(cell_of.shape)
    c = np.where(sensed, cell_of, 0)
    gain = np.take_along_axis(cell_gain, c, axis=1) / np.maximum(np.take_along_axis(count, c, axis=1), 1.0)
    credit[sensed] = gain[sensed]
    return (weights["mismatch"] * credit - weights["energy"] * energy_j - weights["risk"] * risk_m
            - weights["contact"] * contact_share)


def episode_end(all_landed: np.ndarray, cycles: np.ndarray, max_cycles: int) -> tuple[np.ndarray, np.ndarray]:
    """``(terminated, truncated)`` per world: terminated when every drone has landed, truncated
    after ``max_cycles`` decisions otherwise."""
    at_limit = cycles >= max_cycles
    if not np.count_nonzero(at_limit):  # no world at the limit: none truncated
        return all_landed, at_limit
    return all_landed, at_limit & ~all_landed
