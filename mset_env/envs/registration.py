"""Environment ids, registered with PettingZoo's and Gymnasium's registries on ``import mset_env``.

Ids are generated from one table of scenarios: ``mset/<Scenario>-v2`` (PettingZoo, parallel and AEC)
and ``mset/<Scenario>Central-v2`` (Gymnasium, one agent controlling the swarm; also
``gymnasium.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point")``). Every id accepts
the environment's keyword arguments as overrides, e.g.
``pettingzoo.make("parallel", "mset/Grid5x5-v2", n_drones=8, action_mode="waypoint")``.
Entry points are strings, so registering imports no environment module. The version history is on
the environment classes (``help(mset_env.MsetParallelEnv)``); asking for an older version (``-v1``, ``-v0``) names ``-v2``.
"""

from __future__ import annotations

import gymnasium
import pettingzoo

__all__ = ["SCENARIOS", "VERSION", "register_all", "pettingzoo_ids", "gymnasium_ids"]

VERSION = 2
_GRID_SIZES = ((3, 3), (5, 5), (10, 10))
_FIELD_SUFFIX = {"random": "", "gaussian": "Gaussian", "traffic": "Traffic", "regular": "Regular"}


def _scenarios() -> dict[str, dict]:
    table = {"Testbed": {"mission": "testbed"},
             # The whole mission, as the training recipe flies it (see mset_env.train.sb3.RECIPE).
             "TestbedMission": {"mission": "testbed", "task": "mission", "action_mode": "waypoint",
                                "waypoint_control": "safe", "action_repeat": 10}}
    for rows, cols in _GRID_SIZES:
        for field, suffix in _FIELD_SUFFIX.items():
            table[f"Grid{rows}x{cols}{suffix}"] = {"mission": f"grid{rows}x{cols}-{field}"}
    return table


SCENARIOS: dict[str, dict] = _scenarios()


def pettingzoo_ids() -> list[str]:
    return [f"mset/{name}-v{VERSION}" for name in SCENARIOS]


def gymnasium_ids() -> list[str]:
    return [f"mset/{name}Central-v{VERSION}" for name in SCENARIOS]


def register_all() -> None:
    """Register every scenario (idempotent: ids already present are left alone)."""
    for name, kwargs in SCENARIOS.items():
        pz_id = f"mset/{name}-v{VERSION}"
        if pz_id not in pettingzoo.parallel_registry:
            pettingzoo.register("parallel", pz_id, entry_point="mset_env.envs.parallel:parallel_env", kwargs=kwargs)
        if pz_id not in pettingzoo.aec_registry:
            pettingzoo.register("aec", pz_id, entry_point="mset_env.envs.parallel:env", kwargs=kwargs)
        gym_id = f"mset/{name}Central-v{VERSION}"
        if gym_id not in gymnasium.registry:
            gymnasium.register(gym_id, entry_point="mset_env.envs.central:MsetCentralEnv",
                               vector_entry_point="mset_env.envs.central:MsetCentralVectorEnv", kwargs=kwargs)
