"""MetaImage (ITK's .mha / .mhd): a text header of ``Key = value`` lines, then the samples.

Placement: MetaImage, like all of ITK, is in LPS+ mm; row a of TransformMatrix is the world
direction of voxel axis a, ElementSpacing its step and Offset the world position of the first
voxel. That transform is taken to RAS+ and to the closest canonical orientation exactly as DICOM,
NIfTI and NRRD are (`medical.to_canonical`).

Read: 3 dimensions (a 4th of length 1 is dropped), one channel, binary samples, raw or zlib
(CompressedData) with the data in the same file (``ElementDataFile = LOCAL``, the .mha form), or
for a .mhd header read from a path, one data file beside it. Lists and patterns of slice files
and ASCII samples are refused.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import BinaryIO

import numpy as np

from illumgrid.worker.formats.checks import (
    Limits,
    VolumeFormatError,
    VolumeShapeError,
    VolumeSizeMismatchError,
    VolumeSpacingError,
    VolumeTooLargeError,
    check_declared,
    inflate,
    read_exact,
    squeeze_trailing,
)
from illumgrid.worker.formats.medical import to_canonical

MAGIC = (b"ObjectType", b"NDims")
"""How a MetaImage header begins (ObjectType first, as ITK writes it, or NDims)."""
_MAX_HEADER_BYTES = 64 << 10
_LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
_TYPES = {"MET_UCHAR": "u1", "MET_CHAR": "i1", "MET_USHORT": "u2", "MET_SHORT": "i2",
          "MET_UINT": "u4", "MET_INT": "i4", "MET_ULONG_LONG": "u8", "MET_LONG_LONG": "i8",
          "MET_FLOAT": "f4", "MET_DOUBLE": "f8"}


def read_metaimage(fh: BinaryIO, name: str, limits: Limits, data_dir: Path | None = None):
    """A MetaImage as (values_zyx, spacing_xyz, origin_xyz) in RAS+.

    Parameters
    ----------
    data_dir : Path, optional
        Folder of a .mhd header, where its ElementDataFile is looked for; None (the default, and
        over HTTP) reads only headers with ``ElementDataFile = LOCAL``.

    Raises
    ------
    VolumeFormatError, VolumeShapeError, VolumeSpacingError, VolumeSizeMismatchError,
    VolumeTooLargeError
    """
    fields = _header(fh, name)
    ndims = _numbers(fields, "NDims", name, int, 1)[0]
    dims = squeeze_trailing(_numbers(fields, "DimSize", name, int, ndims))
    if int(fields.get("ElementNumberOfChannels", "1")) != 1:
        raise VolumeShapeError(f"{name}: {fields['ElementNumberOfChannels']} channels per voxel; "
                               "expected one")
    kind = fields.get("ElementType", "").upper()
    if kind not in _TYPES:
        raise VolumeFormatError(f"{name}: MetaImage ElementType {kind or '(none)'!r} is not one of "
                                + ", ".join(_TYPES))
    msb = fields.get("BinaryDataByteOrderMSB", fields.get("ElementByteOrderMSB", "False")).lower() == "true"
    dtype = np.dtype(_TYPES[kind]).newbyteorder(">" if msb else "<")
    nbytes = check_declared(dims, dtype, name, limits)
    if fields.get("BinaryData", "True").lower() != "true":
        raise VolumeFormatError(f"{name}: ASCII MetaImage samples are not read; save them binary")
    data = _samples(fh, fields, name, limits, nbytes, data_dir)
    values_xyz = np.frombuffer(data, dtype=dtype).reshape(dims[::-1]).transpose(2, 1, 0)
    spacing = _numbers(fields, ("ElementSpacing", "ElementSize"), name, float, ndims, default=1.0)[:3]
    origin = _numbers(fields, ("Offset", "Origin", "Position"), name, float, ndims, default=0.0)[:3]
    matrix = _numbers(fields, ("TransformMatrix", "Rotation", "Orientation"), name, float, ndims * ndims,
                      default=None)
    directions = np.eye(3) if matrix is None else np.asarray(matrix).reshape(ndims, ndims)[:3, :3]
    affine = np.eye(4)
    affine[:3, :3] = directions.T * np.asarray(spacing)  # column a: voxel axis a's step in LPS
    affine[:3, 3] = origin
    return to_canonical(values_xyz, _LPS_TO_RAS @ affine, name)


def _header(fh: BinaryIO, name: str) -> dict[str, str]:
    """The header's fields up to and including ElementDataFile (which MetaImage puts last)."""
    fields: dict[str, str] = {}
    read = 0
    while "ElementDataFile" not in fields:
        line = fh.readline(_MAX_HEADER_BYTES)
        read += len(line)
        if not line or read > _MAX_HEADER_BYTES:
            raise VolumeFormatError(f"{name}: not a MetaImage header (no ElementDataFile line "
                                    f"within {_MAX_HEADER_BYTES} bytes)")
        key, sep, value = line.decode("latin-1").partition("=")
        if not sep:
            raise VolumeFormatError(f"{name}: not a MetaImage header line: {line[:60]!r}")
        fields[key.strip()] = value.strip()
    return fields


def _numbers(fields, keys, name: str, kind, count: int, default=...):
    keys = (keys,) if isinstance(keys, str) else keys
    key = next((k for k in keys if k in fields), None)
    if key is None:
        if default is ...:
            raise VolumeFormatError(f"{name}: the MetaImage header has no {keys[0]}")
        return None if default is None else [default] * count
    try:
        values = [kind(float(v)) if kind is int else kind(v) for v in fields[key].split()]
    except (ValueError, OverflowError):
        raise VolumeFormatError(f"{name}: MetaImage {key} {fields[key][:80]!r} is not numbers") from None
    if len(values) != count or not all(np.isfinite(values)):
        raise (VolumeShapeError if key in ("NDims", "DimSize") else VolumeSpacingError)(
            f"{name}: MetaImage {key} needs {count} finite values, got {fields[key][:80]!r}")
    if key == "NDims" and values[0] not in (3, 4):
        raise VolumeShapeError(f"{name}: not a 3D volume: MetaImage NDims = {values[0]}")
    return values


def _samples(fh: BinaryIO, fields, name: str, limits: Limits, nbytes: int, data_dir: Path | None) -> bytes:
    target = fields["ElementDataFile"]
    if target.upper() == "LOCAL":
        return _payload(fh, fields, name, limits, nbytes)
    if target.upper().startswith("LIST") or "%" in target:
        raise VolumeFormatError(f"{name}: MetaImage data in a list or pattern of files ({target!r}) is not read")
    if data_dir is None:
        raise VolumeFormatError(f"{name}: its samples are in a separate file {target!r}; send a .mha "
                                "(header and samples in one file) instead")
    try:
        with open(data_dir / target, "rb") as data_fh:
            return _payload(data_fh, fields, name, limits, nbytes)
    except OSError as exc:
        raise VolumeFormatError(f"{name}: cannot open its data file {target!r}: {exc.strerror or exc}") from exc


def _payload(fh: BinaryIO, fields, name: str, limits: Limits, nbytes: int) -> bytes:
    skip = int(fields.get("HeaderSize", "0") or 0)
    compressed = fields.get("CompressedData", "False").lower() == "true"
    if skip == -1 and not compressed:
        fh.seek(-nbytes, os.SEEK_END)
    elif skip > 0:
        fh.seek(skip, os.SEEK_CUR)
    if not compressed:
        data = read_exact(fh, nbytes, name, "MetaImage samples")
        if fh.read(1):
            raise VolumeSizeMismatchError(f"{name}: the MetaImage header declares {nbytes} bytes of "
                                          "samples, the file holds more")
        return data
    data, over = inflate(fh, "gzip", name, nbytes)  # zlib or gzip, told by its header
    if over:
        raise VolumeTooLargeError(f"{name}: the compressed samples expand past the {nbytes} bytes "
                                  "the header declares; refused before inflating the rest")
    if len(data) != nbytes:
        raise VolumeSizeMismatchError(f"{name}: truncated: the header declares {nbytes} bytes of "
                                      f"samples, the compressed data holds {len(data)}")
    return data
