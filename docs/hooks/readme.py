"""MkDocs hook: the site's home page is the README, its links into ``docs/`` made relative to the
site (one text for both)."""

from __future__ import annotations

import re
from pathlib import Path

_README = Path(__file__).resolve().parents[2] / "README.md"
# Files of the repository beside docs/ that the README links to: on the site, their pages or code.
_OUTSIDE = {"CHANGELOG.md": "changelog.md"}


def on_page_markdown(markdown: str, page, **kwargs) -> str:
    if page.file.src_uri != "index.md":
        return markdown
    text = _README.read_text(encoding="utf-8").replace("](docs/", "](")
    for name, target in _OUTSIDE.items():
        text = text.replace(f"]({name})", f"]({target})")
    return re.sub(r"\[([^\]]+)\]\((LICENSE|CITATION\.cff)\)", r"`\2`", text)
