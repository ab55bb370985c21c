"""Shared fixtures: where the reference data lives, and small scripted missions."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

ROOT = Path(__file__).resolve().parent.parent
SHARED = Path(os.environ.get("MSET_SHARED", ROOT.parent / "shared"))
MSET_REF = SHARED / "reference" / "mset"


@pytest.fixture
def mset_ref() -> Path:
    """The folder of real M-SET inputs; tests using it skip when it is absent."""
    if not MSET_REF.is_dir():
        pytest.skip(f"reference data not found at {MSET_REF}")
    return MSET_REF


def open_mission(bases, cells=((3.0, 3.0),), size=0.5, arena=(-2.0, -2.0, 4.0, 4.0), req=None):
    """A mission for scripted scenarios: drone i starts at ``bases[i]``."""
    from mset_env import Mission

    cells = np.asarray(cells, dtype=float)
    return Mission(name="scripted", cell_centres=cells, cell_sizes=np.array([size, size]),
                   requirements=np.ones(len(cells)) if req is None else np.asarray(req, float),
                   bases=np.asarray(bases, float), arena=arena)
