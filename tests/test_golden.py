"""Golden results: a change that alters what the environment or the benchmark computes fails here.

Each case flies a fixed, seeded episode stream and hashes everything the env returns in two
digests: the dynamics (observations byte for byte, rewards, flags, each drone's cost) and the
infos (every key and number of them), so that a change of what the infos hold is told apart from
a change of the trajectories; the small sweep keeps every column of its
result rows but those that are no result (the run's key, wall time, plans generated). The values
are in ``tests/data/golden.json``. A change that alters results on purpose regenerates them in the
same commit and says why::

    python tests/test_golden.py --write
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

import mset_env

GOLDEN = Path(__file__).parent / "data" / "golden.json"

# name: (env keywords, steps); velocity or waypoint actions drawn from a generator seeded 7.
CASES = {
    "velocity": (dict(mission="testbed", n_drones=4, max_cycles=200), 500),
    "waypoint": (dict(mission="testbed", n_drones=4, action_mode="waypoint", max_cycles=200), 500),
    "individual": (dict(mission="testbed", n_drones=4, reward_mode="individual", max_cycles=150), 300),
    "wind": (dict(mission="grid3x3", n_drones=3, wind_mps=(0.4, -0.2), gust_std_mps=0.2, max_cycles=150), 300),
    "mission": (dict(mission="testbed", n_drones=4, action_mode="waypoint", task="mission",
                     waypoint_control="safe", reward_mode="individual", action_repeat=10), 150),
    "sparse64": (dict(mission="grid10x10", n_drones=64, max_cycles=40), 40),
}
VECTOR = (dict(mission="testbed", n_drones=4, num_envs=2, max_cycles=40), 200)  # autoresets every 40 steps
SWEEP = dict(methods=("epos", "epos-ca", "epos-pf", "greedy-pf"), drones=(1, 3), maps=(0, 1))
NOT_RESULTS = ("key", "wall_s", "plans_generated")


class _Digest:
    """A SHA-256 of arrays (dtype, shape and bytes) and of JSON-able values (exact float reprs)."""

    def __init__(self) -> None:
        self._h = hashlib.sha256()

    def add(self, value) -> None:
        if isinstance(value, np.ndarray):
            self._h.update(f"{value.dtype.str}{value.shape}".encode())
            self._h.update(np.ascontiguousarray(value).tobytes())
        elif isinstance(value, dict):
            for key in sorted(value):
                self._h.update(str(key).encode())
                self.add(value[key])
        elif isinstance(value, (list, tuple)):
            for item in value:
                self.add(item)
        else:
            self._h.update(repr(value.item() if isinstance(value, np.generic) else value).encode())

    def hexdigest(self) -> str:
        return self._h.hexdigest()


def _action(env, rng):
    if env.action_mode == "velocity":
        return rng.uniform(-1, 1, 2).astype(np.float32)
    return int(rng.integers(env.mission.n_cells + 2))


class _Digests:
    """The two digests of a run: the dynamics (observations, rewards, flags, costs) and the infos."""

    def __init__(self) -> None:
        self.dynamics, self.infos = _Digest(), _Digest()

    def reset(self, obs, info) -> None:
        self.dynamics.add(obs)
        self.infos.add(info)

    def step(self, obs, rewards, terms, truncs, info, costs) -> None:
        self.dynamics.add([obs, rewards, terms, truncs, costs])
        self.infos.add(info)

    def hexdigests(self) -> dict[str, str]:
        return {"dynamics": self.dynamics.hexdigest(), "infos": self.infos.hexdigest()}


def parallel_hash(kwargs: dict, steps: int) -> dict[str, str]:
    """Seeded random actions for ``steps`` steps, the env reset (unseeded) whenever an episode ends."""
    env = mset_env.parallel_env(**kwargs)
    rng = np.random.default_rng(7)
    digests = _Digests()
    digests.reset(*env.reset(seed=123))
    for _ in range(steps):
        if not env.agents:
            digests.reset(*env.reset())
        out = env.step({a: _action(env, rng) for a in env.agents})
        digests.step(*out, {a: i["cost"] for a, i in out[4].items()})
    env.close()
    return digests.hexdigests()


def vector_hash(kwargs: dict, steps: int) -> dict[str, str]:
    venv = mset_env.vector_env(**kwargs)
    rng = np.random.default_rng(7)
    digests = _Digests()
    digests.reset(*venv.reset(seed=123))
    b, n = venv.num_envs, venv.n_drones
    for _ in range(steps):
        out = venv.step(rng.uniform(-1, 1, (b, n, 2)))
        digests.step(*out, out[4]["cost"])
    venv.close()
    return digests.hexdigests()


def sweep_rows(out: Path) -> list[dict]:
    """The small sweep's result rows, sorted, without the columns that are no result."""
    from mset_env import bench

    rows = bench.sweep(bench.SweepConfig(**SWEEP), out, workers=1, progress=False)
    rows = [{k: v for k, v in row.items() if k not in NOT_RESULTS} for row in rows]
    return sorted(rows, key=lambda r: (r["method"], r["n_drones"], r["map"], r["seed"]))


def _golden() -> dict:
    return json.loads(GOLDEN.read_text(encoding="utf-8"))


@pytest.mark.parametrize("name", sorted(CASES))
def test_trajectories_are_the_golden_ones(name):
    assert parallel_hash(*CASES[name]) == _golden()["trajectories"][name]


def test_a_vector_env_with_autoresets_is_the_golden_one():
    assert vector_hash(*VECTOR) == _golden()["trajectories"]["vector"]


@pytest.mark.slow
def test_the_small_sweeps_results_are_the_golden_ones(tmp_path):
    rows = json.loads(json.dumps(sweep_rows(tmp_path / "sweep")))  # as stored: JSON numbers
    golden = _golden()["sweep"]
    assert [r["method"] for r in rows] == [r["method"] for r in golden]
    for row, want in zip(rows, golden):
        where = f"{row['method']}, {row['n_drones']} drones, map {row['map']}"
        assert row.keys() == want.keys(), where
        for column in want:
            assert row[column] == want[column], f"{where}: {column} is {row[column]!r}, was {want[column]!r}"


def write() -> None:
    """Compute every golden value anew and write them (see the module docstring)."""
    import tempfile

    trajectories = {name: parallel_hash(*case) for name, case in sorted(CASES.items())}
    trajectories["vector"] = vector_hash(*VECTOR)
    with tempfile.TemporaryDirectory() as folder:
        rows = sweep_rows(Path(folder) / "sweep")
    GOLDEN.write_text(json.dumps({"trajectories": trajectories, "sweep": rows}, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {GOLDEN}: {len(trajectories)} trajectory hashes, {len(rows)} sweep rows")


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_golden.py --write")
    write()
