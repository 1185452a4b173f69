"""Atomic file writes: a temporary file beside the target, fsync, then one `os.replace`.

A crash or a kill leaves either the old file, the whole new file, or nothing; never a half-written
one. Files get the permissions `open()` would give (mkstemp's default is 0600).
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import glob
import hashlib
import json
import os
import shutil
import socket
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Permission bits of a new file under the process umask."""
    return 0o666 & ~_umask()


@contextmanager
def _replace_from_temp(target: Path) -> Iterator[str]:
    """A temporary file name beside `target`; after the block it gets `file_mode()` and replaces
    `target`. If the block (or the replace) raises, the temporary file is removed."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    try:
        yield tmp_name
        os.chmod(tmp_name, file_mode())
        os.replace(tmp_name, target)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    path = Path(path)
    with _replace_from_temp(path) as tmp_name, open(tmp_name, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, value: Any, *, indent: int | None = None,
                      separators: tuple[str, str] | None = None, trailing_newline: bool = False) -> Path:
    """JSON (no NaN or infinity: `allow_nan=False`) written atomically."""
    text = json.dumps(value, indent=indent, separators=separators, allow_nan=False)
    return atomic_write_text(path, text + ("\n" if trailing_newline else ""))


def atomic_copy(source: str | os.PathLike, target: str | os.PathLike) -> Path:
    target = Path(target)
    with _replace_from_temp(target) as tmp_name:
        shutil.copyfile(source, tmp_name)
    return target


def folder_mode() -> int:
    """Permission bits of a new folder under the process umask (mkdtemp's are 0700)."""
    return 0o777 & ~_umask()


def owner_is_gone(pid: int) -> bool:
    """True when no process `pid` runs on this host (the writer of a temporary was killed)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        return False
    return False


_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def exchange_paths(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Swap two existing paths in one step (Linux `renameat2(RENAME_EXCHANGE)`): a reader sees
    one or the other, never neither. False where the system or file system cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(code, os.strerror(code), os.fsdecode(b))


def _staging_prefix(target: Path) -> str:
    return f".{target.name}.{socket.gethostname()}-{os.getpid()}-"


def remove_stale_staging(target: str | os.PathLike) -> int:
    """Delete the staging / retired folders that killed processes of this host left beside
    `target` (`.<name>.<host>-<pid>-<random>.tmp` / `.old`). Returns how many."""
    target = Path(target)
    host = socket.gethostname()
    removed = 0
    try:
        entries = list(target.parent.glob(f".{glob.escape(target.name)}.*"))
    except OSError:
        return 0
    for entry in entries:
        stem, _, suffix = entry.name[len(target.name) + 2:].rpartition(".")
        parts = stem.rsplit("-", 2)
        if suffix not in ("tmp", "old") or len(parts) != 3:
            continue
        owner_host, pid, _ = parts
        if owner_host == host and pid.isdigit() and owner_is_gone(int(pid)):
            shutil.rmtree(entry, ignore_errors=True)
            removed += 1
    return removed


@contextmanager
def atomic_folder(target: str | os.PathLike) -> Iterator[Path]:
    """A staging folder beside `target`, published as `target` when the block succeeds.

    The staging folder gets normal folder permissions and replaces `target` in one step: swapped
    with an existing `target` by `exchange_paths` (else `target` is first moved aside, then the
    staging folder renamed in), and the old folder deleted. If the block raises, the staging
    folder is removed and `target` is left as it was: never a half-written folder under the
    target's name. A symbolic link `target` is followed (the folder it names is replaced).
    Staging folders of killed processes of this host are cleaned up on the next call.
    """
    target = Path(target)
    if target.is_symlink():
        target = target.resolve()
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(target)
    staging = Path(tempfile.mkdtemp(prefix=_staging_prefix(target), suffix=".tmp", dir=target.parent))
    try:
        yield staging
        os.chmod(staging, folder_mode())
        if target.exists() and exchange_paths(staging, target):
            shutil.rmtree(staging, ignore_errors=True)  # now the old folder
        elif target.exists():
            retired = Path(tempfile.mkdtemp(prefix=_staging_prefix(target), suffix=".old", dir=target.parent))
            os.replace(target, retired / target.name)
            os.replace(staging, target)
            shutil.rmtree(retired, ignore_errors=True)
        else:
            os.replace(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def fsync_tree(folder: str | os.PathLike) -> None:
    """fsync every file and folder under `folder` (before publishing it by a rename)."""
    folder = Path(folder)
    for path in sorted(folder.rglob("*"), reverse=True) + [folder]:
        flags = os.O_RDONLY | (os.O_DIRECTORY if path.is_dir() else 0)
        fd = os.open(path, flags)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextmanager
def file_lock(path: str | os.PathLike, *, on_wait: Callable[[], None] | None = None) -> Iterator[None]:
    """An exclusive `flock` on `path` (created if absent), held for the block; `on_wait()` is called
    if another process holds it. The kernel releases it when its holder dies: a killed process
    never leaves it taken."""
    with open(path, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if on_wait is not None:
                on_wait()
            fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's content, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()
