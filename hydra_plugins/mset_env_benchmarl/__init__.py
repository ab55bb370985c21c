"""mset-env's Hydra plugin: ``python -m benchmarl.run task=mset/testbed`` finds the mset tasks.

Hydra imports every module under ``hydra_plugins`` when an app starts. When that app is BenchMARL
(``benchmarl`` already imported), this plugin registers the ``mset/...`` tasks in BenchMARL's task
registry and adds ``mset_env/train/benchmarl_conf`` (their yaml) to the config search path. Under
any other Hydra app it does nothing.
"""

from __future__ import annotations

import sys

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin


class MsetEnvSearchPathPlugin(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        if "benchmarl" not in sys.modules:
            return
        from mset_env.train.benchmarl_task import CONF, register

        register()
        search_path.append(provider="mset-env", path=f"file://{CONF}")
