"""A benchmark run's key holds everything that decides its result: a sweep flown again after its
episode length, an env setting or default, its mission file or its policy's files changed reports
fresh results; rows of an older key format are kept but not reported; no number that is not finite
reaches the results."""

from __future__ import annotations

import csv
import dataclasses
import json
import re

import pytest

from mset_env import bench
from mset_env.sim import core
from mset_env.policies.policy import POLICIES, RandomPolicy
from mset_env.cli import main
from mset_env.sim.report import MissionReport


def _table(out):
    with (out / "results.csv").open(newline="") as handle:
        return list(csv.DictReader(handle))


def _lines(out):
    return [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]


def test_a_sweep_flown_again_with_another_episode_length_reports_the_new_runs(tmp_path):
    out = tmp_path / "out"
    cfg = bench.SweepConfig(methods=("epos",), drones=(1,), maps=(0, 1))  # max_cycles: the mission's time limit
    short = dataclasses.replace(cfg, max_cycles=5)
    bench.sweep(short, out, workers=1, progress=False)
    assert [float(r["duration_s"]) for r in _table(out)] == [0.5, 0.5]
    bench.sweep(cfg, out, workers=1, progress=False)  # full missions, not the truncated ones
    table = _table(out)
    assert len(table) == 2 and all(float(r["duration_s"]) > 0.5 and int(r["max_cycles"]) > 5 for r in table)
    flown = json.loads((out / "provenance.json").read_text())["flown_with"]["epos"]
    cycles = flown["missions"]["testbed"]["max_cycles"]  # each map's time limit in steps
    assert sorted(cycles if isinstance(cycles, list) else [cycles]) == sorted({int(r["max_cycles"]) for r in table})
    assert flown["policy"]["class"] == "mset_env.baselines.planned.EposPolicy"
    assert len(_lines(out)) == 4  # the truncated runs stay in runs.jsonl under their own keys
    bench.sweep(short, out, workers=1, progress=False)
    assert len(_lines(out)) == 4 and [float(r["duration_s"]) for r in _table(out)] == [0.5, 0.5]  # not flown again


@pytest.mark.slow
def test_the_command_line_reports_fresh_runs_after_max_cycles_or_an_env_setting_changed(tmp_path, capsys):
    out = tmp_path / "out"
    args = ["bench", "--methods", "epos", "--drones", "1", "--maps", "0-1", "--out", str(out), "--workers", "1"]
    assert main([*args, "--max-cycles", "5"]) == 0
    assert main(args) == 0
    assert all(float(r["duration_s"]) > 0.5 for r in _table(out))
    keys = {r["key"] for r in _table(out)}
    assert main([*args, "--env", "risk_radius_m=0.3"]) == 0
    assert len(_lines(out)) == 6 and keys.isdisjoint(r["key"] for r in _table(out))
    flown = json.loads((out / "provenance.json").read_text())["flown_with"]["epos"]["missions"]["testbed"]
    assert flown["world"]["risk_radius_m"] == 0.3 and flown["max_cycles"]
    assert "Traceback" not in capsys.readouterr().err


def _mission_file(path, first_requirement):
    path.write_text("type,id,x,y,z,value\n"
                    f"SENSE,0,0.0,0.0,0.5,{first_requirement}\n"
                    "SENSE,1,0.5,0.0,0.5,5\n"
                    "BASE,0,-0.25,-0.5,0,0\n")


def test_a_rewritten_mission_file_is_flown_again(tmp_path):
    out, mission = tmp_path / "out", tmp_path / "mission.csv"
    _mission_file(mission, 3)
    cfg = bench.SweepConfig(methods=("epos",), drones=(1,), maps=(0,), missions=(str(mission),), max_cycles=20)
    assert [r["requirement_0"] for r in bench.sweep(cfg, out, workers=1, progress=False)] == [3.0]
    _mission_file(mission, 7)  # the same name, other requirements
    assert [r["requirement_0"] for r in bench.sweep(cfg, out, workers=1, progress=False)] == [7.0]
    assert [r["requirement_0"] for r in _table(out)] == ["7.0"] and len(_lines(out)) == 2
    # A mission that changes while its sweep runs is not flown under the key of the one planned.
    run = bench.plan_runs(cfg)[0]
    _mission_file(mission, 9)
    with pytest.raises(RuntimeError, match="have changed since the sweep was planned"):
        bench.run_one(run)


def test_every_env_setting_is_in_the_key_defaults_included(tmp_path, monkeypatch):
    out = tmp_path / "out"
    cfg = bench.SweepConfig(methods=("epos",), drones=(1,), maps=(0, 1), max_cycles=20)
    first = {r["map"]: r for r in bench.sweep(cfg, out, workers=1, progress=False)}
    bench.sweep(dataclasses.replace(cfg, env={"action_repeat": 1}), out, workers=1, progress=False)
    assert len(_lines(out)) == 2  # the default, given: the same runs
    other = bench.sweep(dataclasses.replace(cfg, env={"risk_radius_m": 0.3}), out, workers=1, progress=False)
    assert len(_lines(out)) == 4 and {r["key"] for r in other}.isdisjoint(r["key"] for r in first.values())
    # A default that changes (here the reward weights) changes what the runs give: they are flown again.
    monkeypatch.setattr(core, "DEFAULT_REWARD_WEIGHTS", {**core.DEFAULT_REWARD_WEIGHTS, "energy": 1.0})
    again = {r["map"]: r for r in bench.sweep(cfg, out, workers=1, progress=False)}
    assert len(_lines(out)) == 6 and all(again[k]["team_return"] != first[k]["team_return"] for k in first)
    assert {r["key"] for r in _table(out)} == {r["key"] for r in again.values()}


class _SeededByFile(RandomPolicy):
    """A random policy whose seed is offset by the number in a settings file it is built with."""

    def __init__(self, path):
        self.settings_file = str(path)

    def reset(self, env, seed=None):
        with open(self.settings_file) as handle:
            super().reset(env, (seed or 0) + int(handle.read()))


def test_a_registered_policy_is_keyed_by_the_files_it_is_built_with(tmp_path, monkeypatch):
    out, settings = tmp_path / "out", tmp_path / "offset.txt"
    settings.write_text("0")
    monkeypatch.setitem(POLICIES, "seeded-by-file", lambda: _SeededByFile(settings))
    cfg = bench.SweepConfig(methods=("seeded-by-file",), drones=(1,), maps=(0,), max_cycles=20)
    (first,) = bench.sweep(cfg, out, workers=1, progress=False)
    settings.write_text("1")
    (second,) = bench.sweep(cfg, out, workers=1, progress=False)
    assert second["key"] != first["key"] and second["energy_j"] != first["energy_j"]
    assert [r["key"] for r in _table(out)] == [second["key"]] and len(_lines(out)) == 2


TINY = bench.SweepConfig(methods=("greedy-pf",), drones=(1, 2), maps=(0, 1), max_cycles=20)


def test_rows_of_an_older_key_format_are_kept_not_reported_and_flown_again(tmp_path, capsys):
    out = tmp_path / "out"
    rows = bench.sweep(TINY, out, workers=1, progress=False)
    assert all(re.fullmatch(r"greedy-pf\|testbed\|[12]\|[01]\|0\|v2:[0-9a-f]{24}", r["key"]) for r in rows)
    older = [{**row, "key": row["key"].rsplit("|", 1)[0]} for row in rows]  # keys without their digest
    store = out / "runs.jsonl"
    store.write_text("".join(json.dumps(row) + "\n" for row in older))
    again = bench.sweep(TINY, out, workers=1, progress=True)
    assert "4 run(s) keyed under an older key format" in capsys.readouterr().err
    planned = {run.key for run in bench.plan_runs(TINY)}
    assert {r["key"] for r in again} == {r["key"] for r in _table(out)} == planned
    assert {r["key"] for r in _lines(out)} == planned | {r["key"] for r in older}  # nothing computed deleted
    assert {r["key"] for r in bench.load_results(out)} == planned


def test_numbers_that_are_not_finite_never_reach_the_results(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    cfg = bench.SweepConfig(methods=("random",), drones=(1,), maps=(0, 1, 2), max_cycles=5)
    rows = bench.sweep(cfg, out, workers=1, progress=False)
    bad = [{**rows[0], "energy_j": float("nan")}, {**rows[1], "risk_ratio": float("inf")},
           {**rows[2], "duration_s": float("-inf")}]
    store = out / "runs.jsonl"
    lines = [json.dumps(row) for row in bad]  # NaN, Infinity, -Infinity
    huge = json.dumps({**rows[0], "energy_j": 1.7e308})
    lines += [huge, huge.replace('"energy_j": 1.7e+308', '"energy_j": 1.0, "energy_j": 2.0')]  # a key named twice
    store.write_text("".join(line + "\n" for line in lines))
    again = bench.sweep(cfg, out, workers=1, progress=True, report=True)
    err = capsys.readouterr().err
    for line, name, value in [(1, "energy_j", "nan"), (2, "risk_ratio", "inf"), (3, "duration_s", "-inf"),
                              (4, "energy_j", "1.7e+308")]:
        assert f"{store}:{line}: a row whose {name!r} is {value}, not a finite number of at most 1e+18, dropped" in err
    assert f"{store}:5: a cut, garbled or repeated line, dropped" in err
    assert {r["key"] for r in again} == {r["key"] for r in rows} and len(_lines(out)) == 3  # flown again
    text = (out / "results.csv").read_text().lower()
    assert "nan" not in text and "inf" not in text
    assert {r["min_separation_m"] for r in _table(out)} == {""}  # undefined for one drone: left empty
    # A flight whose report holds a number that is not finite is a failed run, not a result.
    to_dict = MissionReport.to_dict
    monkeypatch.setattr(MissionReport, "to_dict", lambda self: {**to_dict(self), "mismatch_rss": float("nan")})
    with pytest.raises(bench.RunError, match=r"run random\|testbed\|1\|3\|0 failed: .*'mismatch_rss' is nan, not "
                                             r"a finite number of at most 1e\+18"):
        bench.sweep(bench.SweepConfig(methods=("random",), drones=(1,), maps=(3,), max_cycles=5), out, workers=1,
                    progress=False)
    assert len(_lines(out)) == 3
