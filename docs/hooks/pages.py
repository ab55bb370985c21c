"""MkDocs hook: pages made from the package's own texts, so that each is written once.

- The home page (``index.md``) is the README, its links into ``docs/`` made relative to the site.
- A page holding ``<!-- docstring: module.Class -->`` shows that class's docstring as the package
  itself has it at run time (the env classes fill their argument tables and version history in
  when their module is imported, which a static reading of the source does not see).

And two Griffe extensions for the API reference (mkdocstrings):

- :class:`InstalledSubpackages`: ``baselines/`` and ``hardware/`` are installed as
  ``mset_env.baselines`` and ``mset_env.hardware`` (pyproject's package-dir), which a static reading
  of the source tree cannot see; this loads them from their folders under those names.
- :class:`PlainRoles`: the docstrings name objects with Sphinx roles (``:class:`~a.B```, for
  ``help()`` readers and Sphinx alike); on the site they become code spans (``B``, or ``a.B``).
"""

from __future__ import annotations

import importlib
import inspect
import re
from pathlib import Path

import griffe

_ROOT = Path(__file__).resolve().parents[2]
_README = _ROOT / "README.md"
_SUBPACKAGES = {"baselines": _ROOT / "baselines", "hardware": _ROOT / "hardware"}
_ROLE = re.compile(r":(?:class|func|meth|attr|mod|data|exc|obj|py:\w+):`(~?)([^`]+)`")
_LITERAL_BLOCK = re.compile(r"(?<=\S)::$", re.M)  # reST's "text::" before an indented block
# Files of the repository beside docs/ that the README links to: on the site, their pages or code.
_OUTSIDE = {"CHANGELOG.md": "changelog.md"}
_DOCSTRING = re.compile(r"<!-- docstring: ([\w.]+)\.(\w+) -->")


def _readme() -> str:
    text = _README.read_text(encoding="utf-8").replace("](docs/", "](")
    for name, target in _OUTSIDE.items():
        text = text.replace(f"]({name})", f"]({target})")
    return re.sub(r"\[([^\]]+)\]\((LICENSE|CITATION\.cff)\)", r"`\2`", text)


def plain(text: str) -> str:
    """Sphinx roles as code spans, reST's ``::`` as a colon."""
    text = _ROLE.sub(lambda m: f"`{m.group(2).rsplit('.', 1)[-1] if m.group(1) else m.group(2)}`", text)
    return _LITERAL_BLOCK.sub(":", text)


def _docstring(match: re.Match) -> str:
    obj = getattr(importlib.import_module(match.group(1)), match.group(2))
    return plain(inspect.cleandoc(obj.__doc__))


def on_page_markdown(markdown: str, page, **kwargs) -> str:
    if page.file.src_uri == "index.md":
        return _readme()
    return _DOCSTRING.sub(_docstring, markdown)


class PlainRoles(griffe.Extension):
    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = plain(obj.docstring.value)


class InstalledSubpackages(griffe.Extension):
    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs) -> None:
        if pkg.name != "mset_env":
            return
        for name, folder in _SUBPACKAGES.items():
            sub = griffe.load(folder, extensions=griffe.load_extensions(PlainRoles),
                              docstring_parser=loader.docstring_parser, docstring_options=loader.docstring_options)
            pkg.set_member(name, sub)
