"""Atomic file writes: a temporary file beside the target, fsync, then one `os.replace`.

A crash or a kill leaves either the old file, the whole new file, or nothing; never a half-written
one. Files get the permissions `open()` would give (mkstemp's default is 0600).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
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


@contextmanager
def atomic_folder(target: str | os.PathLike) -> Iterator[Path]:
    """A staging folder beside `target`, published as `target` when the block succeeds.

    The staging folder gets normal folder permissions and replaces `target` by rename (an existing
    `target` is first moved aside, then deleted). If the block raises, the staging folder is removed
    and `target` is left as it was: never a half-written folder under the target's name.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    try:
        yield staging
        os.chmod(staging, folder_mode())
        if target.exists():
            retired = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".old", dir=target.parent))
            os.replace(target, retired / target.name)
            os.replace(staging, target)
            shutil.rmtree(retired, ignore_errors=True)
        else:
            os.replace(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's content, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()
