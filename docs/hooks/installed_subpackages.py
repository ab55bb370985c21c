"""Griffe extensions for the API reference.

- :class:`InstalledSubpackages`: ``baselines/`` and ``hardware/`` are installed as
  ``mset_env.baselines`` and ``mset_env.hardware`` (pyproject's package-dir), which a static reading
  of the source tree cannot see; this loads them from their folders under those names.
- :class:`PlainRoles`: the docstrings name objects with Sphinx roles (``:class:`~a.B```, for
  ``help()`` readers and Sphinx alike); on the site they become code spans (``B``, or ``a.B``).
"""

from __future__ import annotations

import re
from pathlib import Path

import griffe

_ROOT = Path(__file__).resolve().parents[2]
_SUBPACKAGES = {"baselines": _ROOT / "baselines", "hardware": _ROOT / "hardware"}
_ROLE = re.compile(r":(?:class|func|meth|attr|mod|data|exc|obj|py:\w+):`(~?)([^`]+)`")
_LITERAL_BLOCK = re.compile(r"(?<=\S)::$", re.M)  # reST's "text::" before an indented block


def _plain(text: str) -> str:
    text = _ROLE.sub(lambda m: f"`{m.group(2).rsplit('.', 1)[-1] if m.group(1) else m.group(2)}`", text)
    return _LITERAL_BLOCK.sub(":", text)


class PlainRoles(griffe.Extension):
    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = _plain(obj.docstring.value)


class InstalledSubpackages(griffe.Extension):
    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs) -> None:
        if pkg.name != "mset_env":
            return
        for name, folder in _SUBPACKAGES.items():
            sub = griffe.load(folder, extensions=griffe.load_extensions(PlainRoles),
                              docstring_parser=loader.docstring_parser, docstring_options=loader.docstring_options)
            pkg.set_member(name, sub)
