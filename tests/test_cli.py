"""The ``mset`` command line."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mset_env.cli import main


def test_demo_prints_a_report_and_writes_files(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "mismatch" in out and "risk ratio" in out and "demo.gif" in out
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["n_drones"] == 4 and report["completed"] is True
    assert (tmp_path / "demo.gif").stat().st_size > 0


def test_demo_json(tmp_path, capsys):
    assert main(["demo", "--no-animation", "--json", "--drones", "2", "--out", str(tmp_path)]) == 0
    assert json.loads(capsys.readouterr().out)["n_drones"] == 2


def test_ids(capsys):
    assert main(["ids"]) == 0
    assert "mset/Testbed-v0" in capsys.readouterr().out
    assert main(["ids", "--gymnasium"]) == 0
    assert "mset/TestbedCentral-v0" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["demo", "--drones", "0"], "must be >= 1"),
    (["demo", "--drones", "four"], "is not an integer"),
    (["fly-to-the-moon"], "invalid choice"),
])
def test_bad_arguments_are_named(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_console_script_entry_point():
    out = subprocess.run([sys.executable, "-m", "mset_env.cli", "ids"], capture_output=True, text=True, check=True)
    assert "mset/Grid3x3-v0" in out.stdout
