"""mset-env as a BenchMARL task: MAPPO, IPPO, QMIX, MASAC, ... on the drone swarm.

BenchMARL (1.5, with TorchRL < 0.12) runs its algorithms on *tasks*: a :class:`MsetTask` member
names one (``mset/testbed``, ``mset/swarm``), its yaml under ``mset_env/train/benchmarl_conf/task/mset``
holds the settings, and :class:`MsetTaskClass` builds the environment: the native vector env as a
batched TorchRL env (:class:`~mset_env.train.torchrl_env.MsetTorchEnv`, B worlds stepped as one
array program), one group ``"drone"`` of every drone, the swarm's ``state()`` for centralised
critics (MAPPO's), each drone's safety cost as its info, waypoint actions for discrete algorithms
and velocity actions for continuous ones. Each episode flies a new map from the task's ``mission_seeds``; a pool that
reaches the judged seeds (1000-1999) or the held-out ones (2000-2009) is refused.

From the command line, with the ``benchmarl`` extra installed::

    mset train benchmarl algorithm=mappo task=mset/testbed experiment.max_n_frames=1000000
    python -m benchmarl.run algorithm=ippo task=mset/testbed   # the same: mset-env's Hydra plugin

From Python::

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig
    from mset_env.train.benchmarl_task import MsetTask

    Experiment(task=MsetTask.TESTBED.get_from_yaml(), algorithm_config=MappoConfig.get_from_yaml(),
               model_config=MlpConfig.get_from_yaml(), critic_model_config=MlpConfig.get_from_yaml(),
               seed=0, config=ExperimentConfig.get_from_yaml()).run()

A task config is a mapping of ``mission``, ``n_drones``, ``max_cycles`` (decisions per episode),
``action_repeat`` (world steps per decision), ``mission_seeds`` (``[lo, hi]``: each episode's map
is drawn from ``range(lo, hi)``; null: the mission itself every episode) and ``env`` (every other
keyword of :func:`mset_env.parallel_env`). :meth:`MsetTaskClass.log_info` logs each finished
episode's mission metrics (``mset/mismatch_pct``, ``mset/risk_ratio``, ``mset/contacts``,
``mset/completed``).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Callable

from benchmarl.environments import Task, TaskClass, task_config_registry
from benchmarl.utils import _read_yaml_config

from .callbacks import check_pool
from .torchrl_env import GROUP, MISSION_KEYS

__all__ = ["MsetTask", "MsetTaskClass", "CONF", "DEFAULTS", "register", "main", "export_benchmarl",
           "export_checkpoint"]

CONF = Path(__file__).with_name("benchmarl_conf")
"""The Hydra config folder of the tasks (``task/mset/<name>.yaml``)."""
KEYS = {"mission", "n_drones", "max_cycles", "action_repeat", "mission_seeds", "env"}
# BenchMARL looks for a TaskConfig dataclass inside its own package; MsetTaskClass checks the config itself.
_NO_DATACLASS = "TaskConfig python dataclass not found"


# Keywords the task config sets at its top level (its env mapping may not repeat them).
RESERVED = {"mission", "n_drones", "action_mode", "max_cycles", "action_repeat", "mission_seed", "mission_seeds",
            "resample_mission", "render_mode"}


def _checked(name: str, config: dict[str, Any] | None) -> dict[str, Any]:
    config = dict(config or {})
    label = f"the mset/{name.lower()} task config"
    unknown, missing = sorted(set(config) - KEYS), sorted(KEYS - set(config) - {"env"})
    if unknown or missing:
        problems = ([f"unknown keys {unknown}"] if unknown else []) + ([f"no {missing}"] if missing else [])
        raise ValueError(f"{label} has {' and '.join(problems)} (keys: {sorted(KEYS)})")
    for key in ("n_drones", "max_cycles", "action_repeat"):
        if type(config[key]) is not int or config[key] < 1:
            raise ValueError(f"{label}: {key} must be an integer >= 1, got {config[key]!r}")
    seeds = config["mission_seeds"]
    if seeds is not None:
        if not (isinstance(seeds, (list, tuple)) and len(seeds) == 2 and all(type(s) is int for s in seeds)
                and seeds[0] < seeds[1]):
            raise ValueError(f"{label}: mission_seeds must be [lo, hi] with lo < hi or null, got {seeds!r}")
        config["mission_seeds"] = tuple(seeds)
    check_pool(config["mission_seeds"])
    env = config.get("env") or {}
    if not isinstance(env, dict):
        raise ValueError(f"{label}: env must be a mapping of parallel_env keywords, got {env!r}")
    repeated = sorted(RESERVED & set(env))
    if repeated:
        raise ValueError(f"{label}: env may not set {repeated}; the task sets "
                         f"{', '.join(sorted(KEYS - {'env'}))} at its top level (mission_seeds is the map pool)")
    config["env"] = dict(env)
    return config


class MsetTaskClass(TaskClass):
    """The environment of an mset task (module docstring); ``config`` as in its yaml."""

    def __init__(self, name: str, config: dict[str, Any] | None):
        super().__init__(name, _checked(name, config))

    def env_kwargs(self, continuous_actions: bool = False) -> dict[str, Any]:
        """The keywords of :func:`mset_env.vector_env` (and ``parallel_env``) of the task."""
        from mset_env.sim.core import resample_from

        c = self.config
        return dict(mission=c["mission"], n_drones=c["n_drones"],
                    action_mode="velocity" if continuous_actions else "waypoint", max_cycles=c["max_cycles"],
                    action_repeat=c["action_repeat"], **c["env"], **resample_from(c["mission_seeds"]))

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None, device) -> Callable:
        """A maker of the task's batched TorchRL env of ``num_envs`` worlds (:class:`MsetTorchEnv`)."""
        from .torchrl_env import MsetTorchEnv

        kwargs = self.env_kwargs(continuous_actions)
        MsetTorchEnv(**{**kwargs, "num_envs": 1}).close()  # a bad setting fails here, not in a collector
        return lambda: MsetTorchEnv(**kwargs, num_envs=num_envs, seed=seed, device=device)

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return True

    def has_render(self, env) -> bool:
        return False

    def max_steps(self, env) -> int:
        return int(self.config["max_cycles"])

    def group_map(self, env) -> dict[str, list[str]]:
        return env.group_map

    # BenchMARL takes the specs of one world (unbatched), the group's entries only.
    def _group(self, env, key: str):
        from torchrl.data import Composite

        spec = env.full_observation_spec_unbatched
        return Composite({GROUP: Composite({key: spec[GROUP, key].clone()}, shape=spec[GROUP].shape)})

    def observation_spec(self, env):
        return self._group(env, "observation")

    def info_spec(self, env):
        return self._group(env, "info")

    def state_spec(self, env):
        from torchrl.data import Composite

        return Composite({"state": env.full_observation_spec_unbatched["state"].clone()})

    def action_spec(self, env):
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env):
        """Waypoint actions: each drone's mask (a landed drone has one action; see :class:`MsetTorchEnv`)."""
        if (GROUP, "action_mask") not in env.full_observation_spec_unbatched.keys(True):
            return None
        return self._group(env, "action_mask")

    @staticmethod
    def env_name() -> str:
        return "mset"

    @staticmethod
    def log_info(batch) -> dict[str, float]:
        """The mean mission numbers of the episodes that ended in the batch (``mset/...``)."""
        done = batch.get(("next", "done")).squeeze(-1)
        if not bool(done.any()):
            return {}
        return {f"mset/{key}": float(batch.get(("next", "mission", key))[done].mean()) for key in MISSION_KEYS}


class MsetTask(Task):
    """The mset tasks: ``TESTBED`` (the lab's 2x3 screen, 4 drones, the whole mission: take off,
    sense, land within the battery) and ``SWARM`` (M-SET's random 3x3 maps with 16 drones, in the
    size-free observation)."""

    TESTBED = None
    SWARM = None

    @staticmethod
    def associated_class():
        return MsetTaskClass

    def get_from_yaml(self, path: str | None = None) -> MsetTaskClass:
        """The task with the config of its yaml in :data:`CONF` (or the yaml at ``path``)."""
        return self.get_task(_read_yaml_config(str(path or CONF / "task" / "mset" / f"{self.name.lower()}.yaml")))


def export_benchmarl(experiment, stem, training: dict | None = None):
    """Write the shared actor of a BenchMARL experiment on an mset task (waypoint actions) as a
    weights-only model that ``mset run`` and ``mset bench`` fly, and check that it takes the
    actor's greedy actions. Returns the ``.npz`` path. Raises
    :class:`~mset_env.policies.models.ModelError` for an actor this format does not describe (one
    network per drone, a centralised actor, velocity actions, anything but an MLP)."""
    import numpy as np
    import torch
    from torchrl.modules import MultiAgentMLP

    from mset_env.envs.parallel import parallel_env
    from mset_env.policies.models import ModelError, check_same_actions, load_model, save_model, torch_mlp_layers

    task = experiment.task
    if not isinstance(task, MsetTaskClass):
        raise ValueError(f"the experiment's task is {task!r}, not an mset task")
    if experiment.continuous_actions:
        raise ModelError("only waypoint (discrete) actors export as weights-only models; this one flies velocities")
    actors = [m for m in experiment.policy.modules() if isinstance(m, MultiAgentMLP)]
    if len(actors) != 1 or not actors[0].share_params or actors[0].centralized:
        raise ModelError("only one MLP actor shared by every drone, on each drone's own observation, exports "
                         "as a weights-only model (experiment.share_policy_params=true, the mlp model)")
    actor = actors[0]
    layers = torch_mlp_layers([("actor", actor._empty_net)])
    arrays = {"actor." + ".".join(key): value.detach().cpu().numpy()
              for key, value in actor.params.items(True, True)}
    c = task.config
    probe = parallel_env(**task.env_kwargs(False))
    agent = probe.possible_agents[0]
    env = {"mission": c["mission"], "n_drones": [c["n_drones"]], "action_mode": "waypoint",
           "max_cycles": c["max_cycles"], "mission_seed": None, "action_repeat": c["action_repeat"],
           "mission_seeds": None if c["mission_seeds"] is None else list(c["mission_seeds"]), "env_kwargs": c["env"]}
    record = {"seed": experiment.seed, "frames": experiment.total_frames, "iterations": experiment.n_iters_performed,
              **(training or {})}
    path = save_model(stem, layers, arrays, probe.observation_space(agent), probe.action_space(agent), env,
                      "benchmarl", type(experiment.algorithm).__name__.upper(), record)
    probe.close()

    def greedy(obs: np.ndarray) -> np.ndarray:  # the actor itself, a whole swarm of drones per row
        n = actor.n_agents
        rows = -(-len(obs) // n)
        padded = np.zeros((rows * n, obs.shape[1]), np.float32)
        padded[:len(obs)] = obs
        with torch.no_grad():
            logits = actor(torch.from_numpy(padded).reshape(rows, n, -1))
        return logits.argmax(-1).reshape(-1)[:len(obs)].numpy()

    check_same_actions(load_model(path), greedy)
    return path


def export_checkpoint(checkpoint, stem):
    """:func:`export_benchmarl` of a BenchMARL checkpoint (``<experiment>/checkpoints/checkpoint_*.pt``,
    with ``config.pkl`` beside ``checkpoints``). Unpickles both: trusted files only."""
    from benchmarl.experiment import Experiment

    checkpoint = Path(checkpoint)
    if not (checkpoint.parent.parent / "config.pkl").is_file():
        raise ValueError(f"{checkpoint}: not a BenchMARL checkpoint (no config.pkl in {checkpoint.parent.parent})")
    import tempfile

    # Rebuilt on the CPU, with no logger and its output in a scratch folder: exporting writes
    # nothing beside the training run and starts no logging run.
    with tempfile.TemporaryDirectory() as scratch, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        patch = {"loggers": [], "save_folder": scratch, "sampling_device": "cpu", "train_device": "cpu",
                 "buffer_device": "cpu", "restore_map_location": "cpu", "render": False, "create_json": False}
        experiment = Experiment.reload_from_file(str(checkpoint), experiment_patch=patch)
        return export_benchmarl(experiment, stem, {"source": str(checkpoint)})


def register() -> None:
    """Make BenchMARL's registry know the ``mset/...`` tasks (what ``task=mset/testbed`` looks up)."""
    task_config_registry.update({f"mset/{task.name.lower()}": task for task in MsetTask})
    warnings.filterwarnings("ignore", message=_NO_DATACLASS)


DEFAULTS = {"task": "mset/testbed", "experiment.loggers": "[csv]", "experiment.prefer_continuous_actions": "false",
            "experiment.checkpoint_at_end": "true", "hydra.searchpath": f"[file://{CONF}]"}
"""The overrides :func:`main` adds unless given: the testbed task, the CSV logger (BenchMARL's
default adds wandb), waypoint actions for algorithms that take either kind, a checkpoint at the
end (for ``mset export-model``), the tasks' yaml."""


def main(argv: list[str] | None = None) -> None:
    """``benchmarl.run`` with the mset tasks and :data:`DEFAULTS`: the arguments are Hydra overrides
    (``algorithm=mappo task=mset/testbed experiment.max_n_iters=10 ...``)."""
    import sys

    from benchmarl.run import hydra_experiment

    register()
    args = list(sys.argv[1:] if argv is None else argv)
    given = {a.split("=", 1)[0].lstrip("+~") for a in args}
    args += [f"{key}={value}" for key, value in DEFAULTS.items() if key not in given]
    saved = sys.argv
    sys.argv = [saved[0], *args]
    try:
        hydra_experiment()
    finally:
        sys.argv = saved


register()

if __name__ == "__main__":
    main()
