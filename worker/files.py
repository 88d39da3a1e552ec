"""Atomic file writes (a reader sees the old file or the whole new one, never a part), gzip copies
made that way, and the free space a writer may count on.

A disk limit: with `DISK_LIMIT_ENV` set to ``FOLDER:BYTES``, the files under FOLDER behave as a disk
of BYTES (the sizes of the files under it counted): `free_bytes` says what is left of it, and
`write_atomic` and `check_room` fail with ENOSPC, as on a full disk, once the files pass it. It
reaches every process started with that environment, so a full disk can be tested where no small
filesystem can be mounted. The database's own writes are not limited.
"""
from __future__ import annotations

import errno
import gzip
import os
import secrets
import shutil
from pathlib import Path
from typing import Callable

DISK_LIMIT_ENV = "ILLUMGRID_DISK_LIMIT"


def _disk_limit(path: Path) -> tuple[Path, int] | None:
    """(folder, bytes) of the disk limit that holds `path`, or None."""
    spec = os.environ.get(DISK_LIMIT_ENV)
    if not spec:
        return None
    folder, _, size = spec.rpartition(":")
    folder = Path(folder)
    return (folder, int(size)) if Path(os.path.abspath(path)).is_relative_to(folder) else None


def _bytes_under(folder: Path) -> int:
    """The sizes of the files under `folder`, bytes (files removed meanwhile are skipped)."""
    total = 0
    for root, _, names in os.walk(folder):
        for name in names:
            try:
                total += os.stat(os.path.join(root, name), follow_symlinks=False).st_size
            except FileNotFoundError:
                pass
    return total


def free_bytes(path: str | os.PathLike) -> int:
    """Free space for files at `path` (an existing folder or file), bytes: the disk's, or what is
    left of a disk limit that holds `path` where that is less."""
    free = shutil.disk_usage(path).free
    limit = _disk_limit(Path(path))
    if limit is not None:
        free = min(free, max(limit[1] - _bytes_under(limit[0]), 0))
    return free


def check_room(path: str | os.PathLike) -> None:
    """Raise OSError(ENOSPC) if the files of a disk limit that holds `path` (just written) pass it."""
    limit = _disk_limit(Path(path))
    if limit is not None and _bytes_under(limit[0]) > limit[1]:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


def write_atomic(path: str | os.PathLike, content: bytes | Callable[[Path], object], *,
                 fsync: bool = False) -> Path:
    """Write `content` to a temporary file beside `path`, then rename it over `path`.

    Parameters
    ----------
    path : path-like
        The file to write; its folder must exist.
    content : bytes or callable
        The bytes, or a function that writes the file at the temporary path it is given (the
        path ends in `path`'s suffix, so writers that add a missing suffix leave it alone).
    fsync : bool
        Flush the temporary file to the disk before the rename.

    Returns
    -------
    Path
        `path`. A failed write (a full disk) leaves no temporary file behind.
    """
    path = Path(path)
    # Unique per call: two writers of one file (an orphaned task and its successor) may share a process.
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.{secrets.token_hex(4)}.tmp{path.suffix}")
    try:
        if isinstance(content, (bytes, bytearray, memoryview)):
            tmp.write_bytes(content)
        else:
            content(tmp)
        check_room(tmp)
        if fsync:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def gzipped(src: Path, dst: Path, level: int = 6) -> Path:
    """`dst`, the gzip of `src` (compression `level` 1-9), made once on first request (atomically)."""
    def write(tmp: Path) -> None:
        with open(src, "rb") as fin, gzip.open(tmp, "wb", compresslevel=level) as fout:
            shutil.copyfileobj(fin, fout, 1 << 20)

    if not dst.exists():
        write_atomic(dst, write)
    return dst
