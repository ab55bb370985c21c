"""SPEC 2: the core is split by job and imports no env module, no RL library, no PettingZoo/Gymnasium."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CORE = ["sim/world", "sim/metrics", "sim/task", "sim/controller", "sim/geometry", "missions", "sim/energy", "sim/spatial",
        "sim/report", "sim/core", "sim/settings", "sim/actions", "sim/checks"]
ENV_MODULES = {"mset_env.envs.parallel", "mset_env.envs.central", "mset_env.envs.vector"}
HEAVY = ("torch", "ray", "cflib", "stable_baselines3")


def test_importing_the_core_epos_and_hardware_loads_no_env_module_nor_rl_library():
    code = ("import sys, mset_env.sim.world, mset_env.baselines.epos, mset_env.baselines.plans, mset_env.baselines.costs, "
            "mset_env.hardware, mset_env.sim.metrics, mset_env.missions, mset_env.sim.energy\n"
            "print(' '.join(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    loaded = set(out.split())
    assert not loaded & ENV_MODULES
    assert not {m for m in loaded if m.split(".")[0] in HEAVY}
    assert "mset_env.sim.world" in loaded and "mset_env.hardware" in loaded  # the check can see modules


def test_making_an_env_loads_it_on_demand():
    code = ("import sys, mset_env\nassert 'mset_env.envs.parallel' not in sys.modules\n"
            "env = mset_env.parallel_env()\nprint('mset_env.envs.parallel' in sys.modules, callable(mset_env.env))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    assert out.split() == ["True", "True"]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module)
    return names


@pytest.mark.parametrize("module", CORE)
def test_core_modules_import_neither_pettingzoo_nor_gymnasium(module):
    names = _imports(ROOT / "mset_env" / f"{module}.py")
    top = {n.split(".")[0] for n in names}
    assert not top & {"pettingzoo", "gymnasium", *HEAVY}, sorted(names)


@pytest.mark.parametrize("module", CORE + ["policies/rollout", "policies/trace"])
def test_core_modules_import_no_env_module(module):
    tree = ast.parse((ROOT / "mset_env" / f"{module}.py").read_text(encoding="utf-8"))
    package = ["mset_env", *module.split("/")[:-1]]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            target = node.module or ""
            base = ".".join(package[:len(package) - node.level + 1])
            full = (f"{base}.{target}" if target else base) if node.level else target
            names = {f"{full}.{a.name}" for a in node.names} | {full}
            assert not names & ENV_MODULES, f"{module} imports {sorted(names & ENV_MODULES)}"


def test_baselines_use_public_helpers_only():
    for path in (ROOT / "baselines").glob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("mset_env"):
                private = [a.name for a in node.names if a.name.startswith("_")]
                assert not private, f"{path.name} imports private {private} from {node.module}"
