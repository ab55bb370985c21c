"""Turning actions into velocity commands, and when a drone lands: the same for every action mode.

- Velocity actions (``(B, N, 2)`` in ``[-1, 1]``) are clipped, brought back onto the unit disc and
  scaled to the top speed (:func:`velocity_commands`).
- Waypoint actions (``(B, N)`` integers) pick a target: ``0`` hover where you are, ``k`` in ``1..M``
  the centre of cell ``k - 1``, ``M + 1`` your start pad; :class:`WaypointController` flies there at
  top speed and stops on it (:func:`approach_speed`).
- Landing (:func:`landing`), one rule for both modes: a drone lands when it hovers within
  ``landing_radius_m`` of a base or its own pad after having left it (moved more than twice that
  radius away). So "return and land" before take-off does not land: a drone that never left its
  pad is not back from anywhere.

- ``waypoint_control="safe"`` (:class:`WaypointController` with ``cell_bounds``, plus
  :func:`give_way`): drone ``i`` of ``N`` hovers in a cell at its own point, ``rho`` from the centre
  at the angle ``pi / 4 + 2 pi i / N`` (``rho`` 0.75 of the cell's smaller half-size; the centre for
  one drone), so drones sent to one cell do not fight over its centre; and in flight a drone gives
  way to higher-priority drones closer than :data:`GIVE_WAY_M`: it drops the part of its command
  towards them and turns it by 90 degrees (it slides past), and backs away inside
  :data:`KEEP_OUT_M`; inside :data:`KEEP_OUT_M` no drone, whatever its priority, flies towards
  another.

NumPy only; shapes carry the batch of worlds first.
"""

from __future__ import annotations


import numpy as np

__all__ = ["approach_speed", "velocity_commands", "WaypointController", "landing", "give_way", "hover_points",
           "GIVE_WAY_M", "KEEP_OUT_M"]

GIVE_WAY_M = 0.4  # a drone gives way to a higher-priority one closer than this
KEEP_OUT_M = 0.25  # ... backs away from it inside this (the risk radius), where no drone closes in


def approach_speed(dist: np.ndarray, max_speed: float, accel: float, dt: float) -> np.ndarray:
    """Speed towards a target ``dist`` metres away: top speed, then the speed that still stops in
    time braking at ``accel / 2``, then a proportional approach that never overshoots in one step."""
    return np.minimum(np.minimum(max_speed, np.sqrt(accel * dist)), dist * (0.5 / dt))


def velocity_commands(actions: np.ndarray, max_speed_mps: float) -> np.ndarray:
    """``(..., 2)`` finite actions -> ground velocities in m/s: each entry clipped to ``[-1, 1]``,
    vectors longer than 1 scaled back to length 1, times the top speed. A new array."""
    arr = np.minimum(np.maximum(actions, -1.0), 1.0, dtype=np.float64)
    norm2 = np.add.reduce(arr * arr, axis=-1)  # x^2 + y^2
    if np.count_nonzero(norm2 > 1.0):
        arr /= np.sqrt(np.maximum(norm2, 1.0))[..., None]
    arr *= max_speed_mps
    return arr


def landing(departed: np.ndarray, hovering: np.ndarray, at_spot: np.ndarray) -> np.ndarray:
    """The drones that land now: back over a base or their pad (``at_spot``), hovering, after
    having left it (``departed``). Shapes ``(B, N)``."""
    return departed & hovering & at_spot


def hover_points(cell_bounds: np.ndarray, n_drones: int) -> np.ndarray:
    """``(N, M, 2)`` where drone ``i`` hovers in cell ``c`` under ``waypoint_control="safe"``."""
    bounds = np.asarray(cell_bounds, dtype=np.float64)
    centre = (bounds[:, :2] + bounds[:, 2:]) / 2
    if n_drones == 1:
        return centre[None].copy()
    rho = 0.75 * ((bounds[:, 2:] - bounds[:, :2]) / 2).min(axis=1)
    angle = np.pi / 4 + 2 * np.pi * np.arange(n_drones) / n_drones
    unit = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    return centre[None] + unit[:, None, :] * rho[None, :, None]


def give_way(cmd: np.ndarray, pos: np.ndarray, priority: np.ndarray, world: np.ndarray, i: np.ndarray,
             j: np.ndarray, s_max: float) -> np.ndarray:
    """``(b, N, 2)`` commands after the give-way rule (module docstring) for the close pairs
    ``(world, i, j)`` of ``pos`` ``(b, N, 2)``; ``priority`` ``(b, N)`` ranks (higher goes first)."""
    if not len(i):
        return cmd
    out = cmd.copy()
    low_is_i = priority[world, i] < priority[world, j]
    low = np.where(low_is_i, i, j)
    high = np.where(low_is_i, j, i)
    rel = pos[world, high] - pos[world, low]  # from the drone that gives way to the other
    d = np.maximum(np.hypot(rel[:, 0], rel[:, 1]), 1e-9)
    u = rel / d[:, None]
    perp = np.stack([u[:, 1], -u[:, 0]], axis=1)  # a right turn
    toward = np.maximum(np.einsum("kc,kc->k", cmd[world, low], u), 0.0)
    back = s_max * np.clip((KEEP_OUT_M - d) / KEEP_OUT_M, 0.0, 1.0)
    np.add.at(out, (world, low), (perp - u) * toward[:, None] - u * back[:, None])
    # Inside the keep-out distance neither drone closes in (two passes settle drones with two
    # close neighbours); the floor is the same rule, whatever the priorities.
    near = d < KEEP_OUT_M
    if near.any():
        w2 = np.concatenate([world[near], world[near]])
        who = np.concatenate([low[near], high[near]])
        to_other = np.concatenate([u[near], -u[near]])
        count = np.maximum(_count_pairs(w2, who, out.shape[:2]), 1.0)[:, None]  # the same in both passes
        for _ in range(2):
            closing = np.maximum(np.einsum("kc,kc->k", out[w2, who], to_other), 0.0)
            np.add.at(out, (w2, who), -to_other * closing[:, None] / count)
    speed = np.hypot(out[..., 0], out[..., 1])
    over = speed > s_max
    if over.any():
        out[over] *= (s_max / speed[over])[:, None]
    return out


def _count_pairs(world: np.ndarray, drone: np.ndarray, shape) -> np.ndarray:
    """How many of the listed pairs each listed drone is in (so corrections add up to one)."""
    count = np.zeros(shape)
    np.add.at(count, (world, drone), 1.0)
    return count[world, drone]


class WaypointController:
    """The built-in controller of the waypoint mode for ``(B, N)`` drones.

    Args:
        cell_centres: ``(M, 2)`` targets of actions ``1..M``.
        pads: ``(N, 2)`` targets of action ``M + 1``.
        num_worlds: ``B``.
        max_speed_mps, accel_mps2, dt_s: the drone's top speed and acceleration limit, the control
            period.
        cell_bounds: ``(M, 4)`` cells for per-drone hover points (``waypoint_control="safe"``); None
            flies to the centres.
    """

    def __init__(self, cell_centres: np.ndarray, pads: np.ndarray, num_worlds: int, max_speed_mps: float,
                 accel_mps2: float, dt_s: float, cell_bounds: np.ndarray | None = None) -> None:
        self.cell_centres = np.asarray(cell_centres, dtype=np.float64)
        self.pads = np.asarray(pads, dtype=np.float64)
        self._points = None if cell_bounds is None else hover_points(cell_bounds, len(self.pads))
        self.max_speed_mps, self.accel_mps2, self.dt_s = max_speed_mps, accel_mps2, dt_s
        n = len(self.pads)
        self.waypoint = np.zeros((num_worlds, n), np.int64)
        self.hold = np.zeros((num_worlds, n, 2))
        # The targets of the waypoints and holds above, computed when they change (set, reset).
        self._targets = np.zeros((num_worlds, n, 2))

    @property
    def n_actions(self) -> int:
        return len(self.cell_centres) + 2

    def reset(self, worlds, pos: np.ndarray) -> None:
        """Worlds ``worlds`` start hovering where they are (``pos``: ``(len(worlds), N, 2)``)."""
        self.waypoint[worlds] = 0
        self.hold[worlds] = pos
        self._targets[worlds] = self._find_targets(worlds)

    def set(self, actions: np.ndarray, pos: np.ndarray, rows=slice(None)) -> None:
        """Take new waypoint actions (``(b, N)`` integers in ``0..M+1``) for the worlds ``rows``;
        a switch to "hover" holds the position the drone has now."""
        wp = self.waypoint[rows]
        start_hover = (actions == 0) & (wp != 0)
        hold = self.hold[rows]
        hold[start_hover] = pos[start_hover]
        self.hold[rows] = hold
        self.waypoint[rows] = actions
        self._targets[rows] = self._find_targets(rows)

    def targets(self, rows=slice(None)) -> np.ndarray:
        """``(b, N, 2)`` where the drones of the worlds ``rows`` fly to (a new array)."""
        return self._targets[rows].copy()

    def _find_targets(self, rows) -> np.ndarray:
        wp = self.waypoint[rows]
        m = len(self.cell_centres)
        targets = self.hold[rows].copy()
        cells = (wp >= 1) & (wp <= m)
        if self._points is None:
            targets[cells] = self.cell_centres[wp[cells] - 1]
        elif cells.any():
            drone = np.broadcast_to(np.arange(wp.shape[-1]), wp.shape)
            targets[cells] = self._points[drone[cells], wp[cells] - 1]
        home = wp == m + 1
        if home.any():
            targets[home] = np.broadcast_to(self.pads, targets.shape)[home]
        return targets

    def steer(self, pos: np.ndarray, rows=slice(None)) -> np.ndarray:
        """Velocity commands ``(b, N, 2)`` towards the targets: top speed, slowing to stop on them."""
        delta = self._targets[rows] - pos
        dist = np.hypot(delta[..., 0], delta[..., 1])
        v = approach_speed(dist, self.max_speed_mps, self.accel_mps2, self.dt_s)
        scale = np.divide(v, dist, out=np.zeros_like(dist), where=dist > 1e-9)
        return delta * scale[..., None]
