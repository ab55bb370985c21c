"""mset-env: the M-SET drone-swarm sensing testbed as a PettingZoo environment and benchmark.

    import mset_env
    env = mset_env.parallel_env(mission="testbed", n_drones=4)

Importing the package registers the ``mset/...`` ids with PettingZoo and Gymnasium.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version as _version
from pathlib import Path as _Path


def _extend_path_in_source_tree() -> None:
    """In a source checkout, ``mset_env.baselines`` and ``mset_env.hardware`` live in the top-level
    ``baselines/`` and ``hardware/`` folders (installs map them with ``package-dir``). Let imports
    from the checkout find them too, e.g. pytest run from the repository root."""
    here = _Path(__file__).resolve().parent
    root = here.parent
    if (root / "pyproject.toml").is_file() and not (here / "baselines").exists() \
            and (root / "baselines" / "__init__.py").is_file():
        __path__.append(str(root))


_extend_path_in_source_tree()

from .energy import CRAZYFLIE_2_1, DronePreset, PowerModel
from .env import MsetParallelEnv, env, parallel_env, raw_env
from .missions import Mission, MissionError, grid, load_mset_csv, load_pneuma, testbed
from .registration import gymnasium_ids, pettingzoo_ids, register_all
from .report import MissionReport
from .world import World, WorldConfig

try:
    __version__ = _version("mset-env")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

register_all()

__all__ = [
    "CRAZYFLIE_2_1", "DronePreset", "PowerModel", "MsetParallelEnv", "env", "parallel_env", "raw_env",
    "Mission", "MissionError", "grid", "load_mset_csv", "load_pneuma", "testbed", "MissionReport",
    "World", "WorldConfig", "pettingzoo_ids", "gymnasium_ids", "__version__",
]
