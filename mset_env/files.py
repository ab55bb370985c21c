"""Files: reading what comes from outside (bounded in size, JSON strict in form), writing results
whole (:func:`atomic_output`), and showing a file's value in a one-line message (:func:`shown`).

Every JSON input the package reads from a user (traces, lab configurations, model descriptions,
sweep settings) goes through :func:`load_json`: a regular file (a device or a pipe would never end or
block) of at most a given size, UTF-8, each key of an object once (``json`` would keep the last of
a repeated key silently), nested no deeper than Python's recursion allows. Errors are raised as the
caller's own exception class, naming the file.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import stat
from pathlib import Path
from typing import Any, Iterator

__all__ = ["read_bounded", "load_json", "atomic_output", "sync_folder", "shown"]


def shown(value: Any, limit: int = 60) -> str:
    """``repr(value)``, cut to ``limit`` characters (a 300-digit integer, a long list)."""
    try:
        text = repr(value)
    except RecursionError:
        return "a value nested too deeply"
    return text if len(text) <= limit else text[: limit - 3] + "..."


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; when the block ends without error the file is
    synced and renamed over ``path`` (a reader sees the old file or the new one, never a part),
    otherwise it is removed. The temporary name keeps the suffix, for writers that go by it. An
    ``OSError`` names ``path``, not the temporary file."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp-{secrets.token_hex(4)}{path.suffix}")
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDWR)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.errno is not None:  # name the file meant, not the temporary one
            raise OSError(exc.errno, exc.strerror, str(path)) from exc
        raise
    sync_folder(path.parent)


def sync_folder(folder: str | os.PathLike) -> None:
    """Make a rename in ``folder`` durable (POSIX; Windows cannot open a folder)."""
    if os.name == "posix":
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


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
        key = str(exc) if len(str(exc)) <= 60 else str(exc)[:57] + "..."
        raise error(f"{path}: key {key!r} is given twice in one object") from None
    except RecursionError:
        raise error(f"{path}: cannot read {what} (JSON nested too deeply)") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise error(f"{path}: cannot read {what} ({exc})") from None
