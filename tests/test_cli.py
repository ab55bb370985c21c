"""The ``mset`` command line."""

from __future__ import annotations

import subprocess
import sys

import pytest

from mset_env.cli import main


@pytest.mark.slow
def test_demo_runs_the_quick_benchmark_and_writes_table_figure_animation(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--workers", "2"]) == 0
    out = capsys.readouterr().out
    for method in ("epos", "epos-ca", "epos-pf", "greedy-pf"):
        assert method in out
    assert "risk ratio" in out and "mismatch RSS" in out
    for name in ("results.csv", "provenance.json", "summary.md", "figure-testbed.png", "epos-pf.gif"):
        assert (tmp_path / name).stat().st_size > 0, name
    rows = (tmp_path / "results.csv").read_text().splitlines()
    assert len(rows) == 1 + 4 * 2 * 5


def test_ids(capsys):
    assert main(["ids"]) == 0
    assert "mset/Testbed-v2" in capsys.readouterr().out
    assert main(["ids", "--gymnasium"]) == 0
    assert "mset/TestbedCentral-v2" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["run", "--drones", "0"], "must be >= 1"),
    (["run", "--drones", "four"], "is not an integer"),
    (["bench", "--preset", "huge"], "invalid choice"),
    (["fly-to-the-moon"], "invalid choice"),
])
def test_bad_arguments_are_named(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_console_script_entry_point():
    out = subprocess.run([sys.executable, "-m", "mset_env.cli", "ids"], capture_output=True, text=True, check=True)
    assert "mset/Grid3x3-v2" in out.stdout


def test_empty_output_folders_and_deeply_nested_env_values_are_usage_errors(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["demo", "--out", ""])
    assert exit_.value.code == 2 and "the output folder must not be empty" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(["run", "--env", "a=" + "[" * 5000])
    assert exit_.value.code == 2 and "the value of a is nested too deeply" in capsys.readouterr().err


def test_env_values_naming_a_key_twice_or_a_setting_of_an_option_are_refused(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["run", "--env", 'reward_weights={"energy": 1, "energy": 2}'])
    assert exit_.value.code == 2 and "the value of reward_weights names a key twice" in capsys.readouterr().err
    assert main(["run", "--env", "n_drones=3"]) == 2
    assert capsys.readouterr().err == "mset run: --env n_drones=... is set by --drones; use that option\n"
