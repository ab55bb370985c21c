"""I-EPOS: exact to the Java reference, and the properties collective learning must have."""

from __future__ import annotations

import csv
import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from conftest import SHARED
from mset_env.baselines.costs import GlobalCost
from mset_env.baselines.epos import Tree, solve
from mset_env.baselines.epos_io import (EposFileError, java_double, load_dataset, read_config,
                                        read_plans, run_config, write_goal, write_plans)
from mset_env.baselines.javarandom import JavaRandom, java_shuffle
from mset_env.cli import main

REFERENCE = SHARED / "epos-reference"
CASES = sorted(p.name for p in REFERENCE.iterdir() if p.is_dir()) if REFERENCE.is_dir() else []
DATA = Path(__file__).parent / "data"


def _table(path: Path) -> list[list[str]]:
    with path.open() as handle:
        return [row for row in csv.reader(handle)][1:]


def _stats(path: Path) -> np.ndarray:
    """Per-run columns of an ``Iteration,Mean,Stdev,Run-0..`` file as (runs, iterations)."""
    return np.array([[float(v) for v in row[3:]] for row in _table(path)]).T


def _solve_case(case: str):
    cfg = read_config(REFERENCE / case / "epos.properties")
    plans, scores, goal = load_dataset(cfg)
    result = solve(plans, goal, iterations=cfg.num_iterations, children=cfg.num_children,
                   alpha=cfg.alpha, beta=cfg.beta, cost=cfg.global_cost, scaling=cfg.scaling,
                   simulations=cfg.num_simulations, java_compat=True, scores=scores,
                   local_cost=cfg.local_cost)
    return result, goal


def _assert_matches_java(case: str, out: Path, result) -> None:
    java = REFERENCE / case / "java-output"
    sel = np.array([[int(v) for v in row[2:]] for row in _table(java / "selected-plans.csv")])
    assert np.array_equal(sel.reshape(result.selections.shape), result.selections)
    for name in ("global-cost", "local-cost", "unfairness", "global-complex-cost"):
        np.testing.assert_allclose(_stats(out / f"{name}.csv"), _stats(java / f"{name}.csv"), rtol=1e-9, atol=0)
    ours = np.array([[float(v) for v in row] for row in _table(out / "global-response.csv")])
    theirs = np.array([[float(v) for v in row] for row in _table(java / "global-response.csv")])
    np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=1e-12)
    assert _table(out / "termination.csv") == _table(java / "termination.csv")


@pytest.mark.skipif(not CASES, reason="../shared/epos-reference is absent")
@pytest.mark.parametrize("case", CASES)
def test_java_compat_reproduces_the_reference_through_the_api(case, tmp_path):
    from mset_env.baselines.epos_io import write_outputs

    result, goal = _solve_case(case)
    _assert_matches_java(case, write_outputs(tmp_path, result, goal), result)


@pytest.mark.skipif(not CASES, reason="../shared/epos-reference is absent")
@pytest.mark.parametrize("case", CASES)
def test_mset_epos_is_a_drop_in_replacement(case, tmp_path, capsys):
    assert main(["epos", str(REFERENCE / case / "epos.properties"), "--out", str(tmp_path)]) == 0
    assert "outputs in" in capsys.readouterr().out
    result, _ = _solve_case(case)
    _assert_matches_java(case, tmp_path, result)


@pytest.mark.parametrize("case", json.loads((DATA / "epos_default_golden.json").read_text()),
                         ids=lambda c: c["name"])
def test_default_mode_matches_our_golden_files(case):
    result = solve(np.array(case["plans"]), np.array(case["target"]), cost=case["cost"],
                   scaling=case["scaling"], children=case["children"], iterations=case["iterations"],
                   simulations=case["simulations"], seed=case["seed"])
    assert result.selections.tolist() == case["selections"]
    np.testing.assert_allclose(result.global_cost, case["global_cost"], rtol=1e-9)


# ----------------------------------------------------------------------------- properties

def _instance(seed, n=7, p=4, d=5):
    rng = np.random.default_rng(seed)
    return rng.random((n, p, d)) * 10, rng.random(d) * 10


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10**6), st.sampled_from(["var", "rss", "rmse", "xcorr", "sqr"]),
       st.sampled_from(["unit-length", "std", "min-max"]), st.integers(1, 4), st.booleans())
def test_root_cost_never_increases_and_response_is_the_sum(seed, cost, scaling, k, java):
    plans, target = _instance(seed, n=int(np.random.default_rng(seed).integers(1, 20)))
    r = solve(plans, target, cost=cost, scaling=scaling, children=k, iterations=15, simulations=2,
              seed=seed, java_compat=java)
    assert np.all(np.diff(r.complex_cost, axis=1) <= 1e-12 * np.maximum(1, np.abs(r.complex_cost[:, :-1])))
    n = plans.shape[0]
    for s in range(2):
        for t in range(15):
            picked = plans[np.arange(n), r.selections[s, t]].sum(axis=0)
            np.testing.assert_allclose(r.global_response[s, t], picked, rtol=1e-9, atol=1e-9)
            assert r.global_cost[s, t] == pytest.approx(float(GlobalCost(
                cost.upper(), target, scaling.upper(), goal_scaling="STD" if java else None)(picked[None])[0]),
                rel=1e-7, abs=1e-9)


def _greedy(plans, cost, tree: Tree):
    """Iteration 0 by direct recursion: each vertex picks the best plan for its subtree."""
    n = plans.shape[0]
    agent = n - 1 - np.arange(n)
    choice = np.zeros(n, np.int64)

    def response(slot):
        total = np.zeros(plans.shape[2])
        for kid in range(slot * tree.children + 1, min(slot * tree.children + tree.children + 1, n)):
            total += response(kid)
        a = agent[slot]
        choice[a] = int(np.argmin(cost(total[None] + plans[a])))
        return total + plans[a, choice[a]]

    response(0)
    return choice


@pytest.mark.parametrize("seed", range(20))
def test_iteration_zero_is_a_greedy_recursion_over_the_tree(seed):
    plans, target = _instance(seed, n=13, p=5, d=6)
    for k in (2, 3):
        r = solve(plans, target, cost="rss", children=k, iterations=1)
        cost = GlobalCost("RSS", target, "UNIT-LENGTH")
        assert r.selections[0, 0].tolist() == _greedy(plans, cost, Tree(13, k)).tolist()


@pytest.mark.slow
def test_few_combinations_beat_the_result_on_tiny_instances():
    shares = []
    combos = np.array(list(itertools.product(range(4), repeat=7)))  # 16,384 joint selections
    for seed in range(200):
        plans, target = _instance(seed)
        r = solve(plans, target, cost="rss", iterations=40)
        totals = plans[np.arange(7), combos].sum(axis=1)
        costs = GlobalCost("RSS", target, "UNIT-LENGTH")(totals)
        shares.append(float(np.mean(costs < r.global_cost[0, -1] - 1e-12)))
    assert np.mean(shares) < 0.01, f"mean share of better combinations {np.mean(shares):.4f}"


def test_same_seed_same_result_and_seed_matters_for_ties():
    rng = np.random.default_rng(3)
    plans = rng.integers(0, 2, (15, 6, 4)).astype(float)  # many exact ties
    a = solve(plans, None, cost="var", iterations=10, simulations=2, seed=5)
    b = solve(plans, None, cost="var", iterations=10, simulations=2, seed=5)
    assert np.array_equal(a.selections, b.selections)
    others = [solve(plans, None, cost="var", iterations=10, simulations=2, seed=s).selections for s in range(6, 10)]
    assert any(not np.array_equal(a.selections, o) for o in others)


def test_default_mode_equals_java_mode_without_ties_or_quirks():
    plans, _ = _instance(11, n=20, p=6, d=8)
    a = solve(plans, None, cost="var", iterations=20, simulations=1)
    b = solve(plans, None, cost="var", iterations=20, simulations=1, java_compat=True)
    assert np.array_equal(a.selections, b.selections)


def test_local_costs_and_weights_steer_the_selection():
    plans, target = _instance(4, n=15, p=8, d=10)
    plain = solve(plans, target, cost="rss", iterations=20)
    thrifty = solve(plans, target, cost="rss", iterations=20, beta=0.9)
    assert thrifty.local_cost[0, -1] < plain.local_cost[0, -1]
    fair = solve(plans, target, cost="rss", iterations=20, alpha=0.9)
    assert fair.unfairness[0, -1] <= plain.unfairness[0, -1]
    custom = solve(plans, target, cost="rss", iterations=20, beta=1.0, local_costs=plans.sum(axis=2))
    assert np.array_equal(custom.selected, np.argmin(plans.sum(axis=2), axis=1))


@pytest.mark.parametrize("kwargs, message", [
    (dict(plans=np.zeros((3, 2))), "plans must be a non-empty"),
    (dict(plans=np.full((2, 2, 2), np.nan)), "NaN"),
    (dict(cost="magic"), "unknown cost"),
    (dict(scaling="log"), "unknown scaling"),
    (dict(alpha=0.8, beta=0.5), "alpha"),
    (dict(iterations=0), "iterations"),
    (dict(target=np.zeros(9)), "target has 9 values"),
    (dict(cost="rss", target=None), "needs a goal"),
    (dict(local_cost="DISC"), "needs plan scores"),
])
def test_bad_arguments_are_named(kwargs, message):
    args = dict(plans=np.ones((3, 2, 4)), target=np.ones(4))
    args.update(kwargs)
    plans, target = args.pop("plans"), args.pop("target")
    with pytest.raises(ValueError, match=message):
        solve(plans, target, **args)


# ----------------------------------------------------------------------------- Java pieces

def test_java_random_matches_known_values():
    assert JavaRandom(0).next_long() == -4962768465676381896
    assert JavaRandom(42).next_double() == 0.7275636800328681
    r = JavaRandom(42)
    assert [r.next_int(10) for _ in range(5)] == [0, 3, 8, 4, 0]
    assert java_shuffle(list(range(6)), JavaRandom(1)) == [4, 2, 0, 1, 5, 3]


@pytest.mark.parametrize("value, text", [(1.0, "1.0"), (0.5, "0.5"), (1e-5, "1.0E-5"), (12345678.0, "1.2345678E7"),
                                         (-0.25, "-0.25"), (0.0, "0.0"), (3.3, "3.3"), (1e7, "1.0E7"), (0.001, "0.001")])
def test_java_double_formatting(value, text):
    assert java_double(value) == text


def test_plan_and_goal_files_round_trip(tmp_path):
    vectors = np.array([[1.5, 2.0, -3.25], [0.0, 1e-5, 4.0]])
    write_plans(tmp_path / "agent_0.plans", vectors, [0.25, 0.75])
    v, s = read_plans(tmp_path / "agent_0.plans")
    assert np.array_equal(v, vectors) and s.tolist() == [0.25, 0.75]
    write_goal(tmp_path / "goal.target", [1.0, 2.0, 3.0])
    (tmp_path / "agent_1.plans").write_text("0.1:1,2\n0.2:1,x\n")
    with pytest.raises(EposFileError, match=r"agent_1\.plans:2: value 'x' is not a number"):
        read_plans(tmp_path / "agent_1.plans")
    (tmp_path / "agent_2.plans").write_text("0.1:1,2\n0.2:1,2,3\n")
    with pytest.raises(EposFileError, match=r"agent_2\.plans:2: 3 values, expected 2"):
        read_plans(tmp_path / "agent_2.plans")
    (tmp_path / "agent_3.plans").write_text("1,2,3\n")
    with pytest.raises(EposFileError, match=r"agent_3\.plans:1: expected 'score:v1,v2,...'"):
        read_plans(tmp_path / "agent_3.plans")


def test_mset_epos_on_a_layout_of_our_own(tmp_path, capsys):
    rng = np.random.default_rng(0)
    data = tmp_path / "datasets" / "mine"
    data.mkdir(parents=True)
    for i in range(5):
        write_plans(data / f"agent_{i}.plans", rng.random((4, 3)), rng.random(4))
    write_goal(data / "goal.target", [1.0, 2.0, 3.0])
    conf = tmp_path / "epos.properties"
    conf.write_text("dataset=mine\nnumAgents=5\nnumPlans=4\nplanDim=3\nnumIterations=6\n"
                    "globalCostFunction=RSS\nscaling=\"UNIT-LENGTH\"\nlocalCostFunction=INDEX\n")
    assert main(["epos", str(conf)]) == 0
    out = tmp_path / "output"
    assert (out / "selected-plans.csv").read_text().splitlines()[0] == "Run,Iteration," + ",".join(
        f"agent-{i}" for i in range(5))
    assert (out / "global-response.csv").read_text().splitlines()[1] == "-1,-1,1.0,2.0,3.0"
    result, _ = run_config(conf, tmp_path / "again")
    assert result.selections.shape == (1, 6, 5)
    conf.write_text("dataset=missing\n")
    assert main(["epos", str(conf)]) == 2
    assert "dataset folder not found" in capsys.readouterr().err
