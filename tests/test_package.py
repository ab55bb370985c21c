"""Packaging: the sub-packages mapped from the top-level folders import; memory stays flat."""

from __future__ import annotations

import gc
import importlib.util
import os
import pickle
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

import mset_env


def test_mapped_subpackages_import():
    import mset_env.baselines
    import mset_env.hardware

    assert mset_env.baselines.__name__ == "mset_env.baselines"
    assert mset_env.hardware.__name__ == "mset_env.hardware"


def test_report_round_trips_through_a_flat_dict():
    env = mset_env.parallel_env(n_drones=3, max_cycles=40)
    env.reset(seed=0)
    while env.agents:
        env.step({a: np.array([1.0, 0.3], np.float32) for a in env.agents})
    report = env.report()
    flat = report.to_dict()
    assert all(not isinstance(v, (list, dict)) for v in flat.values())
    assert mset_env.MissionReport.from_dict(flat) == report
    assert pickle.loads(pickle.dumps(report)) == report
    assert "risk_events_parallel" in flat and "energy_per_drone_j_2" in flat


@pytest.mark.slow
def test_a_hundred_episodes_do_not_grow_memory():
    env = mset_env.parallel_env(n_drones=4, max_cycles=60)
    rng = np.random.default_rng(0)

    def episodes(k):
        for _ in range(k):
            env.reset(seed=int(rng.integers(1000)))
            while env.agents:
                env.step({a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents})

    episodes(10)
    gc.collect()
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    episodes(100)
    gc.collect()
    grown = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    env.close()
    assert grown < 512 * 1024, f"memory grew by {grown} bytes over 100 episodes"


_NATIVE_GROWTH = """
import ctypes, gc, sys
import numpy as np
import mset_env

def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096

try:
    libc = ctypes.CDLL("libc.so.6")
    class Info(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in
                    "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost".split()]
    libc.mallinfo2.restype = Info
    def in_use():
        return libc.mallinfo2().uordblks
except (OSError, AttributeError):  # not glibc
    def in_use():
        return -1

env = mset_env.parallel_env("testbed", n_drones=4, **eval(sys.argv[1]))
acts = {a: np.full(2, 0.5, np.float32) for a in env.possible_agents}
def run(k):
    for s in range(k):
        env.reset(seed=s)
        env.step(acts)
# The allocators' high-water mark settles within a few thousand resets (0.5 to 2 MB seen after
# 1,000 of them, however long the run); what a leak adds only grows after that: 100 bytes a reset
# would be 1 MB over the 10,000 measured.
run(5000)
gc.collect()
r0, m0 = rss(), in_use()
run(10_000)
gc.collect()
print(rss() - r0, in_use() - m0 if m0 >= 0 else -1)
"""


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the process size from /proc")
@pytest.mark.parametrize("config", ["{}", "{'wind_mps': (0.5, 0.0), 'gust_std_mps': 0.2}"])
def test_ten_thousand_resets_do_not_grow_native_memory(config):
    """pymunk's native memory (spaces, batch buffers) is not seen by tracemalloc: the process size is."""
    out = subprocess.run([sys.executable, "-c", _NATIVE_GROWTH, config], capture_output=True, text=True,
                         check=True, timeout=300).stdout.split()
    rss_growth, malloc_growth = int(out[0]), int(out[1])
    assert rss_growth < 2 * 1024 * 1024, f"10,000 resets grew the process by {rss_growth} bytes"
    if malloc_growth != -1:
        assert malloc_growth < 256 * 1024, f"10,000 resets left {malloc_growth} more bytes allocated"


@pytest.mark.slow
def test_a_non_editable_install_ships_and_imports_every_module(tmp_path):
    """``pip install .`` (not the editable install): every module of the source tree is in the
    installed package and imports from there, with the package data."""
    from pathlib import Path

    import shutil

    root = Path(__file__).resolve().parents[1]
    source = tmp_path / "source"  # a copy: the build writes its build/ folder beside the sources
    source.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(root / name, source / name)
    for folder in ("mset_env", "baselines", "hardware", "hydra_plugins"):
        shutil.copytree(root / folder, source / folder, ignore=shutil.ignore_patterns("__pycache__"))
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                    "--target", str(target), str(source)], check=True, cwd=tmp_path)
    modules = [".".join(("mset_env", *p.relative_to(root / "mset_env").with_suffix("").parts))
               for p in (root / "mset_env").rglob("*.py") if p.stem != "__init__"]
    for folder in ("baselines", "hardware"):
        modules += [f"mset_env.{folder}.{p.stem}" for p in (root / folder).glob("*.py") if p.stem != "__init__"]
    assert len(modules) > 40
    # modules of an extra that this environment lacks (BenchMARL has its own CI environment)
    optional = {"mset_env.train.benchmarl_task": "benchmarl", "mset_env.train.torchrl_env": "torchrl"}
    modules = [m for m in modules if m not in optional or importlib.util.find_spec(optional[m]) is not None]
    code = ("import importlib, sys, mset_env\n"
            f"assert mset_env.__file__.startswith({str(target)!r}), mset_env.__file__\n"
            f"for name in {modules!r}:\n"
            "    importlib.import_module(name)\n"
            "from mset_env.policies.models import model_paths\n"
            "from mset_env.mset_results import committed_means\n"
            "assert committed_means()['tables']['2x3']['rows']\n"
            "print(len(sys.modules))\n")
    # -S: no site processing, so the editable install's path hook is not loaded; the third-party
    # libraries come from the venv's site-packages, after the installed copy.
    site = [p for p in sys.path if p.endswith("site-packages")]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(target), *site])}
    out = subprocess.run([sys.executable, "-S", "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert list((target / "mset_env" / "trained").glob("*.npz")), "the shipped model is missing"
    assert (target / "mset_env" / "py.typed").is_file()
    assert list(target.glob("mset_env-*.dist-info/licenses/LICENSE"))
    assert (target / "hydra_plugins" / "mset_env_benchmarl" / "__init__.py").is_file()
    tasks = sorted(p.name for p in (target / "mset_env" / "train" / "benchmarl_conf" / "task" / "mset").glob("*.yaml"))
    assert tasks == ["swarm.yaml", "testbed.yaml"]


def test_every_case_the_fast_tier_leaves_to_the_slow_one_names_a_collected_test(request):
    from conftest import COLLECTED, SLOW_CASES

    collected = request.config.stash[COLLECTED]
    if not {case.split("::")[0] for case in SLOW_CASES} <= {name.split("::")[0] for name in collected}:
        pytest.skip("only part of the suite was collected")
    for case in SLOW_CASES:
        base = case.split("[")[0]
        cases = {name for name in collected if name.split("[")[0] == base}
        assert cases, f"{case}: no such test"
        # A case list that comes from ../shared is empty without it (pytest's one NOTSET case).
        assert case in cases or cases == {f"{base}[NOTSET]"}, f"{case}: not a case of {base}"
