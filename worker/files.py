"""Atomic file writes (a reader sees the old file or the whole new one, never a part), and gzip copies made that way."""
from __future__ import annotations

import gzip
import os
import secrets
import shutil
from pathlib import Path
from typing import Callable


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
