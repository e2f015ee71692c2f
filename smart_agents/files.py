"""Files that are never half-written, their sha256, JSON records read back, and how two differ.

Every file the library writes for later reading (checkpoints, datasets' JSON, the zoo registry,
results, resume state) goes through :func:`atomic_write`: the bytes go to a temporary file in the
same folder, which is then renamed over the target, so a reader (or a run killed mid-write)
sees the old file or the new one, never a mix. Temporary names start with :data:`TMP_PREFIX`,
so a folder's owner can sweep what a killed writer left behind.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import filelock

TMP_PREFIX = ".tmp-"
HASH_BLOCK = 1 << 22  # bytes read per update while hashing


def fsync_dir(path: str | os.PathLike) -> None:
    """Make a folder's entries (a rename into it) survive a power loss, not only a kill."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@functools.lru_cache(maxsize=1)
def _umask() -> int:
    """The process's umask (reading it means setting it: once, then put back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(
    path: str | os.PathLike, write: Callable[[str], None], *, durable: bool = False
) -> Path:
    """Write ``path`` through ``write(tmp_path)`` and rename it into place.

    ``durable`` also fsyncs the file and its folder (datasets: a collection must survive a crash
    of the machine, not only of the process).
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f"{TMP_PREFIX}{path.name}.")
    os.close(fd)
    try:
        write(tmp)
        # mkstemp makes the file private (0600); give it the mode open() would have.
        os.chmod(tmp, 0o666 & ~_umask())
        if durable:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    if durable:
        fsync_dir(path.parent)
    return path


@contextlib.contextmanager
def exclusive_lock(path: str | os.PathLike, *, wait: bool = True) -> Iterator[bool]:
    """Hold an exclusive lock on the file ``path`` (made if missing) for the ``with`` block, so
    that processes sharing a folder take turns; yields False, holding nothing, where another
    holder has it and ``wait`` is False. Through ``filelock``: ``flock`` on Unix and
    ``msvcrt`` on Windows, which the OS drops when its holder dies."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = filelock.FileLock(path)
    try:
        lock.acquire(timeout=-1 if wait else 0)
    except filelock.Timeout:
        yield False
        return
    try:
        yield True
    finally:
        lock.release()


def atomic_write_text(path: str | os.PathLike, text: str, *, durable: bool = False) -> Path:
    return atomic_write(
        path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"), durable=durable
    )


def atomic_write_json(
    path: str | os.PathLike, obj: Any, *, indent: int = 2, durable: bool = False
) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=indent) + "\n", durable=durable)


def replace_dir(tmp: str | os.PathLike, final: str | os.PathLike) -> None:
    """Swap a fully written folder ``tmp`` in for ``final``; a kill leaves one of them whole."""
    tmp, final = Path(tmp), Path(final)
    old = final.with_name(final.name + ".old")
    if final.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(final, old)
    os.replace(tmp, final)
    if old.exists():
        shutil.rmtree(old)


def last_replaced(final: str | os.PathLike, marker: str) -> Path | None:
    """The folder :func:`replace_dir` last swapped in for ``final`` (its ``marker`` file is
    there): ``final``, or the old one a kill inside the swap left beside it; None if neither."""
    final = Path(final)
    for folder in (final, final.with_name(final.name + ".old")):
        if (folder / marker).is_file():
            return folder
    return None


def sha256_file(path: str | os.PathLike, *more: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes (of several files' bytes, concatenated in order)."""
    digest = hashlib.sha256()
    for p in (path, *more):
        with open(p, "rb") as f:
            while block := f.read(HASH_BLOCK):
                digest.update(block)
    return digest.hexdigest()


def read_json_object(
    path: str | os.PathLike, error: type[Exception] = ValueError, hint: str = ""
) -> dict[str, Any]:
    """The JSON object in ``path``, or ``error`` naming the file: a truncated file (a writer
    killed before :func:`atomic_write` existed, or a copy cut short) would else surface as a bare
    JSON message with no path. ``hint`` ends the message with what to do about it."""
    path = Path(path)
    try:
        payload = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise error(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno}){hint}") from None
    if not isinstance(payload, dict):
        raise error(f"{path}: must hold a JSON object{hint}")
    return payload


def json_differences(a: Any, b: Any, prefix: str = "") -> dict[str, tuple[Any, Any]]:
    """Every leaf where two JSON-like values differ, ``{dotted path: (a's, b's)}``, in sorted
    key order; lists of one length are compared item by item, anything else as a whole."""
    if isinstance(a, dict) and isinstance(b, dict):
        out: dict[str, tuple[Any, Any]] = {}
        for key in sorted(set(a) | set(b)):
            out |= json_differences(a.get(key), b.get(key), f"{prefix}.{key}" if prefix else key)
        return out
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b):
        out = {}
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            out |= json_differences(x, y, f"{prefix}[{i}]")
        return out
    return {} if a == b else {prefix: (a, b)}


__all__ = [
    "TMP_PREFIX",
    "atomic_write",
    "atomic_write_json",
    "atomic_write_text",
    "exclusive_lock",
    "fsync_dir",
    "json_differences",
    "last_replaced",
    "read_json_object",
    "replace_dir",
    "sha256_file",
]
