"""Volumes that are many files: a folder (on the command line) or a .zip archive (over HTTP).

A `Bundle` lists its members with their declared sizes and reads them within one byte budget:
a reader first reserves the members it will read (`reserve`: the sum of their declared,
uncompressed sizes against what is left of the budget, before any is inflated), and every read
stops as soon as it passes the member's declared size or the budget, so a zip bomb (an honest
directory with a huge total, or a member that inflates far past what the directory says) is
refused before or while inflating. A DICOM series, a folder of TIFF slices and an OME-Zarr
hierarchy are read through it (`dicom`, `tiff`, `omezarr`).
"""
from __future__ import annotations

import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from illumgrid.worker.formats.checks import (
    CHUNK_BYTES, Limits, UnknownFormatError, VolumeFormatError, VolumeTooLargeError,
)

MAX_MEMBERS = 100_000
"""The most files a folder or an archive may hold."""


@dataclass(frozen=True)
class Member:
    """One file of a bundle: its path inside (POSIX, relative) and its declared size in bytes."""

    name: str
    size: int

    @property
    def base(self) -> str:
        return PurePosixPath(self.name).name


def _hidden(name: str) -> bool:
    """Files a desktop leaves beside the data: ``__MACOSX/``, dot files, Thumbs.db."""
    parts = PurePosixPath(name).parts
    return any(p.startswith(".") and p not in (".zattrs", ".zarray", ".zgroup") for p in parts) \
        or "__MACOSX" in parts or parts[-1].lower() in ("thumbs.db", "desktop.ini")


class Bundle:
    """The members of a folder or a zip archive, read within a byte budget.

    Parameters
    ----------
    name : str
        Labels messages (the folder's or the archive's name).
    members : list of Member
        The files, hidden ones left out.
    limits : Limits
        ``max_bytes`` bounds the declared sizes reserved and the bytes actually read.
    """

    def __init__(self, name: str, members: list[Member], limits: Limits):
        self.name = name
        self.members = tuple(sorted(members, key=lambda m: m.name))
        self.limits = limits
        self.bytes_read = 0
        if len(self.members) > MAX_MEMBERS:
            raise VolumeTooLargeError(f"{name}: {len(self.members)} files, over the limit of {MAX_MEMBERS}")

    def reserve(self, members, what: str = "its files") -> None:
        """Refuse, before inflating any, members whose declared sizes pass what is left of the budget."""
        declared = sum(m.size for m in members)
        if declared > self.limits.max_bytes - self.bytes_read:
            raise VolumeTooLargeError(
                f"{self.name}: {what} hold {declared} bytes (uncompressed), over the limit of "
                f"{self.limits.max_bytes} bytes; refused before inflating any")

    def read(self, member: Member, max_bytes: int | None = None) -> bytes:
        """The bytes of one member; VolumeTooLargeError past its declared size or the budget."""
        cap = min(member.size, self.limits.max_bytes - self.bytes_read)
        if max_bytes is not None and member.size > max_bytes:
            raise VolumeTooLargeError(f"{self.name}: {member.name} is {member.size} bytes, over {max_bytes}")
        out = bytearray()
        try:
            with self._open(member) as fh:
                while len(out) <= cap:
                    chunk = fh.read(min(CHUNK_BYTES, cap + 1 - len(out)))
                    if not chunk:
                        break
                    out += chunk
        except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError) as exc:
            raise VolumeFormatError(f"{self.name}: cannot read {member.name}: {exc}") from exc
        except OSError as exc:
            raise VolumeFormatError(f"{self.name}: cannot read {member.name}: {exc.strerror or exc}") from exc
        if len(out) > cap:
            raise VolumeTooLargeError(
                f"{self.name}: {member.name} expands past its declared {member.size} bytes or the "
                f"limit of {self.limits.max_bytes} bytes; refused before inflating the rest")
        self.bytes_read += len(out)
        return bytes(out)

    def _open(self, member: Member) -> BinaryIO:
        raise NotImplementedError

    def close(self) -> None:
        """Release the archive (a folder holds nothing open)."""


class FolderBundle(Bundle):
    """Every regular file under a folder (recursively, symbolic links to folders not followed)."""

    def __init__(self, root: Path, limits: Limits):
        self.root = Path(root)
        members = []
        for dirpath, _dirs, files in os.walk(self.root):
            for f in files:
                full = Path(dirpath) / f
                rel = full.relative_to(self.root).as_posix()
                if not _hidden(rel) and full.is_file():
                    members.append(Member(rel, full.stat().st_size))
            if len(members) > MAX_MEMBERS:
                break
        super().__init__(self.root.name, members, limits)

    def _open(self, member: Member) -> BinaryIO:
        return open(self.root / member.name, "rb")


class ZipBundle(Bundle):
    """The files of a zip archive, read in place (nothing is extracted to disk)."""

    def __init__(self, fh: BinaryIO | str | os.PathLike, name: str, limits: Limits):
        try:
            self.zip = zipfile.ZipFile(fh)
            infos = self.zip.infolist()
        except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError) as exc:
            raise VolumeFormatError(f"{name}: not a readable zip archive: {exc}") from exc
        self._infos = {i.filename: i for i in infos if not i.is_dir()}
        members = [Member(n, int(i.file_size)) for n, i in self._infos.items() if not _hidden(n)]
        super().__init__(name, members, limits)

    def _open(self, member: Member) -> BinaryIO:
        return self.zip.open(self._infos[member.name])

    def close(self) -> None:
        self.zip.close()


def is_zip(head: bytes) -> bool:
    """Whether the first bytes are a zip archive's (a local file header or an empty archive)."""
    return head.startswith((b"PK\x03\x04", b"PK\x05\x06"))


def peek(bundle: Bundle, member: Member, nbytes: int) -> bytes:
    """The first bytes of a member without charging the budget (to tell a format)."""
    try:
        with bundle._open(member) as fh:
            return fh.read(nbytes)
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError, OSError):
        return b""



_ZARR_METADATA = ("zarr.json", ".zattrs", ".zgroup", ".zarray")
_TIFF_SUFFIXES = (".tif", ".tiff")
TIFF_MAGIC = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")


def bundle_format(bundle: Bundle) -> str:
    """What a folder or an archive holds: 'omezarr', 'dicom' or 'tiff' (a stack of 2D slices).

    Raises
    ------
    UnknownFormatError
        None of them; the message says what the files look like.
    """
    names = [m.base.lower() for m in bundle.members]
    if any(n in _ZARR_METADATA for n in names):
        return "omezarr"
    for m in bundle.members[:64]:  # a DICOM series may have extensionless files: look inside
        head = peek(bundle, m, 132)
        if m.base.lower().endswith(".dcm") or head[128:132] == b"DICM":
            return "dicom"
        if head[:4] in TIFF_MAGIC:
            return "tiff"
    if any(n.endswith(_TIFF_SUFFIXES) for n in names):
        return "tiff"
    shown = ", ".join(m.name for m in bundle.members[:5]) or "no files"
    raise UnknownFormatError(
        f"{bundle.name}: neither a DICOM series, a folder of TIFF slices nor an OME-Zarr "
        f"({len(bundle.members)} files: {shown}{', ...' if len(bundle.members) > 5 else ''})")
