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


def test_version(capsys):
    import mset_env

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"mset-env {mset_env.__version__}"


@pytest.mark.parametrize("argv, hint", [
    (["run", "--policy", "epos-fp", "--max-cycles", "1"], "did you mean 'epos-pf'?"),
    (["run", "--mission", "testbd", "--max-cycles", "1"], "did you mean 'testbed'?"),
    (["bench", "--methods", "gredy-pf", "--maps", "0-1"], "did you mean 'greedy-pf'?"),
])
def test_a_mistyped_name_gets_a_suggestion(argv, hint, capsys, tmp_path):
    assert main(argv + (["--out", str(tmp_path / "b")] if argv[0] == "bench" else [])) == 2
    assert hint in capsys.readouterr().err


@pytest.mark.parametrize("command", [["run"], ["bench", "--maps", "0-1"], ["train", "sb3", "--timesteps", "10"]])
def test_a_mistyped_env_setting_is_one_line_with_a_suggestion(command, capsys, tmp_path):
    if command[0] == "train":
        pytest.importorskip("stable_baselines3")  # without the rl extra, training says so first
    out = ["--out", str(tmp_path / "o")] if command[0] != "run" else []
    assert main([*command, *out, "--env", "reward_mod=individual"]) == 2
    err = capsys.readouterr().err.strip()
    assert "'reward_mod' is no env setting (did you mean 'reward_mode'?)" in err
    assert len(err.splitlines()) == 1 and "TypeError" not in err


@pytest.mark.slow
def test_progress_off_a_terminal_is_plain_lines_with_rate_and_time_left(tmp_path):
    cmd = [sys.executable, "-m", "mset_env.cli", "bench", "--preset", "mset-results", "--maps", "0-4",
           "--drones", "2", "--out", str(tmp_path / "r"), "--workers", "1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    lines = [line for line in out.stderr.splitlines() if " runs (" in line]
    assert "\r" not in out.stderr and lines[0].startswith("mset-results: 0/10 runs (0%)")
    assert lines[-1].startswith("mset-results: 10/10 runs (100%)")
    assert any("runs/s" in line and " left" in line and " elapsed" in line for line in lines)
    assert len(lines) <= 11  # one line per tenth at most


def test_every_option_of_every_subcommand_has_help():
    import argparse

    from mset_env.cli import _build_parser

    missing = []

    def walk(parser, path):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, [*path, name])
            elif action.option_strings and not action.help:
                missing.append(f"{' '.join(path)} {action.option_strings[0]}")

    walk(_build_parser(), ["mset"])
    assert missing == []


def test_a_bare_map_count_warns_with_both_spellings_and_the_run_count(capsys, tmp_path):
    run = ["bench", "--methods", "random", "--drones", "1", "--max-cycles", "3", "--workers", "1"]
    assert main([*run, "--maps", "2", "--out", str(tmp_path / "b")]) == 0
    err = capsys.readouterr().err
    assert "--maps 2 is read as a count, maps 0-1 (2 runs)" in err
    assert "write --maps 0-1 for these maps, or --maps 2-2 for map 2 alone" in err
    assert main([*run, "--maps", "0-1", "--out", str(tmp_path / "c")]) == 0
    assert "deprecated" not in capsys.readouterr().err
    assert main([*run, "--maps", "2", "--missions", "nowhere", "--out", str(tmp_path / "d")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1  # an error stays one line


def test_a_reader_that_goes_away_ends_the_command_quietly():
    proc = subprocess.Popen([sys.executable, "-m", "mset_env.cli", "ids"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()  # as `mset ids | head -0` does
    assert proc.wait(timeout=60) == 1 and proc.stderr.read() == b""
