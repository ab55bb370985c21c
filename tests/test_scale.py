"""M-SET's random maps (``mset-random<R>x<C>``), the ``scale`` preset, and the planned methods on
swarms of 16 drones over 1 m cells at the Crazyflie's 0.1 m/s."""

from dataclasses import asdict

import numpy as np
import pytest

import mset_env
from mset_env.policies.policy import make_policy, run_episode
from mset_env.bench import PRESETS, SweepConfig, SweepConfigError, plan_runs
from mset_env.missions import MissionError, is_generated, mset_random, resolve_mission


# ----------------------------------------------------------------------------- the mission family

def test_mset_random_has_msets_geometry():
    m = mset_random(2, 3, seed=5)
    # Cells 1 m apart at the integer points (i, j), i = 1..2 along x, j = 1..3 along y, in M-SET's order.
    assert m.cell_centres.tolist() == [[1, 1], [1, 2], [1, 3], [2, 1], [2, 2], [2, 3]]
    assert np.all(m.cell_sizes == 1.0)
    assert set(m.requirements) <= set(range(1, 11)) and np.all(m.requirements == np.round(m.requirements))
    # M-SET's 16 bases on the ring [0, 3] x [0, 4]: corners, then 1/2, 3/4 and 1/4 of each edge.
    expected = {(0, 0), (3, 0), (0, 4), (3, 4), (1.5, 0), (0, 2), (3, 2), (1.5, 4), (2.25, 0), (0, 3), (3, 3),
                (2.25, 4), (0.75, 0), (0, 1), (3, 1), (0.75, 4)}
    assert {tuple(b) for b in m.bases.tolist()} == expected and m.n_bases == 16
    xmin, ymin, xmax, ymax = m.arena
    assert xmin < 0 and ymin < 0 and xmax > 3 and ymax > 4


def test_mset_random_is_seeded_and_resolved_by_name():
    a = resolve_mission("mset-random3x3", seed=7)
    b = resolve_mission("MSET-Random3x3 ", seed=7)
    assert a.name == "mset-random3x3-s7" and np.array_equal(a.requirements, b.requirements)
    assert np.array_equal(a.requirements, mset_random(3, 3, seed=7).requirements)
    draws = {tuple(resolve_mission("mset-random3x3", seed=s).requirements) for s in range(10)}
    assert len(draws) == 10
    assert is_generated("mset-random8x8") and not is_generated("mset-random8")
    with pytest.raises(MissionError, match="mset-random"):
        resolve_mission("mset-random3")
    with pytest.raises(MissionError, match="rows and cols"):
        mset_random(0, 3)


def test_mset_random_flies_in_the_env_and_resamples():
    env = mset_env.parallel_env("mset-random4x4", n_drones=16, mission_seed=1, resample_mission=True)
    env.reset(seed=0)
    first = env.unwrapped.mission_start()["mission"].requirements.copy()
    env.reset(seed=1)
    assert env.unwrapped.mission_start()["mission"].n_cells == 16
    assert not np.array_equal(first, env.unwrapped.mission_start()["mission"].requirements)
    env.close()


# ----------------------------------------------------------------------------- the scale preset

def _counts(config):
    out = {}
    for run in plan_runs(config):
        out.setdefault((run.mission, run.n_drones), set()).add(run.map)
    return {key: len(maps) for key, maps in out.items()}


def test_scale_preset_is_msets_sweep():
    counts = _counts(PRESETS["scale"])
    expected = {}
    for size in ("2x3", "3x3"):
        expected.update({(f"mset-random{size}", n): 20 for n in (1, 2, 4, 8, 16)})
    for size in ("4x4", "5x5"):
        expected.update({(f"mset-random{size}", n): 10 for n in (2, 4, 8, 16)})
    expected.update({("mset-random8x8", n): 5 for n in (4, 8, 16)})
    expected[("mset-random10x10", 64)] = 3
    assert counts == expected
    assert {run.method for run in plan_runs(PRESETS["scale"])} == {"epos", "epos-ca", "epos-pf", "greedy-pf"}


def test_per_mission_narrows_the_options():
    settings = asdict(PRESETS["scale"])
    settings.update(drones=[16], maps="0-1")
    counts = _counts(SweepConfig.from_dict(settings))  # as `mset bench --preset scale --drones 16 --maps 0-1`
    assert counts == {(f"mset-random{s}", 16): 2 for s in ("2x3", "3x3", "4x4", "5x5", "8x8")}
    assert SweepConfig.from_dict(asdict(PRESETS["scale"])) == PRESETS["scale"]  # a JSON round trip
    with pytest.raises(SweepConfigError, match="no runs"):
        SweepConfig(missions=("mset-random2x3",), drones=(64,), per_mission={"mset-random2x3": {"drones": [16]}})
    with pytest.raises(SweepConfigError, match="per_mission"):
        SweepConfig(per_mission={"testbed": {"n": [1]}})
    with pytest.raises(SweepConfigError, match="drones"):
        SweepConfig(per_mission={"testbed": {"drones": [0]}})


# ----------------------------------------------------------------------------- flying the swarm

def _fly(method, mission, n, k):
    return run_episode(mset_env.parallel_env(mission, n_drones=n, mission_seed=k), make_policy(method), seed=k)


@pytest.mark.slow  # several seconds: CI runs it with the slow tier
def test_epos_ca_completes_with_less_risk_than_epos():
    ca, straight = _fly("epos-ca", "mset-random3x3", 16, 0), _fly("epos", "mset-random3x3", 16, 0)
    assert ca.completed and ca.risk_ratio < straight.risk_ratio