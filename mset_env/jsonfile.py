"""Reading files that come from outside: bounded in size, and JSON strict in form.

Every JSON input the package reads from a user (traces, lab configurations, model descriptions,
sweep settings) goes through :func:`load_json`: a regular file (a device or a pipe would never end or
block) of at most a given size, UTF-8, each key of an object once (``json`` would keep the last of
a repeated key silently), nested no deeper than Python's recursion allows. Errors are raised as the
caller's own exception class, naming the file.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any

__all__ = ["read_bounded", "load_json"]


def read_bounded(path: str | os.PathLike, max_bytes: int) -> bytes:
    """The bytes of the regular file ``path``, refused (``OSError``) if it is a device, a pipe or a
    folder (``/dev/zero`` would be read forever, a pipe would block) or larger than ``max_bytes``."""
    path = Path(path)
    if not stat.S_ISREG(path.stat().st_mode):  # before opening: opening a pipe blocks; a missing file raises
        raise OSError(0, "not a regular file, but a device, a pipe or a folder")
    with path.open("rb") as handle:
        info = os.fstat(handle.fileno())
        if info.st_size > max_bytes:
            raise OSError(0, f"larger than the {_size(max_bytes)} limit")
        data = handle.read(info.st_size + 1)  # not max_bytes: read() sizes its buffer by what it is asked
    if len(data) > max_bytes:  # grew while being read
        raise OSError(0, f"larger than the {_size(max_bytes)} limit")
    return data


def _size(n_bytes: int) -> str:
    if n_bytes >= 2**20:
        return f"{n_bytes / 2**20:g} MB"
    return f"{n_bytes / 2**10:g} KB" if n_bytes >= 2**10 else f"{n_bytes} bytes"


class _RepeatedKey(ValueError):
    """A JSON object names a key twice (the message is the key)."""


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict:
    obj: dict = {}
    for key, value in pairs:
        if key in obj:
            raise _RepeatedKey(key)
        obj[key] = value
    return obj


def load_json(path: str | os.PathLike, max_bytes: int, what: str, error: type[Exception]) -> Any:
    """The JSON value of the file ``path`` (see the module docstring); anything wrong raises
    ``error("<path>: ...")``, ``what`` (e.g. ``"the trace"``) naming the content in messages."""
    path = Path(path)
    try:
        text = read_bounded(path, max_bytes).decode("utf-8")
        return json.loads(text, object_pairs_hook=_unique_keys)
    except OSError as exc:
        raise error(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None
    except json.JSONDecodeError as exc:
        raise error(f"{path}:{exc.lineno}: not JSON ({exc.msg})") from None
    except _RepeatedKey as exc:
        shown = str(exc) if len(str(exc)) <= 60 else str(exc)[:57] + "..."
        raise error(f"{path}: key {shown!r} is given twice in one object") from None
    except RecursionError:
        raise error(f"{path}: cannot read {what} (JSON nested too deeply)") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise error(f"{path}: cannot read {what} ({exc})") from None
