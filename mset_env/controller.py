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

NumPy only; shapes carry the batch of worlds first.
"""

from __future__ import annotations

import numpy as np

__all__ = ["approach_speed", "velocity_commands", "WaypointController", "landing"]


def approach_speed(dist: np.ndarray, max_speed: float, accel: float, dt: float) -> np.ndarray:
    """Speed towards a target ``dist`` metres away: top speed, then the speed that still stops in
    time braking at ``accel / 2``, then a proportional approach that never overshoots in one step."""
    return np.minimum(np.minimum(max_speed, np.sqrt(accel * dist)), dist * (0.5 / dt))


def velocity_commands(actions: np.ndarray, max_speed_mps: float) -> np.ndarray:
    """``(..., 2)`` finite actions -> ground velocities in m/s: each entry clipped to ``[-1, 1]``,
    vectors longer than 1 scaled back to length 1, times the top speed. A new array."""
    arr = np.minimum(np.maximum(actions, -1.0), 1.0, dtype=np.float64)
    norm2 = arr[..., 0] * arr[..., 0] + arr[..., 1] * arr[..., 1]
    if np.count_nonzero(norm2 > 1.0):
        arr /= np.sqrt(np.maximum(norm2, 1.0))[..., None]
    arr *= max_speed_mps
    return arr


def landing(departed: np.ndarray, hovering: np.ndarray, at_spot: np.ndarray) -> np.ndarray:
    """The drones that land now: back over a base or their pad (``at_spot``), hovering, after
    having left it (``departed``). Shapes ``(B, N)``."""
    return departed & hovering & at_spot


class WaypointController:
    """The built-in controller of the waypoint mode for ``(B, N)`` drones.

    Args:
        cell_centres: ``(M, 2)`` targets of actions ``1..M``.
        pads: ``(N, 2)`` targets of action ``M + 1``.
        num_worlds: ``B``.
        max_speed_mps, accel_mps2, dt_s: the drone's top speed and acceleration limit, the control
            period.
    """

    def __init__(self, cell_centres: np.ndarray, pads: np.ndarray, num_worlds: int, max_speed_mps: float,
                 accel_mps2: float, dt_s: float) -> None:
        self.cell_centres = np.asarray(cell_centres, dtype=np.float64)
        self.pads = np.asarray(pads, dtype=np.float64)
        self.max_speed_mps, self.accel_mps2, self.dt_s = max_speed_mps, accel_mps2, dt_s
        n = len(self.pads)
        self.waypoint = np.zeros((num_worlds, n), np.int64)
        self.hold = np.zeros((num_worlds, n, 2))

    @property
    def n_actions(self) -> int:
        return len(self.cell_centres) + 2

    def reset(self, worlds, pos: np.ndarray) -> None:
        """Worlds ``worlds`` start hovering where they are (``pos``: ``(len(worlds), N, 2)``)."""
        self.waypoint[worlds] = 0
        self.hold[worlds] = pos

    def set(self, actions: np.ndarray, pos: np.ndarray, rows=slice(None)) -> None:
        """Take new waypoint actions (``(b, N)`` integers in ``0..M+1``) for the worlds ``rows``;
        a switch to "hover" holds the position the drone has now."""
        wp = self.waypoint[rows]
        start_hover = (actions == 0) & (wp != 0)
        hold = self.hold[rows]
        hold[start_hover] = pos[start_hover]
        self.hold[rows] = hold
        self.waypoint[rows] = actions

    def targets(self, rows=slice(None)) -> np.ndarray:
        wp = self.waypoint[rows]
        m = len(self.cell_centres)
        targets = self.hold[rows].copy()
        cells = (wp >= 1) & (wp <= m)
        targets[cells] = self.cell_centres[wp[cells] - 1]
        home = wp == m + 1
        if home.any():
            targets[home] = np.broadcast_to(self.pads, targets.shape)[home]
        return targets

    def steer(self, pos: np.ndarray, rows=slice(None)) -> np.ndarray:
        """Velocity commands ``(b, N, 2)`` towards the targets: top speed, slowing to stop on them."""
        delta = self.targets(rows) - pos
        dist = np.hypot(delta[..., 0], delta[..., 1])
        v = approach_speed(dist, self.max_speed_mps, self.accel_mps2, self.dt_s)
        scale = np.divide(v, dist, out=np.zeros_like(dist), where=dist > 1e-9)
        return delta * scale[..., None]
