"""The episode rules of a vector env over :class:`~.core.SwarmCore`: seeding, partial resets and
Gymnasium's three autoreset modes, in one place for every vector adapter.

A :class:`Batch` owns ``B`` worlds of one env's settings. ``reset`` and ``step`` return arrays
only; the adapters (:mod:`.vector`, :mod:`.central`) turn them into their spaces and infos. NumPy
only, like the core.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .core import EnvSettings, SwarmCore, env_and_drone
from .report import MissionReport

__all__ = ["AUTORESET_MODES", "Batch", "BatchStep"]

# Gymnasium's AutoresetMode values (the enum's .value), the first the default.
AUTORESET_MODES = ("NextStep", "SameStep", "Disabled")


@dataclass
class BatchStep:
    """What one step of a :class:`Batch` returns.

    ``obs`` are the observations the step returns (an autoreset world's first one). ``stepped``
    is the mask of the worlds that took their actions (under NEXT_STEP the others started a new
    episode instead; their rewards and costs are zero). ``ended`` are the worlds whose episode
    ended in this step (``terminated | truncated``), ``reports`` their final reports, and, under
    SAME_STEP, ``final_obs`` their last observations ``(len(ended worlds), N, D)`` (the worlds have
    already started their next episode).
    """

    obs: np.ndarray
    rewards: np.ndarray
    team: np.ndarray
    costs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    stepped: np.ndarray
    ended: np.ndarray
    restarted: np.ndarray
    reports: dict[int, MissionReport] = field(default_factory=dict)
    final_obs: np.ndarray | None = None


class Batch:
    """``B`` worlds with a vector env's episode rules.

    - ``reset(seed=s)`` seeds world ``i`` with ``s + i`` (a list: one seed per world; None
      continues each world's generator, or draws fresh entropy the first time);
      ``options={"reset_mask": mask}`` resets only the worlds in ``mask``.
    - ``"NextStep"`` (default): the step after world ``i``'s episode ended resets it (no seed: its
      generator continues), ignores its actions and returns its first observation with zero
      rewards and False flags.
    - ``"SameStep"``: a world whose episode ends resets in the same step; the step returns its
      first observation, and its last one in ``final_obs``.
    - ``"Disabled"``: worlds never reset by themselves; stepping a world whose episode ended
      raises until it is reset (``reset(options={"reset_mask": ended})``).
    """

    def __init__(self, settings: EnvSettings, num_envs: int, autoreset_mode: str = "NextStep",
                 label: Callable[[int, int], str] = env_and_drone) -> None:
        if autoreset_mode not in AUTORESET_MODES:
            raise ValueError(f"autoreset_mode must be one of {AUTORESET_MODES} (Gymnasium's AutoresetMode), "
                             f"got {autoreset_mode!r}")
        self.core = SwarmCore(settings, num_envs, label=label)
        self.autoreset_mode = autoreset_mode
        self.num_envs = self.core.b
        self.ended = np.zeros(self.num_envs, bool)  # the worlds whose episode ended at the last step

    def reset(self, seed=None, options: dict | None = None) -> np.ndarray:
        """Reset every world (or those of ``options["reset_mask"]``); returns the ``(B,)`` mask of
        the worlds reset."""
        mask = self.core.reset_batch(seed, options)
        self.ended[mask] = False
        return mask

    def active(self) -> np.ndarray:
        """``(B,)`` the worlds whose actions the next step takes (their actions are checked)."""
        if not self.core.started.all():
            raise RuntimeError("call reset() before step()")
        if self.autoreset_mode == "Disabled" and self.ended.any():
            w = int(np.flatnonzero(self.ended)[0])
            raise RuntimeError(f"env {w}'s episode is over and autoreset_mode is Disabled: reset it first, "
                               f"e.g. reset(options={{'reset_mask': terminations | truncations}})")
        return ~self.ended if self.autoreset_mode == "NextStep" else self.core._all_active

    def step(self, actions: np.ndarray, active: np.ndarray) -> BatchStep:
        """One decision of the ``active`` worlds (see :meth:`active`) with checked ``actions``."""
        core = self.core
        resetting = ~active
        rewards, team, costs, terminated, truncated = core.step(actions, active)
        if np.count_nonzero(resetting):
            worlds = np.flatnonzero(resetting)
            core.reset(worlds, [None] * len(worlds))
        ended = terminated | truncated
        reports: dict[int, MissionReport] = {}
        final_obs = None
        if np.count_nonzero(ended):
            worlds = np.flatnonzero(ended)
            core.finish(worlds)
            reports = {w: core.final_reports[w] for w in worlds.tolist()}
            if self.autoreset_mode == "SameStep":
                final_obs = core.observe(worlds)
                core.reset(worlds, [None] * len(worlds))
        same_step = self.autoreset_mode == "SameStep"
        self.ended = np.zeros(self.num_envs, bool) if same_step else ended
        restarted = resetting | ended if same_step else resetting
        return BatchStep(core.observe(), rewards, team, costs, terminated, truncated, active.copy(), ended,
                         restarted, reports, final_obs)
