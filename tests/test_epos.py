"""I-EPOS: exact to the Java reference, and the properties collective learning must have."""

from __future__ import annotations

import csv
import itertools
import json
import re
import time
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
    java = REFERENCE / case / "java-output"
    # Every CSV the Java tool writes, and these two byte for byte.
    assert {f.name for f in tmp_path.iterdir()} == {f.name for f in java.glob("*.csv")}
    for name in ("agents-position.csv", "indexes-histogram.csv", "selected-plans.csv", "termination.csv"):
        assert (tmp_path / name).read_text() == (java / name).read_text(), name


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
@given(st.integers(0, 10**6), st.sampled_from(["var", "rss", "rmse", "xcorr", "sqr", "mis"]),
       st.sampled_from(["unit-length", "std", "min-max"]), st.integers(1, 4), st.booleans())
@pytest.mark.slow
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


MSET_EXAMPLE = SHARED / "reference" / "mset" / "epos_output_example"


def test_mis_is_msets_sensing_mismatch_and_selects_as_sqr():
    goal, response = [5.0, 9.0, 4.0, 5.0, 4.0, 8.0], np.array([[2.0, 8.0, 0.0, 2.0, 0.0, 2.0]])
    for exact in (True, False):  # M-SET's logged cost of this response: log10(87)
        mis = GlobalCost("MIS", goal, exact=exact)
        assert mis(response)[0] == 1.9395192526186185
        assert mis(np.array([goal]))[0] == -np.inf  # on the goal
        cands = np.random.default_rng(0).integers(0, 6, (3, 5, 6)).astype(float)
        np.testing.assert_allclose(mis.of_sums(response.repeat(3, 0), cands),
                                   mis(response[:, None] + cands), rtol=1e-12)
    for seed in range(4):
        plans, target = _instance(seed, n=6)
        for java in (True, False):
            a = solve(plans, target, cost="mis", iterations=10, seed=seed, java_compat=java)
            b = solve(plans, target, cost="sqr", iterations=10, seed=seed, java_compat=java)
            assert np.array_equal(a.selections, b.selections)
            np.testing.assert_allclose(a.global_cost, np.log10(b.global_cost), rtol=1e-12)


@pytest.mark.skipif(not MSET_EXAMPLE.is_dir(), reason="../shared/reference/mset is absent")
def test_mis_gives_msets_logged_global_costs():
    rows = list(csv.DictReader((MSET_EXAMPLE / "global-response.csv").open()))
    goal = [float(v) for k, v in rows[0].items() if k.startswith("dim-")]  # the Run -1 row is the goal
    config = (MSET_EXAMPLE / "used_conf.txt").read_text()
    assert "Sensing Mission Mismatch" in config and "goal signal = " + ",".join(map(str, goal)) in config
    costs = {int(r["Iteration"]): float(r["Run-0"]) for r in csv.DictReader((MSET_EXAMPLE / "global-cost.csv").open())}
    responses = {int(r["Iteration"]): [float(v) for k, v in r.items() if k.startswith("dim-")]
                 for r in rows[1:] if r["Run"] == "0"}
    assert len(costs) == len(responses) == 32
    mis = GlobalCost("MIS", goal, exact=True)
    for it, response in responses.items():
        assert mis(np.array([response]))[0] == costs[it]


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
    (dict(shuffle=-1), "shuffle must be an integer >= 0"),
    (dict(mapping=[0, 0, 1]), r"mapping must be a permutation of 0\.\.2"),
    (dict(mapping=[0, 1]), r"mapping must be a permutation of 0\.\.2"),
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
    with pytest.raises(EposFileError, match=r"agent_1\.plans:2: value 2 'x' is not a number"):
        read_plans(tmp_path / "agent_1.plans")
    (tmp_path / "agent_2.plans").write_text("0.1:1,2\n0.2:1,2,3\n")
    with pytest.raises(EposFileError, match=r"agent_2\.plans:2: 3 values, expected 2"):
        read_plans(tmp_path / "agent_2.plans")
    (tmp_path / "agent_3.plans").write_text("1,2,3\n")
    with pytest.raises(EposFileError, match=r"agent_3\.plans:1: expected 'score:v1,v2,...'"):
        read_plans(tmp_path / "agent_3.plans")



# ----------------------------------------------------------------------------- Java layout and mapping

class _Random:
    """``java.util.Random`` written out again from its specification, so that the expected
    agent-to-vertex mappings below do not come from the package's own generator."""

    def __init__(self, seed: int) -> None:
        self.seed = (seed ^ 0x5DEECE66D) % 2**48

    def next(self, bits: int) -> int:
        self.seed = (self.seed * 0x5DEECE66D + 0xB) % 2**48
        value = self.seed >> (48 - bits)
        return value - 2**32 if bits == 32 and value >= 2**31 else value

    def next_int(self, bound: int) -> int:
        if bound & (bound - 1) == 0:
            return (bound * self.next(31)) >> 31
        while True:
            bits = self.next(31)
            value = bits % bound
            if bits - value + bound - 1 < 2**31:
                return value


def _collections_shuffle(items, rnd: _Random) -> list:
    items = list(items)
    for size in range(len(items), 1, -1):
        j = rnd.next_int(size)
        items[size - 1], items[j] = items[j], items[size - 1]
    return items


def test_the_test_random_is_java_random():
    assert _Random(0).next(32) == -1155484576  # new Random(0).nextInt()
    rnd = _Random(42)
    assert [rnd.next_int(10) for _ in range(5)] == [0, 3, 8, 4, 0]
    assert _collections_shuffle(range(6), _Random(1)) == [4, 2, 0, 1, 5, 3]


def _java_mappings(initial, shuffle: int, simulations: int) -> list[list[int]]:
    """The reference README's mapping: ``shuffle`` passes with one Random(0), then simulation s
    shuffles the previous mapping once with Random(s)."""
    rnd = _Random(0)
    mapping = list(initial)
    for _ in range(shuffle):
        mapping = _collections_shuffle(mapping, rnd)
    out = [mapping]
    for s in range(1, simulations):
        out.append(_collections_shuffle(out[-1], _Random(s)))
    return out


def _java_layout(root: Path, props: str, agents: int = 5, vectors=None, scores=None):
    """A folder laid out as the Java tool's: ``conf/epos.properties`` and ``datasets/mine/``.
    Plans are small integers (many exact ties) unless given."""
    rng = np.random.default_rng(len(props) + agents)
    vectors = rng.integers(0, 3, (agents, 4, 3)).astype(float) if vectors is None else vectors
    scores = rng.integers(0, 1000, (agents, 4)) / 1000 if scores is None else scores
    data = root / "datasets" / "mine"
    data.mkdir(parents=True, exist_ok=True)
    for i in range(len(vectors)):
        write_plans(data / f"agent_{i}.plans", vectors[i], scores[i])
    (root / "conf").mkdir(exist_ok=True)
    conf = root / "conf" / "epos.properties"
    conf.write_text("dataset=mine\n" + props)
    return conf, vectors, scores


JAVA_FILES = {"global-cost.csv", "local-cost.csv", "unfairness.csv", "global-complex-cost.csv",
              "selected-plans.csv", "global-response.csv", "termination.csv", "agents-position.csv",
              "indexes-histogram.csv"}


def test_mset_epos_runs_in_a_java_layout_and_writes_output_dataset_seconds(tmp_path, monkeypatch, capsys):
    conf, _, _ = _java_layout(tmp_path, "numAgents=5\nnumPlans=4\nplanDim=3\nnumIterations=6\n"
                                        "globalCostFunction=RSS\nscaling=\"UNIT-LENGTH\"\n")
    write_goal(tmp_path / "datasets" / "mine" / "goal.target", [1.0, 2.0, 3.0])
    monkeypatch.chdir(tmp_path)
    before = int(time.time())
    assert main(["epos"]) == 0  # conf/epos.properties, as the Java tool reads by default
    assert main(["epos", "conf/epos.properties"]) == 0
    after = int(time.time())
    runs = sorted((tmp_path / "output").iterdir())
    assert runs and all(re.fullmatch(r"mine_\d+", run.name) for run in runs)
    assert all(before <= int(run.name.split("_")[1]) <= after for run in runs)
    assert f"outputs in {runs[-1]}" in capsys.readouterr().out
    assert {f.name for f in runs[0].iterdir()} == JAVA_FILES
    assert (runs[0] / "selected-plans.csv").read_text().splitlines()[0] == "Run,Iteration," + ",".join(
        f"agent-{i}" for i in range(5))
    assert (runs[0] / "global-response.csv").read_text().splitlines()[1] == "-1,-1,1.0,2.0,3.0"
    assert main(["epos", "--out", "mine-out"]) == 0
    assert {f.name for f in (tmp_path / "mine-out").iterdir()} == JAVA_FILES
    assert len(list((tmp_path / "output").iterdir())) == len(runs)
    conf.write_text("dataset=missing\n")
    assert main(["epos"]) == 2
    err = capsys.readouterr().err
    assert "epos.properties:1: dataset folder not found" in err and str(tmp_path / "datasets" / "missing") in err


def test_the_working_directory_wins_over_the_folder_beside_the_configuration(tmp_path, monkeypatch):
    _java_layout(tmp_path / "run", "", agents=4)
    conf, _, _ = _java_layout(tmp_path / "checkout", "", agents=6)
    monkeypatch.chdir(tmp_path / "run")
    cfg = read_config(conf)
    assert cfg.dataset_dir.resolve() == (tmp_path / "run" / "datasets" / "mine").resolve() and cfg.num_agents == 4
    monkeypatch.chdir(tmp_path)  # no datasets/ here: the checkout's, beside its conf/ folder
    cfg = read_config(conf)
    assert cfg.dataset_dir.resolve() == (tmp_path / "checkout" / "datasets" / "mine").resolve()
    assert cfg.num_agents == 6
    flat = tmp_path / "checkout" / "conf" / "flat.properties"  # datasets/ beside the file itself
    flat.write_text("dataset=mine\n")
    (tmp_path / "checkout" / "datasets").rename(tmp_path / "checkout" / "conf" / "datasets")
    assert read_config(flat).num_agents == 6


def _relabelled_run(root: Path, props: str, vectors, scores, mapping, monkeypatch):
    """The same problem with agent file p holding the plans of agent mapping[p], unshuffled."""
    _java_layout(root, props, vectors=vectors[mapping], scores=scores[mapping])
    monkeypatch.chdir(root)
    return run_config("conf/epos.properties", "out")


def _run_rows(path: Path, run: int) -> list[str]:
    return [row for row in path.read_text().splitlines()[1:] if row.startswith(f"{run},")]


def _assert_vertex_p_carries_agent(result, out, relabelled, mapping):
    """Simulation 0 equals the relabelled run: selections by agent through the mapping, and
    ``selected-plans.csv`` run 0 by vertex (the Java quirk), hence the same text."""
    plain, plain_out = relabelled
    assert np.array_equal(result.selections[0][:, mapping], plain.selections[0])
    np.testing.assert_array_equal(result.global_cost[0], plain.global_cost[0])
    assert _run_rows(out / "selected-plans.csv", 0) == _run_rows(plain_out / "selected-plans.csv", 0)


def test_shuffle_maps_agents_to_vertices_as_the_java_tool(tmp_path, monkeypatch):
    n, common = 7, "numPlans=4\nplanDim=3\nnumIterations=8\nglobalCostFunction=VAR\n"
    _, vectors, scores = _java_layout(tmp_path, f"numAgents={n}\nnumSimulations=3\nshuffle=3\n" + common,
                                      agents=n)
    monkeypatch.chdir(tmp_path)
    result, out = run_config("conf/epos.properties")
    expected = _java_mappings(range(n), 3, 3)
    assert expected[0] != list(range(n))
    assert result.mappings.tolist() == expected
    rows = (out / "agents-position.csv").read_text().splitlines()
    assert rows[1:] == ["1," + "".join(f"{v}," for v in range(n))] + [
        f"{s + 1}," + "".join(f"{v}," for v in m) for s, m in enumerate(expected) if s > 0]
    # Runs >= 1 of selected-plans.csv are by agent.
    assert _run_rows(out / "selected-plans.csv", 2)[-1] == ",".join(map(str, [2, 7, *result.selections[2, -1]]))
    _assert_vertex_p_carries_agent(result, out, _relabelled_run(tmp_path / "plain", common, vectors, scores,
                                                                expected[0], monkeypatch), expected[0])


@pytest.mark.parametrize("shuffle", [None, 0, 2])
def test_shuffle_file_sets_the_initial_mapping(tmp_path, monkeypatch, shuffle):
    n, common = 6, "numPlans=4\nnumIterations=8\nglobalCostFunction=VAR\n"
    props = f"numAgents={n}\nnumSimulations=2\nshuffleFile=perms/perm.csv\n" + common
    props += "" if shuffle is None else f"shuffle={shuffle}\n"
    _, vectors, scores = _java_layout(tmp_path, props, agents=n)
    (tmp_path / "perms").mkdir()
    (tmp_path / "perms" / "perm.csv").write_text("3\n0,\n 5 \n+1\n4\n2\n\n")  # spellings Java parses
    monkeypatch.chdir(tmp_path)
    result, out = run_config("conf/epos.properties")
    expected = _java_mappings([3, 0, 5, 1, 4, 2], shuffle or 0, 2)
    assert result.mappings.tolist() == expected
    _assert_vertex_p_carries_agent(result, out, _relabelled_run(tmp_path / "plain", common, vectors, scores,
                                                                expected[0], monkeypatch), expected[0])


@pytest.mark.parametrize("props, keys", [
    ("shuffleFile=perm.csv\n", 5),  # read from the file, not shuffled: the file's 5 vertices
    ("shuffleFile=perm.csv\nshuffle=0\n", 100),  # shuffling spans numAgents (Java default 100)
    ("", 100),
    ("numAgents=5\nshuffle=0\nshuffle_file=\"missing.csv\"\n", 5),  # the shipped spelling is ignored
])
def test_agents_position_lists_the_java_mappings_keys_for_run_0(tmp_path, monkeypatch, props, keys):
    _java_layout(tmp_path, "numIterations=3\nnumSimulations=2\n" + props)
    (tmp_path / "perm.csv").write_text("4\n3\n2\n1\n0\n")
    monkeypatch.chdir(tmp_path)
    result, out = run_config("conf/epos.properties")
    assert result.mappings[0].tolist() == ([4, 3, 2, 1, 0] if "perm.csv" in props else list(range(5)))
    assert (out / "agents-position.csv").read_text().splitlines()[1] == "1," + "".join(f"{v}," for v in range(keys))


def test_shuffle_with_fewer_agents_than_files_uses_the_first_agents(tmp_path, monkeypatch):
    _java_layout(tmp_path, "numAgents=4\nnumIterations=3\nshuffle=2\n", agents=6)
    monkeypatch.chdir(tmp_path)
    result, _ = run_config("conf/epos.properties")
    assert result.mappings.tolist() == _java_mappings(range(4), 2, 1)


def test_default_mode_shuffles_with_the_seeded_numpy_rng(tmp_path, monkeypatch):
    n = 7
    _java_layout(tmp_path, f"numAgents={n}\nnumIterations=5\nnumSimulations=2\nshuffle=3\n", agents=n)
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(5)
    mapping = np.arange(n)
    for _ in range(3):
        mapping = rng.permutation(mapping)
    expected = [mapping.tolist(), rng.permutation(mapping).tolist()]
    result, out = run_config("conf/epos.properties", "a", java_compat=False, seed=5)
    assert result.mappings.tolist() == expected
    assert run_config("conf/epos.properties", "b", java_compat=False, seed=6)[0].mappings.tolist() != expected
    # No Java logging quirks: run 0 is by agent and shows its mapping.
    assert _run_rows(out / "selected-plans.csv", 0)[-1] == ",".join(map(str, [0, 4, *result.selections[0, -1]]))
    assert (out / "agents-position.csv").read_text().splitlines()[1] == "1," + "".join(f"{v}," for v in expected[0])
    assert main(["epos", "--numpy-rng", "--seed", "5", "--out", "c"]) == 0
    assert (tmp_path / "c" / "selected-plans.csv").read_text() == (out / "selected-plans.csv").read_text()
    assert main(["epos", "--seed", "5", "--out", "d"]) == 2


MINE = r"conf[/\\]epos\.properties"


@pytest.mark.parametrize("props, perm, pattern", [
    ("numAgents=5\nshuffle=-1\n", None, MINE + r":3: shuffle = '-1' must be an integer >= 0"),
    ("numAgents=5\nshuffle=1.5\n", None, MINE + r":3: shuffle = '1\.5' must be an integer >= 0"),
    ("numAgents=5\nshuffle=\n", None, MINE + r":3: shuffle = '' must be an integer >= 0"),
    ("shuffle=3\n", None, MINE + r":2: shuffle = 3 needs numAgents <= the 5 agent_<i>\.plans files in .*mine, "
                                 r"but numAgents is not set \(the Java default is 100\)"),
    ("numAgents=9\nshuffle=3\n", None, MINE + r":3: shuffle = 3 needs numAgents <= the 5 agent_<i>\.plans "
                                              r"files in .*, but numAgents = 9 \(.*" + MINE + r":2\)"),
    ("shuffleFile=nope.csv\n", None, MINE + r":2: shuffleFile 'nope\.csv' not found \(looked in .*nope\.csv"),
    ("shuffleFile=\"\"\n", None, MINE + r":2: shuffleFile is empty"),
    ("shuffleFile=perm.csv\n", "0\n1\n2\n3\n", r"perm\.csv:4: the file ends after 4 agent indices, expected 5, "
                                                r"one per agent \(shuffleFile at .*" + MINE + r":2\)"),
    ("shuffleFile=perm.csv\n", "0\n1\n2\n3\n4\n0\n", r"perm\.csv:6: more than the 5 agent indices, one per agent "
                                                      r"\(shuffleFile at .*" + MINE + r":2\)"),
    ("shuffleFile=perm.csv\n", "0\n1\n1\n3\n4\n", r"perm\.csv:3: agent index 1 is given twice \(also on line 2\) "
                                                   r"\(shuffleFile at .*" + MINE + r":2\)"),
    ("shuffleFile=perm.csv\n", "0\n1.0\n2\n3\n4\n", r"perm\.csv:2: '1\.0' is not an agent index, an integer per line"),
    ("shuffleFile=perm.csv\n", "0\n1\n2 3\n4\n", r"perm\.csv:3: '2 3' is not an agent index"),
    ("shuffleFile=perm.csv\n", "0\n\n2\n3\n4\n", r"perm\.csv:2: '' is not an agent index"),
    ("shuffleFile=perm.csv\n", "0\n1\n2\n3\n5\n", r"perm\.csv:5: agent index 5 is out of range 0\.\.4 for 5 agents "
                                                   r"\(shuffleFile at .*" + MINE + r":2\)"),
    ("shuffleFile=perm.csv\n", "-1\n1\n2\n3\n4\n", r"perm\.csv:1: agent index -1 is out of range 0\.\.4"),
    ("shuffleFile=perm.csv\n", "\n\n", r"perm\.csv: no agent index in the file \(shuffleFile at .*" + MINE + r":2\)"),
])
def test_bad_shuffle_settings_name_file_line_and_key(tmp_path, monkeypatch, capsys, props, perm, pattern):
    _java_layout(tmp_path, props)
    if perm is not None:
        (tmp_path / "perm.csv").write_text(perm)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(EposFileError, match=pattern):
        read_config("conf/epos.properties")
    assert main(["epos"]) == 2
    err = capsys.readouterr().err
    assert re.search(pattern, err) and "Traceback" not in err
    assert not (tmp_path / "output").exists()
