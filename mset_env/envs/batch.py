"""The episode rules of a vector env: seeding, partial resets and Gymnasium's three autoreset
modes, written once for every vector adapter, over the worlds of one process (:class:`Batch`)
or of several (:class:`~.workers.ShardedBatch`, same interface, same numbers;
:func:`~.workers.make_batch` chooses).

The adapters (:mod:`.vector`, :mod:`.central`) talk to a batch only: ``reset``, ``active``,
``step`` (a :class:`BatchStep` of arrays), ``state``, ``report``, ``frame``. NumPy only, like the
core.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..sim.actions import ActionCheck
from ..sim.core import EnvSettings, SwarmCore, check_seed, env_and_drone
from ..sim.report import MissionReport

__all__ = ["AUTORESET_MODES", "Batch", "BatchStep", "Closable", "EpisodeRules", "world_seeds", "reset_mask"]

# Gymnasium's AutoresetMode values (the enum's .value), the first the default.
AUTORESET_MODES = ("NextStep", "SameStep", "Disabled")


def world_seeds(seed, b: int) -> list[int | None]:
    """A vector env's ``reset(seed=...)`` as one seed per world: ``seed + i`` for an integer,
    the list's entries for a list of ``b``, None for each world for None (continue)."""
    if seed is None or isinstance(seed, (int, np.integer)):
        first = check_seed(seed)
        return [None] * b if first is None else [first + i for i in range(b)]
    seeds = [check_seed(s) for s in seed]
    if len(seeds) != b:
        raise ValueError(f"{len(seeds)} seeds for {b} envs")
    return seeds


def reset_mask(options: dict | None, b: int) -> np.ndarray:
    """The ``(b,)`` mask of the worlds ``reset(options=...)`` resets (``options["reset_mask"]``,
    or every world)."""
    if options and "reset_mask" in options:
        mask = np.asarray(options["reset_mask"])
        if mask.shape != (b,) or mask.dtype != bool:
            raise ValueError(f"reset_mask must be a bool array of shape ({b},), got {mask.dtype} {mask.shape}")
        return mask.copy()
    return np.ones(b, bool)


@dataclass
class BatchStep:
    """What one step of a batch returns.

    ``obs`` are the observations the step returns (an autoreset world's first one). ``stepped``
    is the mask of the worlds that took their actions (under NEXT_STEP the others started a new
    episode instead; their rewards and costs are zero). ``ended`` are the worlds whose episode
    ended in this step (``terminated | truncated``), ``reports`` their final reports,
    ``restarted`` the worlds whose ``obs`` is a new episode's first, and, under SAME_STEP,
    ``final_obs`` the ended worlds' last observations ``(len(reports), N, D)`` in the order of
    ``reports`` (the worlds have already started their next episode).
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


def check_autoreset_mode(mode: str) -> str:
    if mode not in AUTORESET_MODES:
        raise ValueError(f"autoreset_mode must be one of {AUTORESET_MODES} (Gymnasium's AutoresetMode), got {mode!r}")
    return mode


class EpisodeRules:
    """The autoreset rules over the ``(B,)`` mask of the worlds whose episode ended at the last
    step: which worlds take their actions next (:meth:`active`)."""

    def __init__(self, num_envs: int, autoreset_mode: str) -> None:
        self.autoreset_mode = check_autoreset_mode(autoreset_mode)
        self.ended = np.zeros(num_envs, bool)
        self._every = np.ones(num_envs, bool)
        self._every.setflags(write=False)

    def active(self, started: bool) -> np.ndarray:
        if not started:
            raise RuntimeError("call reset() before step()")
        if self.autoreset_mode == "Disabled" and self.ended.any():
            w = int(np.flatnonzero(self.ended)[0])
            raise RuntimeError(f"env {w}'s episode is over and autoreset_mode is Disabled: reset it first, "
                               f"e.g. reset(options={{'reset_mask': terminations | truncations}})")
        return ~self.ended if self.autoreset_mode == "NextStep" else self._every

    def after_step(self, ended: np.ndarray) -> None:
        self.ended = np.zeros_like(ended) if self.autoreset_mode == "SameStep" else ended.copy()


class Closable:
    """A batch's closed state, one rule for both kinds of batch: once closed, stepping, resetting
    and observing raise, with the reason when there is one."""

    _closed = False
    _closed_why = ""

    def _check_open(self) -> None:
        if self._closed:
            why = f" ({self._closed_why})" if self._closed_why else ""
            raise RuntimeError(f"the vector env is closed{why}")


class Batch(Closable):
    """``B`` worlds of one env's settings in this process, with a vector env's episode rules.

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

    With ``render=True`` the batch keeps every world's trail for :meth:`frame`.
    """

    def __init__(self, settings: EnvSettings, num_envs: int, autoreset_mode: str = "NextStep",
                 render: bool = False, label: Callable[[int, int], str] = env_and_drone) -> None:
        self.core = core = SwarmCore(settings, num_envs, label=label)
        self.rules = EpisodeRules(core.b, autoreset_mode)
        self.settings, self.num_envs, self.n, self.agents = settings, core.b, core.n, list(core.agents)
        self.autoreset_mode = autoreset_mode
        self.check_actions: ActionCheck = core.check_actions
        self.tick = 0  # counts resets and steps: frames of an earlier tick are stale
        self._renderer = None
        if render:
            from .render import BatchRenderer

            self._renderer = BatchRenderer(core)

    @property
    def started(self) -> bool:
        return bool(self.core.started.all())

    @property
    def ended(self) -> np.ndarray:
        return self.rules.ended

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.core.state_bounds()

    def reset(self, seed=None, options: dict | None = None) -> np.ndarray:
        """Reset every world (or those of ``options["reset_mask"]``); returns the ``(B,)`` mask of
        the worlds reset."""
        mask = reset_mask(options, self.num_envs)
        self.reset_worlds(world_seeds(seed, self.num_envs), mask)
        return mask

    def reset_worlds(self, seeds: list[int | None], mask: np.ndarray) -> None:
        self._check_open()
        worlds = np.flatnonzero(mask)
        self.core.reset(worlds, [seeds[w] for w in worlds])
        self.rules.ended[mask] = False
        self._record(mask)

    def observe(self) -> np.ndarray:
        self._check_open()
        return self.core.observe()

    def active(self) -> np.ndarray:
        """``(B,)`` the worlds whose actions the next step takes (their actions are checked)."""
        self._check_open()
        return self.rules.active(self.started)

    def step_async(self, actions: np.ndarray, active: np.ndarray) -> None:
        """Start :meth:`step` (in this process: kept for :meth:`step_wait`)."""
        self._check_open()
        self._pending = (actions, active)

    def step_wait(self) -> BatchStep:
        actions, active = self._pending
        del self._pending
        return self.step(actions, active)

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
        same_step = self.rules.autoreset_mode == "SameStep"
        if np.count_nonzero(ended):
            worlds = np.flatnonzero(ended)
            core.finish(worlds)
            reports = {w: core.final_reports[w] for w in worlds.tolist()}
            if same_step:
                final_obs = core.observe(worlds)
                core.reset(worlds, [None] * len(worlds))
        self.rules.after_step(ended)
        restarted = resetting | ended if same_step else resetting
        self._record(restarted)
        return BatchStep(core.observe(), rewards, team, costs, terminated, truncated, active.copy(), ended,
                         restarted, reports, final_obs)

    def _record(self, new_episode: np.ndarray) -> None:
        self.tick += 1
        if self._renderer is not None:
            self._renderer.record(new_episode)

    def state(self) -> np.ndarray:
        """``(B, 1 + 9 N + 2 M)`` float32: every world's global state."""
        if not self.started:
            raise RuntimeError("call reset() first")
        return self.core.state(None)

    @property
    def team_return(self) -> np.ndarray:
        return self.core.team_return.copy()

    def report(self, b: int) -> MissionReport:
        return self.core.report(b)

    def mission_start(self, b: int) -> dict[str, Any]:
        return self.core.mission_start(b)

    def frame(self, b: int) -> np.ndarray:
        """World ``b``'s frame now (``render=True``)."""
        if self._renderer is None:
            raise RuntimeError("this batch was made without render=True")
        return self._renderer.frame(b)

    def close(self) -> None:
        self._closed = True
        self._renderer = None
