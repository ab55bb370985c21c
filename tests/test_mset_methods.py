"""M-SET's generator behind every planned method, M-SET's methods as it ran them, and the
planned view (M-SET's scores of the plans) reported beside the flown one."""

from __future__ import annotations

import numpy as np
import pytest

import mset_env
from mset_env import bench
from mset_env.baselines.mset_flights import PAPER_ERA, mset_potential_fields, mset_schedule, mset_stops, planned_stats
from mset_env.baselines.mset_plans import generate_mset_plans, mset_selection
from mset_env.policies.policy import make_policy
from mset_env.policies.rollout import run_episode

_PLANNED_KEYS = {"planned_mismatch_pct", "planned_risk", "planned_collisions", "planned_cross", "planned_parallel",
                 "planned_destination_occupied", "planned_hover_s", "planned_distance_m"}


def _fly(method, seed=1, n=4, mission="testbed", **kwargs):
    env = mset_env.parallel_env(mission, n_drones=n, mission_seed=seed)
    policy = make_policy(method, **kwargs)
    report = run_episode(env, policy, seed=seed)
    env.close()
    return policy, report


def test_plans_mset_gives_any_planned_method_msets_plans_and_selection():
    policy, report = _fly("epos", plans="mset")
    assert policy.generator == "mset" and policy.n_plans == 8 and policy.iterations == 32
    mission = policy.mission
    ps = generate_mset_plans(mission, 4, seed=1)
    assert np.array_equal(policy.plan_set.plans, ps.plans)
    assert policy.chosen.tolist() == mset_selection(ps, mission.required_s).tolist()
    for i, plan in enumerate(policy.plan_waypoints):
        route = ps.routes[i][int(policy.chosen[i])]
        assert [wp.cell for wp in plan[:-1]] == [c for c, h in zip(route.cells, route.hover_s) if h > 0]
    assert report.completed
    greedy, _ = _fly("greedy-pf", plans="mset")
    assert greedy.chosen.tolist() == [7, 7, 7, 7]  # the cheapest: the last in M-SET's cost order
    default, _ = _fly("epos")
    assert default.generator == "weighted" and default.n_plans == 16 and default.iterations == 40


def test_a_plan_file_named_like_a_generator_is_still_a_file(tmp_path, monkeypatch):
    policy, _ = _fly("epos")
    from mset_env.baselines.planned import write_mset_plan_file

    monkeypatch.chdir(tmp_path)
    write_mset_plan_file(tmp_path / "mset", policy.plan_waypoints)
    again, _ = _fly("epos", plans="./mset")
    assert again.generator == "weighted" and again.given == "./mset"


def test_msets_methods_fly_its_stops_after_its_own_avoidance():
    plain, report = _fly("mset-epos")
    mission = plain.mission
    ps = generate_mset_plans(mission, 4, seed=1)
    assert np.allclose(plain.start["start_positions"], mission.bases)  # one drone per base
    stops = mset_stops(mission, ps, mset_selection(ps, mission.required_s))
    assert plain.planned_stops() == stops
    ca, _ = _fly("mset-epos-ca")
    assert ca.planned_stops() == mset_schedule(stops, PAPER_ERA)[0]
    pf, _ = _fly("mset-epos-pf")
    assert pf.planned_stops() == mset_potential_fields(stops, PAPER_ERA, seed=1)[0]
    assert pf.planned_view()["planned_distance_m"] > plain.planned_view()["planned_distance_m"]
    assert ca.planned_view()["planned_mismatch_pct"] > plain.planned_view()["planned_mismatch_pct"]  # waits over cells
    assert planned_stats(stops)["collisions"] == plain.planned_view()["planned_collisions"]
    assert report.completed
    with pytest.raises(ValueError, match="MsetConstants"):
        make_policy("mset-epos", constants={"min_distance_m": 0.25})


@pytest.mark.slow
def test_every_planned_method_reports_the_planned_view_and_others_none():
    for method in ("epos", "epos-ca", "epos-pf", "greedy-pf", "mset-epos"):
        policy, _ = _fly(method)
        view = policy.planned_view()
        assert set(view) == _PLANNED_KEYS and all(np.isfinite(v) for v in view.values())
    random_policy, _ = _fly("random")
    assert random_policy.planned_view() == {}
    epos, _ = _fly("epos")
    pf, _ = _fly("epos-pf")
    assert epos.planned_view() == pf.planned_view()  # online avoidance: the plan is EPOS's


@pytest.mark.slow
def test_the_benchmark_rows_carry_both_views_and_a_planned_figure(tmp_path):
    config = bench.SweepConfig(methods=("epos", "mset-epos-ca", "random"), drones=(2,), maps=(0, 1))
    rows = bench.sweep(config, tmp_path, workers=1, progress=False, report=True)
    for row in rows:
        assert (_PLANNED_KEYS <= set(row)) == (row["method"] != "random")
        assert "mismatch_pct" in row and "risk_ratio" in row
    assert bench.figure_path(tmp_path, "testbed", "planned").stat().st_size > 0
    assert bench.figure_path(tmp_path, "testbed").stat().st_size > 0
    text = (tmp_path / "summary.md").read_text()
    assert "Planned view" in text and "| testbed | mset-epos-ca | 2 | 2 |" in text
    with pytest.raises(ValueError, match="view"):
        bench.plot_figure(rows, tmp_path / "x.png", view="imagined")
