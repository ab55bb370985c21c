"""mset-env: the M-SET drone-swarm sensing testbed as a PettingZoo environment and benchmark.

    import mset_env
    env = mset_env.parallel_env(mission="testbed", n_drones=4)
    venv = mset_env.vector_env(mission="testbed", n_drones=4, num_envs=256)

Importing the package registers the ``mset/...`` ids with PettingZoo and Gymnasium (string entry
points: no environment module is imported until an env is made). The environments themselves are
loaded on first use of ``parallel_env``, ``env``, ``vector_env``, ..., so that importing the
simulation core (``mset_env.world``, ``mset_env.missions``, ...) stays light.
"""

from __future__ import annotations

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version as _version

from .energy import CRAZYFLIE_2_1, DronePreset, PowerModel
from .missions import Mission, MissionError, grid, load_mset_csv, load_pneuma, testbed
from .registration import gymnasium_ids, pettingzoo_ids, register_all
from .report import MissionReport

try:
    __version__ = _version("mset-env")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

register_all()

# Loaded on first access (PEP 562): name -> module that defines it.
_LAZY = {
    "MsetParallelEnv": "parallel", "env": "parallel", "parallel_env": "parallel", "raw_env": "parallel",
    "MsetVectorEnv": "vector", "vector_env": "vector", "TeamRewards": "vector", "tile_frames": "render",
    "MsetCentralEnv": "central", "MsetCentralVectorEnv": "central",
    "World": "world", "WorldConfig": "world",
}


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
