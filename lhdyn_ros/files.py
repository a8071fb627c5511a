"""Writing outputs so that a kill at any moment leaves the complete old or the complete new one.

Every writer of the package goes through here:

- :func:`write_atomic` (and :func:`write_bytes`, :func:`write_text`, :func:`write_json`): a callback writes
  the content to a hidden temporary sibling ``.NAME.tmp-PID``, which is flushed to disk (``fsync``) and
  renamed over ``NAME`` (``os.replace``, atomic within one file system);
- :func:`temp_dir` and :func:`replace_dir`: a directory built whole in a hidden sibling ``.NAME.tmp-PID``
  and moved into place, swapped in one step with an existing one on Linux (``renameat2``), else through
  ``.NAME.old-PID``;
- :func:`clean_stale`: removes the hidden siblings of writers that were killed (their process is gone,
  :func:`pid_alive`);
- :func:`file_sha256`: the digest that ties datasets, checkpoints and results to exact bytes.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import hashlib
import json
import os
import re
import shutil
from collections.abc import Callable
from pathlib import Path

#: hidden siblings written by this module: ``.NAME.tmp-PID`` (being written), ``.NAME.old-PID`` (being replaced)
_SIBLING = re.compile(r"^\..+\.(tmp|old)-(\d+)$")


def _sibling(path: Path, tag: str) -> Path:
    return path.with_name(f".{path.name}.{tag}-{os.getpid()}")


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path, write: Callable[[Path], object]) -> Path:
    """``write(tmp)`` writes the whole content to ``tmp`` (and may check it, raising to abort); then ``tmp``
    is synced to disk and renamed to ``path``. On any error ``tmp`` is removed and ``path`` is untouched.
    Creates the parent directory. Returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _sibling(path, "tmp")
    try:
        write(tmp)
        _fsync(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (:func:`write_atomic`)."""
    return write_atomic(path, lambda tmp: tmp.write_bytes(data))


def write_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`write_atomic`)."""
    return write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_json(path, obj, indent: int | None = 2, allow_nan: bool = True) -> Path:
    """Write ``obj`` as JSON (one trailing newline) to ``path`` atomically (:func:`write_atomic`)."""
    return write_text(path, json.dumps(obj, indent=indent, allow_nan=allow_nan) + "\n")


def temp_dir(out) -> Path:
    """A fresh, empty hidden sibling ``.NAME.tmp-PID`` of directory ``out`` to build it in (then
    :func:`replace_dir`); one left by a killed writer is removed first (:func:`clean_stale`)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(out.parent, out.name)
    tmp = _sibling(out, "tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    return tmp


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two directories in one step (Linux ``renameat2``); False where that is not available."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError, TypeError):
        return False
    return fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0


def replace_dir(tmp, out) -> None:
    """Directory ``tmp`` becomes ``out``; what was at ``out`` (a directory) is removed. Readers see the
    complete old or the complete new directory: one atomic swap on Linux, else two renames through
    ``.NAME.old-PID`` (between them ``out`` is briefly absent)."""
    tmp, out = Path(tmp), Path(out)
    if not out.exists():
        os.replace(tmp, out)
        return
    if _exchange(tmp, out):  # tmp now holds the old directory
        shutil.rmtree(tmp, ignore_errors=True)
        return
    old = _sibling(out, "old")
    os.replace(out, old)
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (one of another user counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale(directory, name: str | None = None) -> int:
    """Remove the hidden siblings (``.NAME.tmp-PID``, ``.NAME.old-PID``; files or directories) in
    ``directory`` whose writing process is gone; only those of ``NAME == name`` when given. Returns how
    many were removed."""
    removed = 0
    directory = Path(directory)
    if not directory.is_dir():
        return 0
    for entry in directory.iterdir():
        m = _SIBLING.match(entry.name)
        if not m or (name is not None and entry.name != f".{name}.{m[1]}-{m[2]}"):
            continue
        pid = int(m[2])
        if pid == os.getpid() or pid_alive(pid):
            continue  # a live process is writing it
        try:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            removed += 1
        except OSError:
            pass
    return removed


def file_sha256(path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
