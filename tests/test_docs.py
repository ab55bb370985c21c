"""The documentation: the site builds with warnings as errors, and every code block of the README
and of every page runs.

A page's ``python`` blocks run in order as one script, in a fresh folder; its ``bash`` blocks run
command by command in that folder after them (a command may use what one before it wrote). Long
jobs run through the same code with reduced arguments (``REDUCED``: fewer timesteps, maps and
seeds, appended after the page's own, so that they win). Three kinds of line are not run:

- the set-up lines (``python3 -m venv``, ``. .venv/bin/activate``, ``pip install``): the set-up CI
  itself performs before it runs these tests, and the test suite itself (``python -m pytest``);
- comments and blank lines;
- the blocks a page marks, in the paragraph just before the block, with a sentence that starts
  ``*Not run by the documentation test:`` and gives the reason (live flights, BenchMARL's own
  environment, paths only a finished run has), shown on the page.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").rglob("*.md")])
NOT_RUN = "*Not run by the documentation test:"
SETUP = re.compile(r"^(python3? -m venv |\. \S*/bin/activate|pip install |python -m pip install |python -m pytest)")
# Options a page may give with a large budget, and the small one the test gives them instead.
SMALLER = [(r"--seeds( \d+)+", "--seeds 0"), (r"--checkpoint-every \d+", "--checkpoint-every 512"),
           (r"--eval-every \d+", "--eval-every 512"), (r"--worlds-per-size( [\d:]+)+", "--worlds-per-size 2")]
# (command prefix, arguments appended): the same code with a small budget.
REDUCED = [
    ("mset train sb3", "--timesteps 1024 --max-cycles 12"),
    ("mset bench --preset mset-results", "--maps 0-1 --drones 2 --workers 1"),
    ("mset bench", "--maps 1000-1001 --drones 2 --max-cycles 40 --workers 1"),
    ("python scripts/train_testbed.py", "--timesteps 1024 --maps 1000-1001 --workers 1"),
    ("mset run", "--max-cycles 60"),
    ("mset demo", "--workers 1 --no-animation"),
]
_FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)


def blocks(page: Path) -> list[tuple[str, str, bool]]:
    """``(language, code, run)`` for each fenced block of ``page``."""
    text = page.read_text(encoding="utf-8")
    found = []
    for match in _FENCE.finditer(text):
        before = text[:match.start()].rstrip().rsplit("\n\n", 1)[-1]
        found.append((match.group(1), match.group(2), NOT_RUN not in before))
    return found


def commands(code: str) -> list[str]:
    """The commands of a bash block to run: continuation lines joined, set-up lines and comments
    left out, each with its reduced arguments."""
    joined = re.sub(r"\\\n\s*", " ", code)
    out = []
    for line in joined.splitlines():
        for part in line.split(" && "):
            part = part.split("  #", 1)[0].strip()
            if not part or part.startswith("#") or SETUP.match(part):
                continue
            for pattern, replacement in SMALLER:
                part = re.sub(pattern, replacement, part)
            for prefix, extra in REDUCED:
                if part.startswith(prefix):
                    part = f"{part} {extra}"
                    break
            out.append(part)
    return out


def _page_id(page: Path) -> str:
    return page.relative_to(ROOT).as_posix()


def test_every_block_is_python_bash_or_plain_text_and_every_skip_gives_a_reason():
    for page in PAGES:
        for language, code, run in blocks(page):
            assert language in ("python", "bash", "text", ""), f"{_page_id(page)}: a ```{language} block"
        text = page.read_text(encoding="utf-8")
        for match in re.finditer(re.escape(NOT_RUN) + r"([^*]*)\*", text):
            assert len(match.group(1).strip()) > 10, f"{_page_id(page)}: a block not run without its reason"


def test_the_readme_is_at_most_12_kb_and_points_into_the_site():
    readme = (ROOT / "README.md").read_bytes()
    assert len(readme) <= 12 * 1024, f"README.md is {len(readme):,} bytes"
    for link in re.findall(rb"\]\((docs/[^)#]+)", readme):
        assert (ROOT / link.decode()).exists(), link


def test_the_site_builds_with_warnings_as_errors(tmp_path):
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    out = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                         cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    assert (tmp_path / "site" / "env" / "parallel" / "index.html").is_file()
    page = (tmp_path / "site" / "env" / "parallel" / "index.html").read_text(encoding="utf-8")
    assert "Observation Space" in page and "Version History" in page  # generated from the class's docstring


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES, ids=_page_id)
def test_every_code_block_of_the_page_runs(page, tmp_path):
    found = [(language, code) for language, code, run in blocks(page) if run]
    python = "\n".join(code for language, code in found if language == "python")
    shell = [command for language, code in found if language == "bash" for command in commands(code)]
    if not python and not shell:
        pytest.skip("no code to run on this page")
    shutil.copytree(ROOT / "scripts", tmp_path / "scripts", ignore=shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "MPLBACKEND": "Agg", "SDL_VIDEODRIVER": "dummy"}
    if python:
        out = subprocess.run([sys.executable, "-c", python], cwd=tmp_path, capture_output=True, text=True,
                             timeout=900, env=env)
        assert out.returncode == 0, f"{_page_id(page)}'s python blocks:\n{out.stderr[-3000:]}"
    bin_dir = Path(sys.executable).parent
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    for command in shell:
        argv = shlex.split(command)
        if argv[0] == "python":
            argv[0] = sys.executable
        out = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=900, env=env)
        assert out.returncode == 0, f"{_page_id(page)}: `{command}` failed:\n{out.stderr[-3000:]}"
