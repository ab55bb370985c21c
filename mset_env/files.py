"""Files: reading what comes from outside (regular files only, bounded in size, JSON strict in
form), writing in a user's folders without ever following a planted link (:func:`open_output`,
:func:`atomic_output`), and showing a file's value in a one-line message (:func:`shown`).

Reading. Every file the package reads from a user (mission CSVs, plan files, EPOS inputs, traces,
lab configurations, model descriptions, sweep settings, ``runs.jsonl``, flight logs) goes through
:func:`read_bounded` (or :func:`read_text` and :func:`load_json` on top of it): the file is opened
without blocking and refused unless it is a regular file (a device such as ``/dev/zero`` would be
read forever, a pipe would block, a folder has no content), and refused if it is larger than the
reader's bound. A link to a regular file is read (inputs are the user's own); JSON objects may name
each key once (``json`` would keep the last of a repeated key silently).

Writing. A file the package writes in a user's folder is either written whole beside its name and
renamed over it (:func:`atomic_output`: a planted link at the name is replaced, its target
untouched; a device, pipe, socket or folder there is refused), or opened in place by
:func:`open_output` (logs written line by line, a lock), which refuses a link, a special file and
a file with several names (a hard link) instead of writing through it; a folder the package makes
inside an output folder (:func:`make_folder`) is never a planted link. Temporary files carry a name no user file has by accident
(``.<stem>.mset-tmp-<16 hex digits><suffix>``), and :func:`remove_temporaries` deletes only those of
the names a caller writes, regular files of this user, one name each.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import secrets
import stat
from pathlib import Path
from typing import IO, Any, Iterable, Iterator

__all__ = ["read_bounded", "read_text", "parse_decimal", "parse_json", "load_json", "open_output", "atomic_output", "temporary_name",
           "check_replaceable", "make_folder", "remove_temporaries", "sync_folder", "shown"]

_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_NONBLOCK = getattr(os, "O_NONBLOCK", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_NOCTTY = getattr(os, "O_NOCTTY", 0)
_TEMPORARY = re.compile(r"\.(?P<stem>.+)\.mset-tmp-[0-9a-f]{16}(?P<suffix>\.[^.]*)?")


def shown(value: Any, limit: int = 60) -> str:
    """``repr(value)``, cut to ``limit`` characters (a 300-digit integer, a long list)."""
    try:
        text = repr(value)
    except RecursionError:
        return "a value nested too deeply"
    except ValueError:  # an integer of more digits than Python converts to text
        return "a number too long to show"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _kind(mode: int) -> str | None:
    """What a file that is not a regular one is (None for a regular file)."""
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a pipe"), (stat.S_ISCHR, "a device"),
                       (stat.S_ISBLK, "a device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISLNK, "a symbolic link")):
        if test(mode):
            return name
    return None if stat.S_ISREG(mode) else "not a regular file"


def _size(n_bytes: int) -> str:
    if n_bytes >= 2**20:
        return f"{n_bytes / 2**20:g} MB"
    return f"{n_bytes / 2**10:g} KB" if n_bytes >= 2**10 else f"{n_bytes} bytes"


def read_bounded(path: str | os.PathLike, max_bytes: int) -> bytes:
    """The bytes of the regular file ``path`` (or of the regular file a link names); ``OSError``
    (its ``strerror`` says why) for a folder, a pipe, a device or a socket, or a file larger than
    ``max_bytes``. The file is opened without blocking, so a pipe is refused, never waited on."""
    fd = os.open(path, os.O_RDONLY | _NONBLOCK | _CLOEXEC | _NOCTTY)
    try:
        info = os.fstat(fd)
        kind = _kind(info.st_mode)
        if kind:
            raise OSError(errno.EINVAL, f"not a regular file, but {kind}", os.fspath(path))
        if info.st_size > max_bytes:
            raise OSError(errno.EFBIG, f"larger than the {_size(max_bytes)} limit", os.fspath(path))
        handle = open(fd, "rb", buffering=0, closefd=True)
    except BaseException:
        os.close(fd)
        raise
    with handle:
        chunks, total = [], 0
        while chunk := handle.read(min(max_bytes - total, 1 << 20) + 1):  # read() is bounded by what it is asked
            chunks.append(chunk)
            total += len(chunk)
            if total > max_bytes:  # grew while being read
                raise OSError(errno.EFBIG, f"larger than the {_size(max_bytes)} limit", os.fspath(path))
    return b"".join(chunks)


def read_text(path: str | os.PathLike, max_bytes: int, what: str, error: type[Exception],
              encoding: str = "utf-8") -> str:
    """The text of the regular file ``path`` (:func:`read_bounded`), decoded; anything wrong raises
    ``error("<path>: ...")``, ``what`` (e.g. ``"the mission"``) naming the content."""
    try:
        data = read_bounded(path, max_bytes)
    except OSError as exc:
        raise error(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not a text file (byte {exc.start} is not {exc.encoding.upper()})") from None


class _RepeatedKey(ValueError):
    """A JSON object names a key twice (the message is the key)."""


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict:
    obj: dict = {}
    for key, value in pairs:
        if key in obj:
            raise _RepeatedKey(key)
        obj[key] = value
    return obj


_DECIMAL = re.compile(r"\s*[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|inf|infinity|nan)\s*",
                      re.IGNORECASE | re.ASCII)


def parse_decimal(text: str) -> float:
    """``text`` as a number if it is a plain ASCII decimal (spaces around it, ``inf`` and ``nan``
    allowed); ``ValueError`` otherwise. ``float`` alone would also read ``1_000`` and other scripts'
    digits (``٤.٢``), which no file the package reads means."""
    if not _DECIMAL.fullmatch(text):
        raise ValueError(f"{shown(text)} is not a decimal number")
    return float(text)


def parse_json(text: str | bytes) -> Any:
    """``json.loads`` that refuses (``ValueError``) an object naming a key twice."""
    return json.loads(text, object_pairs_hook=_unique_keys)


def load_json(path: str | os.PathLike, max_bytes: int, what: str, error: type[Exception]) -> Any:
    """The JSON value of the file ``path`` (see the module docstring); anything wrong raises
    ``error("<path>: ...")``, ``what`` (e.g. ``"the trace"``) naming the content in messages."""
    text = read_text(path, max_bytes, what, error)
    try:
        return parse_json(text)
    except json.JSONDecodeError as exc:
        raise error(f"{path}:{exc.lineno}: not JSON ({exc.msg})") from None
    except _RepeatedKey as exc:
        raise error(f"{path}: key {shown(str(exc))} is given twice in one object") from None
    except RecursionError:
        raise error(f"{path}: cannot read {what} (JSON nested too deeply)") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise error(f"{path}: cannot read {what} ({exc})") from None


def open_output(path: str | os.PathLike, mode: str = "w", **options: Any) -> IO:
    """``path`` opened for writing in place (``mode`` ``"w"`` or ``"wb"`` starts it empty, ``"a"``
    or ``"ab"`` appends; ``options`` go to :func:`open`), created if absent. Refused with an
    ``OSError`` naming ``path``, before anything is written, if the name is a symbolic link (never
    followed), a folder, a pipe, a device or a socket, or a file of several names (a hard link,
    which would write into another file)."""
    if mode not in ("w", "wb", "a", "ab"):
        raise ValueError(f"open_output: mode {mode!r} is not 'w', 'wb', 'a' or 'ab'")
    append = mode.startswith("a")
    flags = os.O_WRONLY | os.O_CREAT | _NOFOLLOW | _NONBLOCK | _CLOEXEC | _NOCTTY | (os.O_APPEND if append else 0)
    name = os.fspath(path)
    try:
        fd = os.open(name, flags, 0o666)
    except OSError as exc:
        if exc.errno in (errno.ELOOP, errno.EMLINK) and os.path.islink(name):  # EMLINK: the BSDs
            raise OSError(errno.ELOOP, "a symbolic link, which is never written through", name) from None
        if exc.errno == errno.ENXIO:  # a pipe without a reader, a device without a driver
            raise OSError(errno.ENXIO, "not a regular file, but a pipe or a device", name) from None
        if exc.errno == errno.EISDIR:
            raise OSError(errno.EISDIR, "not a regular file, but a folder", name) from None
        raise
    try:
        info = os.fstat(fd)
        kind = _kind(info.st_mode)
        if kind:
            raise OSError(errno.EINVAL, f"not a regular file, but {kind}", name)
        if info.st_nlink > 1:
            raise OSError(errno.EMLINK, f"a file with {info.st_nlink} names (hard links), which is never written "
                          "through", name)
        if _NONBLOCK:
            os.set_blocking(fd, True)
        if not append:
            os.ftruncate(fd, 0)
        return open(fd, mode, closefd=True, **options)
    except BaseException:
        os.close(fd)
        raise


def temporary_name(path: str | os.PathLike) -> Path:
    """A new temporary name beside ``path``: ``.<stem>.mset-tmp-<16 hex digits><suffix>`` (the
    suffix kept, for writers that go by it)."""
    path = Path(path)
    return path.with_name(f".{path.stem}.mset-tmp-{secrets.token_hex(8)}{path.suffix}")


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to (created empty, exclusively, so no planted file
    or link is written through); when the block ends without error the file is synced and renamed
    over ``path`` (a reader sees the old file or the new one, never a part; a link at ``path`` is
    replaced, its target untouched; a device, a pipe, a socket or a folder there is refused, before
    anything is written), otherwise it is removed. An ``OSError`` names
    ``path``, not the temporary file."""
    path = Path(path)
    check_replaceable(path)
    tmp = temporary_name(path)
    try:
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW | _CLOEXEC, 0o666))
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDWR | _NOFOLLOW | _CLOEXEC)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        check_replaceable(path)  # again: something may have been put there while the file was written
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.errno is not None:  # name the file meant, not the temporary one
            raise OSError(exc.errno, exc.strerror, str(path)) from exc
        raise
    sync_folder(path.parent)


def check_replaceable(path: Path) -> None:
    """Refuse (``OSError``) to rename a file over ``path`` if it is a device, a pipe, a socket or a
    folder: a file or a link at the name is replaced (the link's target untouched), but a special
    file is no output (``/dev/null`` given as an output must stay the device it is)."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return
    if not (stat.S_ISREG(mode) or stat.S_ISLNK(mode)):
        raise OSError(errno.EEXIST, f"not a regular file, but {_kind(mode)}, which is never replaced", str(path))


def make_folder(path: str | os.PathLike) -> Path:
    """Create the folder ``path`` (and its parents) unless it exists; refuse (``OSError`` naming
    it) a name that is a symbolic link or no folder, so that a folder the package makes inside a
    user's output folder (logs, checkpoints) is never reached through a link planted there."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    mode = os.lstat(path).st_mode
    if stat.S_ISLNK(mode):
        raise OSError(errno.ELOOP, "a symbolic link, which is never written through", str(path))
    if not stat.S_ISDIR(mode):
        raise OSError(errno.ENOTDIR, f"not a folder, but {_kind(mode)}", str(path))
    return path


def remove_temporaries(folder: str | os.PathLike, names: Iterable[str]) -> list[Path]:
    """Delete the temporary files :func:`atomic_output` left in ``folder`` for the file ``names``
    (a process killed while writing): only regular files of this user with one name whose name
    :func:`temporary_name` could have given one of ``names``. Returns those deleted."""
    wanted = set(names)
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        match = _TEMPORARY.fullmatch(entry.name)
        if not match or f"{match['stem']}{match['suffix'] or ''}" not in wanted:
            continue
        try:
            info = entry.stat(follow_symlinks=False)
            mine = not hasattr(os, "getuid") or info.st_uid == os.getuid()
            if stat.S_ISREG(info.st_mode) and info.st_nlink == 1 and mine:
                os.unlink(entry.path)
                removed.append(Path(entry.path))
        except OSError:
            continue
    return removed


def sync_folder(folder: str | os.PathLike) -> None:
    """Make a rename in ``folder`` durable (POSIX; Windows cannot open a folder)."""
    if os.name == "posix":
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
