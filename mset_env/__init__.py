"""mset-env: the M-SET drone-swarm sensing testbed as a PettingZoo environment and benchmark.

    import mset_env
    env = mset_env.parallel_env(mission="testbed", n_drones=4)
    venv = mset_env.vector_env(mission="testbed", n_drones=4, num_envs=256)

Importing the package registers the ``mset/...`` ids with PettingZoo and Gymnasium (string entry
points: no environment module is imported until an env is made). The environments themselves are
loaded on first use of ``parallel_env``, ``env``, ``vector_env``, ..., so that importing the
simulation core (``mset_env.sim.world``, ``mset_env.missions``, ...) stays light.

The package's rooms follow the data's way: ``missions`` (and ``files``, every file read or
written) -> ``sim`` (world, physics, sensing, metrics, observations, rewards, the core that steps
them, the settings) -> ``envs`` (the PettingZoo, central and vector envs, their batches and worker
processes, rendering, the ids) -> ``policies`` (the contract and registry, weights-only models,
rollouts, traces) -> ``train``, ``bench`` and the ``cli`` on top; the paper's methods live in
``mset_env.baselines`` and the Crazyflie adapter in ``mset_env.hardware``.
"""

from __future__ import annotations

import sys as _sys
import warnings as _warnings
from importlib import abc as _abc, import_module
from importlib.util import spec_from_loader as _spec_from_loader
from importlib.metadata import PackageNotFoundError, version as _version

from .sim.energy import CRAZYFLIE_2_1, DronePreset, PowerModel
from .missions import Mission, MissionError, grid, load_mset_csv, load_pneuma, testbed
from .envs.registration import gymnasium_ids, pettingzoo_ids, register_all
from .sim.report import MissionReport

try:
    __version__ = _version("mset-env")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

register_all()

# Loaded on first access (PEP 562): name -> module that defines it.
_LAZY = {
    "MsetParallelEnv": "envs.parallel", "env": "envs.parallel", "parallel_env": "envs.parallel",
    "raw_env": "envs.parallel", "MsetVectorEnv": "envs.vector", "vector_env": "envs.vector",
    "TeamRewards": "envs.vector", "tile_frames": "envs.render", "MsetCentralEnv": "envs.central",
    "MsetCentralVectorEnv": "envs.central", "World": "sim.world", "WorldConfig": "sim.world",
}

# The flat module paths of 0.1 (``mset_env.world``, ...), kept for one version: importing one gives
# the module at its new place (the same module object, so pickles and isinstance checks hold)
# with a DeprecationWarning. They go in 0.3.
_MOVED = {
    **{name: f"sim.{name}" for name in ("actions", "checks", "controller", "core", "energy", "geometry",
                                          "metrics", "report", "settings", "spatial", "task", "world")},
    **{name: f"envs.{name}" for name in ("batch", "central", "parallel", "registration", "render", "vector",
                                           "workers")},
    **{name: f"policies.{name}" for name in ("models", "policy", "rollout", "trace")},
    "train_sb3": "train.sb3", "train_rllib": "train.rllib",
}


class _MovedModules(_abc.MetaPathFinder, _abc.Loader):
    """Finds ``mset_env.<old name>`` and loads it as the module at its new path."""

    def find_spec(self, fullname, path=None, target=None):
        old = fullname.partition(f"{__name__}.")[2]
        if fullname.startswith(f"{__name__}.") and old in _MOVED:
            return _spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        new = f"{__name__}.{_MOVED[spec.name.rpartition('.')[2]]}"
        _warnings.warn(f"{spec.name} is now {new}; the old path works until mset-env 0.3", DeprecationWarning,
                       stacklevel=2)
        return import_module(new)

    def exec_module(self, module) -> None:  # the module at its new path is loaded already
        pass


if not any(isinstance(f, _MovedModules) for f in _sys.meta_path):
    _sys.meta_path.append(_MovedModules())


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "CRAZYFLIE_2_1", "DronePreset", "PowerModel", "MsetParallelEnv", "env", "parallel_env", "raw_env",
    "MsetVectorEnv", "vector_env", "TeamRewards", "tile_frames", "MsetCentralEnv", "MsetCentralVectorEnv",
    "Mission", "MissionError", "grid", "load_mset_csv", "load_pneuma", "testbed", "MissionReport",
    "World", "WorldConfig", "pettingzoo_ids", "gymnasium_ids", "__version__",
]
