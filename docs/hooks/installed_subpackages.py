"""A Griffe extension for the API reference: ``baselines/`` and ``hardware/`` are installed as
``mset_env.baselines`` and ``mset_env.hardware`` (pyproject's package-dir), which a static reading
of the source tree cannot see; this loads them from their folders under those names."""

from __future__ import annotations

from pathlib import Path

import griffe

_ROOT = Path(__file__).resolve().parents[2]
_SUBPACKAGES = {"baselines": _ROOT / "baselines", "hardware": _ROOT / "hardware"}


class InstalledSubpackages(griffe.Extension):
    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs) -> None:
        if pkg.name != "mset_env":
            return
        for name, folder in _SUBPACKAGES.items():
            sub = griffe.load(folder, docstring_parser=loader.docstring_parser,
                              docstring_options=loader.docstring_options)
            pkg.set_member(name, sub)
