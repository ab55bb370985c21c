"""Training with stable-baselines3: PPO with parameter sharing on the native vector env.

Every drone is one SB3 environment, a *slot*, of :class:`DroneSlotVecEnv`: one
:class:`~mset_env.sim.core.SwarmCore` of ``worlds_per_size`` worlds for each drone count, their slots
concatenated, so one shared policy acts for all drones of all swarm sizes from each drone's own
observation. ``seed`` seeds the worlds, so ``PPO(seed=...)`` reproduces a run.

:func:`make_supersuit_vec_env` builds the same kind of slots through SuperSuit
(``pettingzoo_env_to_vec_env_v1`` per PettingZoo env, concatenated by ``ConcatVecEnv``, seeded by
:class:`SeededVecEnv`); ``scripts/bench_train.py`` times the two. Needs the ``rl`` extra
(``pip install "mset-env[rl]"``).
"""

from __future__ import annotations

import csv
import functools
import io
import os
import re
import time
import zipfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..policies.policy import Policy, check_trained_model, flight_settings, require_trust, training_settings
from ..sim.core import WHOLE_MISSION, EnvSettings, SwarmCore, check_seed, make_settings, resample_from
from ..files import atomic_output, make_folder, open_output, read_bounded
from ..envs.parallel import drone_spaces
from ..envs.render import tile_frames
from ..sim.settings import recorded_settings
from .callbacks import (EVAL_SEEDS, JUDGED_SEEDS, check_pool, checkpoints, held_out_evaluation, latest_checkpoint,
                        mission_logger, progress_bar, write_settings)
from .constraint import Lagrangian
from ..envs.vector import check_render_mode
from ..envs.workers import make_batch

try:
    from stable_baselines3.common.logger import CSVOutputFormat
    from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecMonitor
except ImportError as exc:
    raise ImportError("training needs the rl extra: pip install 'mset-env[rl]'") from exc

__all__ = ["SB3Config", "RECIPE", "SAFE_RECIPE", "SWARM_RECIPE", "DroneSlotVecEnv", "make_vec_env", "make_supersuit_vec_env", "SeededVecEnv",
           "make_ppo", "train", "export_sb3", "env_settings", "SB3Policy", "load_sb3_policy", "MAX_SB3_BYTES",
           "ProgressCSV", "EpisodeCosts", "train_seeds", "check_training_pool"]

EVAL_WORLDS = 10  # worlds of each drone count in the held-out evaluation
MAX_SB3_BYTES = 2**30
"""Largest SB3 model file read, in bytes (the recipe's PPO, optimizer state included, takes 0.2 MB)."""


@dataclass
class SB3Config:
    """Hyper-parameters and environment of one training run; the defaults are the testbed recipe.

    The recipe flies the whole mission (``task="mission"``: take off, sense, come back and land
    within the battery; episodes of at most 420 decisions, the battery's hover time): waypoint
    actions with the ``safe`` controller (each drone hovers at its own point of a cell and gives way
    to higher-priority drones) held for ``action_repeat = 10`` world steps (one decision per second),
    individual rewards, a new testbed map every episode drawn from the mission seeds
    ``mission_seeds = (0, 1000)`` (seeds 0..999 only, so maps from 1000 on are never trained on),
    one policy trained on swarms of 1, 2, 3 and 4 drones at once (``worlds_per_size = 16`` worlds of
    each, 160 drone slots); PPO with rollouts of 128 decisions per slot (20,480 per update),
    minibatches of 1,024, 5 epochs, learning rate 3e-4, ``gamma = 0.99``, entropy bonus 0.01,
    2,000,000 timesteps (drone decisions).
    """

    mission: str = "testbed"
    n_drones: int | tuple[int, ...] = (1, 2, 3, 4)  # several counts: one policy trained on all of them
    # Several missions, each with its drone counts: ((mission, (n, ...)), ...), one policy for all
    # (they need one observation and action space: observation="local"); None: mission x n_drones.
    missions: tuple | None = None
    action_mode: str = "waypoint"
    max_cycles: int | None = None  # None: the task's default (the whole mission: the battery's hover time)
    action_repeat: int = 10
    mission_seed: int | None = None
    mission_seeds: tuple[int, int] | None = (0, 1000)  # a new map per episode from range(lo, hi); None: fixed map
    env_kwargs: dict = field(default_factory=lambda: dict(WHOLE_MISSION))
    timesteps: int = 2_000_000
    # Worlds of each drone count (more train no faster: scripts/bench_train.py), or a mapping of each
    # drone count to its own number of worlds ({1: 48, 2: 16, ...}: more decisions of one size).
    worlds_per_size: int | dict = 16
    n_envs: int = 1  # PettingZoo env copies per drone count, for make_supersuit_vec_env only
    seed: int = 0
    learning_rate: float = 3e-4
    n_steps: int = 128
    batch_size: int = 1024
    n_epochs: int = 5
    gamma: float = 0.99
    ent_coef: float = 0.01
    checkpoint_every: int = 0
    log: str = "csv"  # "csv" or "tensorboard"
    torch_threads: int = 1  # a small MLP gains nothing from more; one leaves the other cores free
    eval_every: int = 0  # timesteps between held-out evaluations (0: none)
    cost_budget: float | None = None  # PPO-Lagrangian: E[episode cost per drone] <= this (None: no constraint)
    lagrangian_lr: float = 1.0  # the multiplier's dual-ascent step, relative to the budget
    lagrange_init: float = 0.0  # the multiplier at the start

    def worlds_of(self, n_drones: int) -> int:
        """The number of worlds of ``n_drones`` drones in the training vector env, checked."""
        given = self.worlds_per_size
        worlds = given.get(n_drones) if isinstance(given, dict) else given
        if isinstance(given, dict) and worlds is None:
            raise ValueError(f"worlds_per_size gives no number of worlds for {n_drones} drones "
                             f"(it has {sorted(given)}); give every drone count trained on")
        if isinstance(worlds, bool) or not isinstance(worlds, (int, np.integer)) or worlds < 1:
            raise ValueError(f"worlds_per_size must be an integer >= 1 or a mapping of drone counts to them, "
                             f"got {given!r}")
        return int(worlds)

    def drone_counts(self) -> tuple[int, ...]:
        """The drone counts trained on (of every mission), checked."""
        return tuple(sorted({n for _, counts in self.pairs() for n in counts}))

    def pairs(self) -> list[tuple[str, tuple[int, ...]]]:
        """``(mission, drone counts)`` of each mission trained on, checked."""
        if self.missions is None:
            return [(self.mission, _drone_counts(self.n_drones))]
        if isinstance(self.missions, (str, bytes)) or not self.missions:
            raise ValueError(f"missions must be a non-empty list of (mission, drone counts), got {self.missions!r}")
        out = []
        for item in self.missions:
            if not (isinstance(item, (tuple, list)) and len(item) == 2 and isinstance(item[0], str)):
                raise ValueError(f"each of missions must be (mission name, drone counts), got {item!r}")
            out.append((item[0], _drone_counts(item[1])))
        return out

    def env_kwargs_all(self) -> dict:
        """Every env keyword of the run beyond mission, drones, action mode and decision period
        (``env_kwargs`` plus the seed pool)."""
        return {**self.env_kwargs, **resample_from(self.mission_seeds)}


RECIPE = SB3Config()

SAFE_RECIPE = replace(RECIPE, timesteps=4_000_000, cost_budget=0.002, lagrangian_lr=2.0,
                      worlds_per_size={1: 48, 2: 16, 3: 16, 4: 16}, env_kwargs=dict(RECIPE.env_kwargs))
"""The safe testbed recipe: :data:`RECIPE` trained as PPO-Lagrangian, the mean episode cost per
drone (risk distance below D_min plus contacts) kept at most 0.002 by a multiplier that moves by at
most 2 per update, for 4,000,000 timesteps, with 48 one-drone worlds beside 16 of each other size
(a quarter of the decisions fly alone, not a tenth; ``mset train sb3 --cost-budget 0.002
--lagrangian-lr 2 --timesteps 4000000 --worlds-per-size 1:48 2:16 3:16 4:16``; the shipped
``ppo-testbed-safe``). The budget is a mean over every drone of every swarm size, so the 4-drone
swarms, which meet most often, run above it."""

SWARM_RECIPE = replace(SAFE_RECIPE, timesteps=4_000_000, cost_budget=0.005, worlds_per_size=2,
                       missions=(("testbed", (1, 2, 3, 4)), ("mset-random2x3", (2, 4, 8)),
                                 ("mset-random3x3", (4, 8, 16)), ("mset-random4x4", (4, 8, 16))),
                       env_kwargs={**RECIPE.env_kwargs, "observation": "local"})
"""The swarm-scale recipe: one policy for the testbed with 1-4 drones and M-SET's random maps of
2x3, 3x3 and 4x4 cells with up to 16 drones, in the size-free observation (the 9 nearest cells, the
4 nearest drones), as PPO-Lagrangian with a budget of 0.005 per drone and episode, 2 worlds of each
(mission, drone count), 4,000,000 timesteps."""


def _drone_counts(n_drones) -> tuple[int, ...]:
    counts = (n_drones,) if isinstance(n_drones, int) else tuple(n_drones)
    if not counts or any(isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in counts):
        raise ValueError(f"n_drones must be a positive integer or a list of them, got {n_drones!r}")
    return counts


def _indices(indices, num_envs: int) -> list[int]:
    if indices is None:
        return list(range(num_envs))
    if isinstance(indices, (int, np.integer)):
        return [int(indices)]
    return [int(k) for k in indices]


def _slot_name(first_slot: int, n_drones: int, w: int, d: int) -> str:
    return f"slot {first_slot + w * n_drones + d}"


def _slot_label(first_slot: int, n_drones: int):
    """How errors name drone ``d`` of world ``w`` of a core whose slots start at ``first_slot``
    (a partial, so the env stays picklable)."""
    return functools.partial(_slot_name, first_slot, n_drones)


class DroneSlotVecEnv(VecEnv):
    """Every drone of ``worlds_per_size`` worlds of each swarm size as one SB3 environment (a slot).

    Core ``i`` (``cores[i]``, a :class:`~mset_env.sim.core.SwarmCore`) holds the worlds of
    ``settings[i]``. Slots are numbered core by core, world by world, drone by drone: slot
    ``lo_i + w * N_i + d`` is drone ``d`` of world ``w`` of core ``i``, and
    ``num_envs = sum(W_i * N_i)`` for ``W_i`` worlds of core ``i``.

    | Observations | float32 ``(num_envs, D)``: each drone's parallel-env observation (D is alike for all N) |
    |--------------|---------------------------------------------------------------------------------------|
    | Actions      | velocity: float ``(num_envs, 2)`` in [-1, 1]; waypoint: int ``(num_envs,)``, 0..M+1 |
    | Rewards      | float32 ``(num_envs,)``: each drone's reward (the team reward, or its own)         |
    | Dones        | bool ``(num_envs,)``: the slot's world ended its episode in this step              |

    When a world's episode ends, the info of its first drone's slot also holds ``"mission"``:
    ``{"mismatch_pct": ..., "completed": ..., "risk_ratio": ..., "contacts": ..., "risk_events": ...}``
    (its mismatch, whether every drone landed at a base, its risk ratio, contacts and risk events), which :func:`train` logs as
    ``rollout/mismatch_pct``, ``rollout/completed``, ``rollout/risk_ratio`` and ``rollout/contacts``.

    A world's episode ends when every drone has landed (terminated) or after ``max_cycles``
    decisions (truncated). Then, in the same step (SB3's convention), each of its slots is done, its
    info holds ``"terminal_observation"`` (the slot's last observation) and ``"TimeLimit.truncated"``
    (truncated and not terminated), and the world starts its next episode without a seed (its
    generator continues): the returned observation is that episode's first. Every slot's info holds
    ``"cost"``, its safety cost of the step.

    ``seed(s)`` gives world ``j`` (counted over all cores in order) the seed ``s + j`` at the next
    reset (``seed(None)``: each world continues its generator, or draws fresh entropy the first
    time). ``slots[i]`` is the slice of core ``i``'s slots. A slot's environment is its core:
    ``get_attr``, ``set_attr`` and ``env_method`` reach the cores of the slots asked (a method runs
    once per core).

    ``render_mode="rgb_array"``: ``render()`` is one frame, the first world of each swarm size side
    by side (``get_images()`` gives them one by one), so SB3's ``VecVideoRecorder`` films training.

    Args:
        settings: one :class:`~mset_env.sim.core.EnvSettings` per swarm size (see
            :func:`~mset_env.sim.core.make_settings`), with one action mode and one observation size.
        worlds_per_size: worlds of each, or one number per settings.
        render_mode: None or ``"rgb_array"``.
    """

    def __init__(self, settings: Sequence[EnvSettings], worlds_per_size: int | Sequence[int],
                 render_mode: str | None = None, num_workers: int = 1) -> None:
        if not settings:
            raise ValueError("DroneSlotVecEnv needs the settings of at least one swarm size")
        worlds = [worlds_per_size] * len(settings) if isinstance(worlds_per_size, (int, np.integer)) \
            else list(worlds_per_size)
        if len(worlds) != len(settings) or not all(
                isinstance(w, (int, np.integer)) and not isinstance(w, bool) and w >= 1 for w in worlds):
            raise ValueError(f"worlds_per_size must be an integer >= 1 or one per swarm size "
                             f"({len(settings)}), got {worlds_per_size!r}")
        first = settings[0]
        for s in settings[1:]:
            (obs_a, act_a), (obs_b, act_b) = drone_spaces(first), drone_spaces(s)
            if act_a != act_b:
                raise ValueError("the swarm sizes of one DroneSlotVecEnv must share the action space: got "
                                 f"{act_a} ({first.action_mode!r}, {first.mission.n_cells} cells) and "
                                 f"{act_b} ({s.action_mode!r}, {s.mission.n_cells} cells); observation='local' "
                                 f"makes it one for every mission")
            if obs_a != obs_b:
                raise ValueError("the swarm sizes of one DroneSlotVecEnv must share the observation space: got "
                                 f"{obs_a.shape} ({first.mission.n_cells} cells, n_neighbors {first.n_neighbors}) "
                                 f"and {obs_b.shape} ({s.mission.n_cells} cells, n_neighbors {s.n_neighbors})")
        self._render_mode = check_render_mode(render_mode)
        # SB3's convention is Gymnasium's SAME_STEP: an ended world starts its next episode at once.
        self.batches = []
        self.slots: list[slice] = []
        lo = 0
        for s, w in zip(settings, worlds):
            batch = make_batch(s, int(w), "SameStep", render_mode is not None, num_workers,
                               label=_slot_label(lo, s.n_drones))
            self.batches.append(batch)
            self.slots.append(slice(lo, lo + batch.num_envs * batch.n))
            lo += batch.num_envs * batch.n
        # In this process, each swarm size's SwarmCore (None with worker processes).
        self.cores: list[SwarmCore | None] = [getattr(b, "core", None) for b in self.batches]
        drones_per_world = [b.n for b in self.batches for _ in range(b.num_envs)]
        self._core_of_slot = np.repeat(np.arange(len(self.batches)), [b.num_envs * b.n for b in self.batches])
        self._world_of_slot = np.repeat(np.arange(len(drones_per_world)), drones_per_world)
        self._all_worlds = [np.ones(b.num_envs, bool) for b in self.batches]
        self._next_seeds: list[int | None] = [None] * len(drones_per_world)
        self._actions: np.ndarray | None = None
        self.action_mode = first.action_mode
        observation_space, action_space = drone_spaces(first)
        self._obs_dim = observation_space.shape[0]
        super().__init__(lo, observation_space, action_space)

    def seed(self, seed: int | None = None) -> list[int | None]:
        """Seed world ``j`` with ``seed + j`` at the next reset; returns each slot's world seed."""
        seed = check_seed(seed)
        self._next_seeds = [None if seed is None else seed + j for j in range(len(self._next_seeds))]
        return [self._next_seeds[j] for j in self._world_of_slot.tolist()]

    def reset(self) -> np.ndarray:
        """Start a new episode in every world; ``(num_envs, D)`` observations."""
        j = 0
        for batch in self.batches:
            batch.reset_worlds(self._next_seeds[j:j + batch.num_envs], np.ones(batch.num_envs, bool))
            j += batch.num_envs
        self._next_seeds = [None] * len(self._next_seeds)
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return np.concatenate([batch.observe().reshape(-1, self._obs_dim) for batch in self.batches])

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions)
        shape = (self.num_envs, 2) if self.action_mode == "velocity" else (self.num_envs,)
        if actions.shape != shape:
            raise ValueError(f"actions have shape {actions.shape}, expected {shape} (one per drone slot)")
        self._actions = actions

    def step_wait(self):
        """One decision of every world: ``(observations, rewards, dones, infos)``. The swarm sizes
        step at once (with worker processes, in parallel)."""
        if self._actions is None:
            raise RuntimeError("call step_async(actions) before step_wait()")
        # Every swarm size's actions are checked before any of them steps: a refused action
        # leaves every world as it was (with workers, no shard has been woken yet).
        checked = [batch.check_actions(self._actions[slots].reshape(batch.num_envs, batch.n, *self.action_space.shape),
                                       every)
                   for batch, slots, every in zip(self.batches, self.slots, self._all_worlds)]
        for batch, actions, every in zip(self.batches, checked, self._all_worlds):
            batch.step_async(actions, every)
        self._actions = None
        dim = self._obs_dim
        obs = np.empty((self.num_envs, dim), np.float32)
        rewards = np.empty(self.num_envs, np.float32)
        dones = np.zeros(self.num_envs, bool)
        costs = np.empty(self.num_envs)
        ended_slots = []
        mission_ends = []
        for batch, slots in zip(self.batches, self.slots):
            step = batch.step_wait()
            n = batch.n
            rewards[slots] = step.rewards.ravel()
            costs[slots] = step.costs.ravel()
            obs[slots] = step.obs.reshape(-1, dim)
            if step.reports:
                worlds = np.fromiter(step.reports, np.int64, len(step.reports))
                ks = (slots.start + worlds[:, None] * n + np.arange(n)).ravel()
                ended_slots.append((ks, step.final_obs.reshape(-1, dim),
                                    np.repeat(step.truncated[worlds] & ~step.terminated[worlds], n)))
                for w, report in step.reports.items():
                    mission_ends.append((slots.start + w * n, report))
        infos: list[dict[str, Any]] = [{"cost": c} for c in costs.tolist()]
        for ks, last, time_limit in ended_slots:
            dones[ks] = True
            for k, o_k, t in zip(ks.tolist(), last, time_limit.tolist()):
                infos[k]["terminal_observation"] = o_k
                infos[k]["TimeLimit.truncated"] = t
        for k, report in mission_ends:  # once per world, in its first drone's slot
            infos[k]["mission"] = {"mismatch_pct": report.mismatch_pct, "completed": all(report.landed_at_base),
                                   "risk_ratio": report.risk_ratio, "contacts": report.contacts,
                                   "risk_events": report.risk_events_total}
        return obs, rewards, dones, infos

    def close(self) -> None:
        for batch in self.batches:
            batch.close()

    def get_images(self) -> list[np.ndarray]:
        """The frame of the first world of each swarm size (none without a render mode)."""
        if self._render_mode is None:
            return []
        if not all(batch.started for batch in self.batches):
            raise RuntimeError("call reset() before rendering")
        return [batch.frame(0) for batch in self.batches]

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """One frame: :meth:`get_images` side by side (None without a render mode)."""
        if self._render_mode is None:
            return None
        return tile_frames(self.get_images(), cols=len(self.batches))

    def _cores_of(self, indices) -> list[int]:
        """The cores of the slots ``indices``, each once, in order."""
        return sorted({int(self._core_of_slot[k]) for k in _indices(indices, self.num_envs)})

    def _core(self, i: int) -> SwarmCore:
        core = self.cores[i]
        if core is None:
            raise RuntimeError("with worker processes the swarm sizes' cores are in the workers: "
                               "get_attr reads the batches' own attributes, set_attr and env_method are unavailable")
        return core

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        slots = _indices(indices, self.num_envs)
        if attr_name == "render_mode":
            return [self._render_mode] * len(slots)
        owners = [self.cores[i] if self.cores[i] is not None else self.batches[i] for i in range(len(self.batches))]
        return [getattr(owners[self._core_of_slot[k]], attr_name) for k in slots]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        for i in self._cores_of(indices):
            setattr(self._core(i), attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        results = {i: getattr(self._core(i), method_name)(*method_args, **method_kwargs)
                   for i in self._cores_of(indices)}
        return [results[int(self._core_of_slot[k])] for k in _indices(indices, self.num_envs)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False] * len(_indices(indices, self.num_envs))


def _settings(config: SB3Config) -> list[EnvSettings]:
    return [make_settings("SB3Config.env_kwargs", mission, n, config.action_mode, config.max_cycles,
                          mission_seed=config.mission_seed, action_repeat=config.action_repeat,
                          **config.env_kwargs_all())
            for mission, counts in config.pairs() for n in counts]


def make_vec_env(config: SB3Config, num_workers: int = 1) -> VecMonitor:
    """The shared-policy vector environment of a config: ``worlds_per_size`` worlds of each drone
    count in ``n_drones``, one slot per drone (:class:`DroneSlotVecEnv`; each count's worlds over
    ``num_workers`` worker processes, the same numbers for every count of workers), with episode
    returns and lengths in the log (``VecMonitor``)."""
    settings = _settings(config)
    return VecMonitor(DroneSlotVecEnv(settings, [config.worlds_of(s.n_drones) for s in settings],
                                      num_workers=num_workers))


def make_supersuit_vec_env(config: SB3Config) -> VecMonitor:
    """The same slots through SuperSuit: ``n_envs`` copies of the PettingZoo env for each drone
    count, each made a vector by ``pettingzoo_env_to_vec_env_v1``, concatenated and seeded."""
    try:
        import supersuit as ss
        from supersuit.vector import ConcatVecEnv
        from supersuit.vector.sb3_vector_wrapper import SB3VecEnvWrapper
    except ImportError as exc:
        raise ImportError("the SuperSuit vector env needs supersuit: pip install 'mset-env[rl]'") from exc

    import mset_env

    def constructor(mission: str, n: int):
        def make():
            par = mset_env.parallel_env(mission, n_drones=n, action_mode=config.action_mode,
                                        max_cycles=config.max_cycles, mission_seed=config.mission_seed,
                                        action_repeat=config.action_repeat, **config.env_kwargs_all())
            return ss.pettingzoo_env_to_vec_env_v1(par)

        return make

    vec = ConcatVecEnv([constructor(mission, n) for _ in range(config.n_envs) for mission, counts in config.pairs()
                        for n in counts])
    return VecMonitor(SeededVecEnv(SB3VecEnvWrapper(vec)))


def _seeded_wrapper_class():
    from supersuit.vector.sb3_vector_wrapper import SB3VecEnvWrapper

    class _Seeded(SB3VecEnvWrapper):
        """SuperSuit's SB3 wrapper with the ``seed`` SB3 expects: the seed is used at the next
        reset (SB3 resets right after seeding)."""

        def __init__(self, venv) -> None:
            super().__init__(venv.venv if isinstance(venv, SB3VecEnvWrapper) else venv)
            self._next_seed: int | None = None

        def seed(self, seed: int | None = None):
            self._next_seed = seed
            return [None if seed is None else seed + k for k in range(self.num_envs)]

        def get_attr(self, attr_name, indices=None):
            if attr_name == "render_mode":  # SuperSuit's concatenated env does not answer this one
                return [self.render_mode] * self.num_envs
            return super().get_attr(attr_name, indices)

        def reset(self, seed=None, options=None):
            seed = self._next_seed if seed is None else seed
            self._next_seed = None
            observations, self.reset_infos = self.venv.reset(seed=seed, options=options)
            return observations

    return _Seeded


def SeededVecEnv(venv):  # noqa: N802 - behaves like a class for its users
    """Wrap a SuperSuit SB3 vector env so that ``seed`` works (SuperSuit is imported only here)."""
    return _seeded_wrapper_class()(venv)


def train(config: SB3Config, out_dir: str | os.PathLike, progress: bool = False, num_workers: int = 1,
          resume: bool = False) -> Path:
    """Train PPO (the env's worlds of each swarm size over ``num_workers`` worker processes: the
    same model for every count, only faster where stepping dominates); write the weights-only
    model (``model.npz`` + ``model.json``, see :mod:`mset_env.policies.models`), the training log
    (``logs/progress.csv``, and tensorboard's files with ``log="tensorboard"``) and, every
    ``checkpoint_every`` timesteps, a checkpoint (``checkpoints/ppo_<timesteps>_steps``: the SB3
    zip with ``checkpoints/config.json``, and a weights-only model; see
    :mod:`mset_env.train.callbacks`). Returns the path of ``model.npz``.

    ``progress`` shows timesteps with rate and time left on stderr. ``resume`` continues from the newest
    checkpoint in ``out_dir`` (its weights, optimiser state, timesteps and Lagrange multiplier; the
    worlds start new episodes, so a resumed run is not the uninterrupted one bit for bit), up to
    ``config.timesteps`` in all. No file is written through a link planted at its name: the log
    refuses one, the models and checkpoints are written beside their names and renamed over them."""
    import torch

    check_training_pool(config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    try:
        return _train(config, out, num_workers, progress, resume)
    finally:
        torch.set_num_threads(threads)


def train_seeds(config: SB3Config, seeds: Sequence[int], out_dir: str | os.PathLike, **kwargs) -> list[Path]:
    """:func:`train` once per training seed, each in ``out_dir/seed-<s>``; returns the models' paths."""
    checked = [check_seed(s) for s in seeds]
    if not checked or any(s is None for s in checked) or len(set(checked)) != len(checked):
        raise ValueError(f"seeds must be distinct integers >= 0, got {list(seeds)!r}")
    return [train(replace(config, seed=s), Path(out_dir) / f"seed-{s}", **kwargs) for s in checked]


def check_training_pool(config: SB3Config) -> None:
    """Refuse a training pool of maps that includes the judged mission seeds (1000-1999) or the
    held-out evaluation's (2000-2009)."""
    check_pool(config.mission_seeds, config.mission_seed)


def make_ppo(config: SB3Config, env: VecEnv):
    """The config's PPO (shared MLP policy, on the CPU, seeded) on a vector env."""
    from stable_baselines3 import PPO

    return PPO("MlpPolicy", env, learning_rate=config.learning_rate, n_steps=config.n_steps,
               batch_size=config.batch_size, n_epochs=config.n_epochs, gamma=config.gamma,
               ent_coef=config.ent_coef, seed=config.seed, verbose=0, device="cpu")


def _train(config: SB3Config, out: Path, num_workers: int, progress: bool, resume: bool) -> Path:
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger, make_output_format

    folder = out / "checkpoints"
    start_from = latest_checkpoint(folder) if resume else None
    if resume and start_from is None:
        raise ValueError(f"{folder}: no checkpoint to resume from (train with checkpoint_every > 0)")
    lam = config.lagrange_init if start_from is None else start_from[1].get("lagrange_multiplier", config.lagrange_init)
    constraint = None if config.cost_budget is None else Lagrangian(config.cost_budget, config.lagrangian_lr, lam)
    env = EpisodeCosts(make_vec_env(config, num_workers), constraint)
    try:
        if start_from is None:
            model = make_ppo(config, env)
        else:
            model = PPO.load(start_from[0], env=env, device="cpu")
        logs = make_folder(out / "logs")  # never a link planted in the output folder
        formats = [ProgressCSV(logs / "progress.csv", keep=start_from is not None)]
        if config.log == "tensorboard":
            try:
                formats.append(make_output_format("tensorboard", str(logs)))
            except AssertionError:  # SB3 asserts that tensorboard imports
                raise ImportError("--log tensorboard needs tensorboard: pip install 'mset-env[rl]'") from None
        model.set_logger(Logger(str(logs), formats))
        settings, record = env_settings(config), asdict(config)
        state = (lambda: {}) if constraint is None else constraint.state
        callbacks = [mission_logger(env)]
        if config.eval_every:
            held_out = replace(config, mission_seeds=(EVAL_SEEDS.start, EVAL_SEEDS.stop), mission_seed=None)
            callbacks.append(held_out_evaluation(max(1, config.eval_every // env.num_envs),
                                                 lambda: DroneSlotVecEnv(_settings(held_out), EVAL_WORLDS)))
        if config.checkpoint_every:
            make_folder(folder)
            write_settings(folder, record)
            callbacks.append(checkpoints(max(1, config.checkpoint_every // env.num_envs), folder,
                                         lambda m, stem, extra: export_sb3(m, stem, settings, {**record, **extra}),
                                         state))
        if progress:
            callbacks.append(progress_bar(config.timesteps))
        done = 0 if start_from is None else model.num_timesteps
        start = time.perf_counter()
        model.learn(total_timesteps=max(0, config.timesteps - done), callback=callbacks, progress_bar=False,
                    reset_num_timesteps=start_from is None)
        training = {**record, "train_seconds": round(time.perf_counter() - start, 2), **state()}
        if start_from is not None:
            training["resumed_from"] = start_from[0].name
        return export_sb3(model, out / "model", settings, training)
    finally:
        env.close()


class ProgressCSV(CSVOutputFormat):
    """SB3's CSV log (``progress.csv``), opened with :func:`~mset_env.files.open_output` (a link
    planted at the name is refused, never written through). SB3's writer rewrites the file from
    its header when a new key appears, reading it back; here it rewrites a copy in memory, and the
    file gets the new lines, or all of them after a new key."""

    def __init__(self, path: str | os.PathLike, keep: bool = False) -> None:
        self.keys: list[str] = []
        self.separator, self.quotechar = ",", '"'
        self.file = io.StringIO()
        old = ""
        if keep and os.path.isfile(path):  # a resumed run continues the log
            old = read_bounded(Path(path), 2**30).decode("utf-8")
            if old:
                self.keys = next(csv.reader([old.splitlines()[0]]))
                self.file.write(old)
        self._disk = open_output(path, "a" if old else "w", encoding="utf-8")
        self._written = len(old)

    def write(self, key_values, key_excluded, step: int = 0) -> None:
        keys = len(self.keys)
        super().write(key_values, key_excluded, step)
        text = self.file.getvalue()
        if len(self.keys) != keys:
            self._disk.seek(0)
            self._disk.truncate()
            self._disk.write(text)
        else:
            self._disk.write(text[self._written:])
        self._disk.flush()
        self._written = len(text)

    def close(self) -> None:
        self._disk.close()
        self.file.close()


class EpisodeCosts(VecEnvWrapper):
    """Each slot's episode cost (the sum of its infos' ``"cost"``), kept in ``ended_costs`` when its
    episode ends; given a :class:`~mset_env.train.constraint.Lagrangian`, the rewards are
    penalised, ``r - lambda * cost`` (PPO-Lagrangian), and the ended episodes' costs go to it. Wrap
    it around the ``VecMonitor``, so the logged returns stay the env's own."""

    def __init__(self, venv: VecEnv, constraint: Lagrangian | None = None) -> None:
        super().__init__(venv)
        self.constraint = constraint
        self._running = np.zeros(self.num_envs)
        self.ended_costs: list[float] = []

    def reset(self) -> np.ndarray:
        self._running[:] = 0.0
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        costs = np.fromiter((info["cost"] for info in infos), np.float64, len(infos))
        self._running += costs
        if dones.any():
            ended = self._running[dones]
            self.ended_costs.extend(ended.tolist())
            if self.constraint is not None:
                self.constraint.record(ended)
            self._running[dones] = 0.0
        if self.constraint is not None and self.constraint.value:
            rewards = (rewards - self.constraint.value * costs).astype(np.float32)
        return obs, rewards, dones, infos


def env_settings(config: SB3Config) -> dict:
    """The env settings a model trained with ``config`` flies in (``model.json``'s ``env``); with
    several missions, ``mission`` lists them and ``n_drones`` every count trained on."""
    out = recorded_settings(config)
    if config.missions is not None:
        out["mission"] = [mission for mission, _ in config.pairs()]
        out["n_drones"] = list(config.drone_counts())
    return out


def export_sb3(model, stem: str | os.PathLike, env: dict, training: dict | None = None) -> Path:
    """Write an SB3 PPO model as a weights-only model (``<stem>.npz`` holds its policy's whole
    ``state_dict``; the layers name the actor's) and check that it takes the same greedy actions
    as ``model.predict``. Raises :class:`~mset_env.policies.models.ModelError` for a policy other than an
    MLP actor-critic on flat observations."""
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import FlattenExtractor

    from ..policies.models import ModelError, check_same_actions, load_model, save_model, torch_mlp_layers

    policy = model.policy
    if not (isinstance(policy, ActorCriticPolicy) and isinstance(policy.pi_features_extractor, FlattenExtractor)
            and not policy.squash_output and not getattr(policy, "use_sde", False)):
        raise ModelError(f"{type(policy).__name__}: only MLP actor-critic policies on flat observations "
                         f"(SB3's MlpPolicy without gSDE or squashing) export as weights")
    layers = torch_mlp_layers([("mlp_extractor.policy_net", policy.mlp_extractor.policy_net),
                               ("action_net", policy.action_net)])
    arrays = {k: v.detach().cpu().numpy() for k, v in policy.state_dict().items()}
    path = save_model(stem, layers, arrays, model.observation_space, model.action_space, env,
                      "stable-baselines3", type(model).__name__, training)
    check_same_actions(load_model(path), lambda obs: model.predict(obs, deterministic=True)[0])
    return path


class SB3Policy(Policy):
    """A saved SB3 model as a policy: the shared network acts for each drone from its observation."""

    name = "sb3"

    def __init__(self, path: str | os.PathLike, deterministic: bool = True) -> None:
        from stable_baselines3 import PPO

        self.path = Path(path)
        data = _read_model(self.path)
        try:
            self.model = PPO.load(io.BytesIO(data), device="cpu")
        except Exception as exc:  # noqa: BLE001 - unpickling a damaged file can raise anything
            # SB3 names the in-memory copy it was given (<_io.BytesIO object at 0x...>): name nothing but the file.
            why = re.sub(r"<_io\.BytesIO object at 0x[0-9a-f]+>\s*", "", str(exc))
            raise ValueError(f"{self.path}: cannot load the SB3 model ({type(exc).__name__}: {why})") from None
        self.deterministic = deterministic
        self.trained_with = training_settings(self.path.with_name("config.json"))
        self.flies_in = flight_settings(self.trained_with)

    def reset(self, env, seed: int | None = None) -> None:
        self.env = env.unwrapped
        check_trained_model(self.env, self.model.observation_space, self.model.action_space, self.trained_with,
                            self.path, self.insist)

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, Any]:
        agents = list(observations)
        actions, _ = self.model.predict(np.stack([observations[a] for a in agents]), deterministic=self.deterministic)
        return {a: (int(actions[i]) if np.ndim(actions[i]) == 0 else np.asarray(actions[i], np.float32))
                for i, a in enumerate(agents)}


def _read_model(path: Path) -> bytes:
    """The bytes of an SB3 model file: a regular file of at most :data:`MAX_SB3_BYTES`."""
    try:
        return read_bounded(path, MAX_SB3_BYTES)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the SB3 model ({exc.strerror or exc})") from None


def load_sb3_policy(path: str, trust: bool = False, **kwargs):
    """A :class:`SB3Policy` when ``path`` is an SB3 model file, else None. Loading one unpickles
    its data, so it needs ``trust=True`` (the file is recognised from its zip listing alone). A
    zip whose listing cannot be read raises ``ValueError`` naming the file."""
    if not os.path.isfile(path):
        return None
    data = io.BytesIO(_read_model(Path(path)))
    if not zipfile.is_zipfile(data):
        if Path(path).suffix.lower() == ".zip":
            raise ValueError(f"{path}: not a zip archive (cut short or damaged?), so no SB3 model")
        return None
    try:
        with zipfile.ZipFile(data) as archive:
            names = archive.namelist()
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, NotImplementedError) as exc:
        raise ValueError(f"{path}: not a readable zip archive ({exc})") from None
    if "policy.pth" not in names:
        return None
    require_trust(path, "an SB3 model file unpickles its data when it is loaded", trust)
    return SB3Policy(path, **kwargs)
