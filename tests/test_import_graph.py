"""The package's static import graph: no cycles, counting imports inside functions too.

Every module of the package is parsed (not imported): ``mset_env/**/*.py``, ``baselines/*.py`` as
``mset_env.baselines.*`` and ``hardware/*.py`` as ``mset_env.hardware.*``. An edge ``a -> b`` is
an import of our module ``b`` anywhere in ``a`` (``import b``, ``from b import x``, relative
imports resolved, ``from pkg import b`` for a submodule ``b``). The parent packages that Python
imports on the way to ``b`` are not edges: they are imported before ``b`` runs, not by it.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FOLDERS = {"mset_env": ROOT / "mset_env", "mset_env.baselines": ROOT / "baselines",
           "mset_env.hardware": ROOT / "hardware"}


def _modules() -> dict[str, tuple[Path, bool]]:
    """Module name -> (file, is a package)."""
    out = {}
    for package, folder in FOLDERS.items():
        for path in sorted(folder.rglob("*.py")):
            parts = [package, *path.relative_to(folder).with_suffix("").parts]
            is_package = parts[-1] == "__init__"
            out[".".join(parts[:-1] if is_package else parts)] = (path, is_package)
    return out


def _imports(name: str, path: Path, is_package: bool, known: set[str]) -> dict[str, int]:
    """Our modules that ``name`` imports, each with the line of its first import."""
    found: dict[str, int] = {}

    def add(target: str, line: int) -> None:
        if target in known and target != name:
            found.setdefault(target, line)

    package = name if is_package else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - (node.level - 1)])
                source = f"{base}.{node.module}" if node.module else base
            else:
                source = node.module
            for alias in node.names:
                submodule = f"{source}.{alias.name}"
                add(submodule if submodule in known else source, node.lineno)
    return found


def import_graph() -> dict[str, dict[str, int]]:
    modules = _modules()
    known = set(modules)
    return {name: _imports(name, path, is_package, known) for name, (path, is_package) in modules.items()}


def find_cycle(graph: dict[str, dict[str, int]]) -> list[str] | None:
    """One cycle ``[a, b, ..., a]`` of the graph, or None."""
    state: dict[str, str] = {}  # "open" while on the current path, "done" once fully explored
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = "open"
        path.append(node)
        for nxt in sorted(graph.get(node, {})):
            if state.get(nxt) == "open":
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        path.pop()
        state[node] = "done"
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def _describe(graph: dict[str, dict[str, int]], cycle: list[str]) -> str:
    files = {name: path.relative_to(ROOT) for name, (path, _) in _modules().items()}
    return "\n".join(f"  {a} -> {b}  ({files[a]}:{graph[a][b]})" for a, b in zip(cycle, cycle[1:]))


def _closure(graph, start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        node = todo.pop()
        if node not in seen:
            seen.add(node)
            todo.extend(graph.get(node, {}))
    return seen


def test_the_parser_sees_imports_inside_functions_and_relative_ones():
    graph = import_graph()
    assert "mset_env.bench" in graph["mset_env.cli"]  # `from mset_env import bench` inside a function
    assert "mset_env.hardware" in graph["mset_env.cli"]  # `from mset_env import hardware as hw`
    assert "mset_env.policies.trace" in graph["mset_env.hardware"]  # `from ..trace import ...` in an __init__
    assert "mset_env.policies.policy" in graph["mset_env.baselines.planned"]  # `from ..policy import Policy`
    assert "mset_env" not in graph["mset_env.baselines.planned"]  # parent packages are not edges


def test_the_import_graph_has_no_cycle():
    graph = import_graph()
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle:\n" + _describe(graph, cycle)


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {"a": 1}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b": 1}, "b": {}, "c": {"a": 1, "b": 1}}) is None


def test_the_policy_registry_imports_no_method_and_no_training_framework():
    reached = _closure(import_graph(), "mset_env.policies.policy")
    for module in ("planned", "potential", "scheduling"):
        assert f"mset_env.baselines.{module}" not in reached
    assert not reached & {"mset_env.train.sb3", "mset_env.train.rllib", "mset_env.env", "mset_env.envs.central"}


# The layer on top: the only modules of the environment package that may import the methods or the
# hardware adapter (the policy registry reaches them through string entry points).
TOP_LAYER = {"mset_env.cli", "mset_env.bench", "mset_env.mset_results"}  # the CLI and the two benchmarks


def test_the_environment_package_imports_baselines_and_hardware_only_from_the_top_layer():
    graph = import_graph()
    own = [m for m in graph if m.startswith("mset_env.") and not m.startswith(("mset_env.baselines", "mset_env.hardware"))]
    assert "mset_env.sim.core" in own and "mset_env.policies.policy" in own and "mset_env.train.sb3" in own
    offenders = {m: sorted(d for d in graph[m] if d.startswith(("mset_env.baselines", "mset_env.hardware")))
                 for m in own if m not in TOP_LAYER}
    assert not {m: d for m, d in offenders.items() if d}, offenders
    reached = set().union(*(_closure(graph, m) for m in own if m not in TOP_LAYER))
    assert not {m for m in reached if m.startswith(("mset_env.baselines", "mset_env.hardware"))}


def test_the_old_policy_path_is_the_same_registry():
    from mset_env.baselines import policy as old
    from mset_env.policies import policy

    assert old.make_policy is policy.make_policy and old.POLICIES is policy.POLICIES and old.Policy is policy.Policy


def test_the_episode_loop_imports_no_environment():
    graph = import_graph()
    assert not _closure(graph, "mset_env.policies.rollout") & {"mset_env.env", "mset_env.envs.central", "mset_env"}
    tree = ast.parse((ROOT / "mset_env" / "policies" / "rollout.py").read_text(encoding="utf-8"))
    third_party = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import)
                   for alias in node.names}
    third_party |= {node.module.split(".")[0] for node in ast.walk(tree)
                    if isinstance(node, ast.ImportFrom) and node.module and not node.level}
    assert not third_party & {"pettingzoo", "gymnasium"}


def test_the_flat_module_paths_of_0_1_give_the_moved_modules_with_a_warning():
    import importlib
    import sys
    import warnings

    import mset_env

    for old, new in mset_env._MOVED.items():
        sys.modules.pop(f"mset_env.{old}", None)
        try:
            importlib.import_module(f"mset_env.{new}")
        except ImportError as exc:  # a module that needs an extra (train_sb3 on a base install)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                with pytest.raises(ImportError, match=re.escape(str(exc))):
                    importlib.import_module(f"mset_env.{old}")
            continue
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            module = importlib.import_module(f"mset_env.{old}")
        assert module is importlib.import_module(f"mset_env.{new}"), old
        assert any(issubclass(w.category, DeprecationWarning) and f"mset_env.{new}" in str(w.message)
                   for w in caught), old
    from mset_env.world import World  # a name through the old path
    assert World is mset_env.World


def test_no_module_of_the_package_uses_a_moved_path():
    import mset_env

    graph_names = set(import_graph())
    moved = {f"mset_env.{old}" for old in mset_env._MOVED}
    assert not graph_names & moved  # no file sits at an old path
    for name, (path, _) in _modules().items():
        text = path.read_text(encoding="utf-8")
        for old in moved:
            assert f"{old} " not in text and f"{old}\n" not in text and f"{old}:" not in text, (name, old)
