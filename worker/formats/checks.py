"""Errors, limits and the checks every volume reader shares: declared sizes against the limits,
dtypes, vectors, finite values, and reads bounded in bytes (exact reads, inflating in chunks)."""
from __future__ import annotations

import bz2
import zlib
from dataclasses import dataclass
from typing import BinaryIO

import numpy as np

DEFAULT_MAX_VOXELS = 512 * 512 * 1024
"""Largest volume accepted by default: 512 x 512 x 1024 samples (a clinical CT of 1024 slices)."""
DEFAULT_MAX_BYTES = DEFAULT_MAX_VOXELS * 8
"""Largest decoded data accepted by default, in bytes (that many float64 samples: 2 GiB)."""

CHUNK_BYTES = 1 << 20  # inflate in 1 MiB steps so a bomb is stopped within a chunk of the limit

LENGTH_UNITS_M = {"Å": 1e-10, "angstrom": 1e-10, "nm": 1e-9, "nanometer": 1e-9, "µm": 1e-6,
                  "um": 1e-6, "micron": 1e-6, "micrometer": 1e-6, "mm": 1e-3, "millimeter": 1e-3,
                  "cm": 1e-2, "centimeter": 1e-2, "m": 1.0, "meter": 1.0}
"""Length units of microscopy metadata (OME-XML, ImageJ, OME-Zarr) in metres."""


# ---------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------
class VolumeError(ValueError):
    """A volume that cannot be read or cannot be baked; the message names the problem."""


class VolumeFormatError(VolumeError):
    """The file is not a readable volume of its format (corrupt header, unsupported encoding)."""


class UnknownFormatError(VolumeFormatError):
    """Neither the file name, its content nor ``fmt`` names a supported format."""


class VolumeShapeError(VolumeError):
    """Not a 3D volume, or fewer than 2 samples along an axis."""


class VolumeSizeMismatchError(VolumeFormatError):
    """The header declares a different amount of data than the file holds (e.g. truncated)."""


class VolumeTooLargeError(VolumeError):
    """More voxels or more bytes than the limit (also raised while inflating compressed data)."""


class VolumeDtypeError(VolumeError):
    """A sample type that is not a real number (complex, object, structured, string)."""


class VolumeNonFiniteError(VolumeError):
    """NaN or infinite samples."""


class VolumeConstantError(VolumeError):
    """Every sample has the same value: there is no level set to bake."""


class VolumeSpacingError(VolumeError):
    """Spacing that is not finite and positive, or an origin that is not finite."""


@dataclass(frozen=True)
class Limits:
    max_voxels: int
    max_bytes: int


# ---------------------------------------------------------------------------------------------
# Checks shared by the readers
# ---------------------------------------------------------------------------------------------
def squeeze_trailing(shape: tuple[int, ...]) -> tuple[int, ...]:
    """Drop length-1 axes after the third (a 4D NIfTI with one time point is a 3D volume)."""
    shape = tuple(int(n) for n in shape)
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    return shape


def check_shape(shape, name: str, max_voxels: int, axes: str = "xyz") -> None:
    """Shape (in the order named by ``axes``) is 3D, >= 2 per axis, within the voxel limit."""
    if len(shape) != 3:
        raise VolumeShapeError(
            f"{name}: not a 3D volume: {len(shape)} dimensions, sizes {tuple(int(n) for n in shape)}")
    for axis, n in zip(axes, shape):
        if n < 2:
            raise VolumeShapeError(
                f"{name}: fewer than 2 voxels along {axis} (sizes {axes} = "
                f"{tuple(int(n) for n in shape)}); a level set needs at least 2 samples per axis")
    voxels = int(np.prod(np.asarray(shape, dtype=np.int64)))
    if voxels > max_voxels:
        raise VolumeTooLargeError(
            f"{name}: {voxels} voxels ({' x '.join(str(int(n)) for n in shape)}) is over the "
            f"limit of {max_voxels} voxels")


def check_declared(shape_xyz, dtype: np.dtype, name: str, limits: Limits) -> int:
    """Check a header's declared xyz shape and type before reading; return its data bytes."""
    check_dtype(dtype, name)
    check_shape(shape_xyz, name, limits.max_voxels)
    nbytes = int(np.prod(np.asarray(shape_xyz, dtype=np.int64))) * dtype.itemsize
    if nbytes > limits.max_bytes:
        raise VolumeTooLargeError(
            f"{name}: the data is {nbytes} bytes, over the limit of {limits.max_bytes} bytes")
    return nbytes


def check_dtype(dtype: np.dtype, name: str) -> None:
    if dtype.kind not in "biuf" or dtype.fields is not None or dtype.subdtype is not None:
        raise VolumeDtypeError(
            f"{name}: samples of type {dtype} are not real numbers; expected integer, float "
            "or bool samples")


def check_vector(vec, what: str, name: str, *, positive: bool) -> tuple[float, float, float]:
    try:
        v = np.asarray(vec, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise VolumeSpacingError(f"{name}: {what} {vec!r} is not 3 numbers") from exc
    if v.shape != (3,):
        raise VolumeSpacingError(f"{name}: {what} needs 3 values (x, y, z), got {v.size}")
    if not np.all(np.isfinite(v)) or (positive and not np.all(v > 0)):
        need = "finite and positive" if positive else "finite"
        raise VolumeSpacingError(f"{name}: {what} (x, y, z) = {tuple(v.tolist())} must be {need}")
    return tuple(float(x) for x in v)


def check_finite(values: np.ndarray, name: str, when: str) -> None:
    if values.dtype.kind != "f":
        return
    bad = ~np.isfinite(values)
    count = int(np.count_nonzero(bad))
    if count == 0:
        return
    first = np.unravel_index(int(np.argmax(bad.reshape(-1))), values.shape)
    n_nan = int(np.count_nonzero(np.isnan(values)))
    raise VolumeNonFiniteError(
        f"{name}: {count} voxels are not finite ({n_nan} NaN, {count - n_nan} Inf){when}; "
        f"the first at voxel (k, j, i) = {tuple(int(x) for x in first)}")


# ---------------------------------------------------------------------------------------------
# Bounded reading
# ---------------------------------------------------------------------------------------------
def read_exact(fh: BinaryIO, nbytes: int, name: str, what: str) -> bytes:
    data = fh.read(nbytes)
    if len(data) < nbytes:
        raise VolumeSizeMismatchError(
            f"{name}: truncated: the header declares {nbytes} bytes of {what}, the file holds "
            f"only {len(data)}")
    return data


def inflate(fh: BinaryIO, encoding: str, name: str, limit: int) -> tuple[bytes, bool]:
    """Inflate gzip / bzip2 data from ``fh`` in bounded steps, stopping past ``limit`` bytes.

    Returns the inflated bytes and whether the stream held more than ``limit`` (then only a
    little over ``limit`` bytes were ever inflated: a gzip bomb is stopped early).
    """
    decomp = zlib.decompressobj(zlib.MAX_WBITS | 32) if encoding == "gzip" else bz2.BZ2Decompressor()
    out = bytearray()
    pending = b""
    try:
        while not decomp.eof and len(out) <= limit:
            if encoding == "gzip":
                if not pending:
                    pending = fh.read(CHUNK_BYTES)
                    if not pending:
                        break
                out += decomp.decompress(pending, CHUNK_BYTES)  # max_length bounds each step
                pending = decomp.unconsumed_tail
            else:
                chunk = fh.read(CHUNK_BYTES) if decomp.needs_input else b""
                if decomp.needs_input and not chunk:
                    break
                out += decomp.decompress(chunk, CHUNK_BYTES)
    except (zlib.error, OSError, EOFError, ValueError) as exc:
        raise VolumeFormatError(f"{name}: corrupt {encoding} data: {exc}") from exc
    if len(out) > limit:
        return bytes(out[: limit + 1]), True
    if not decomp.eof:
        raise VolumeSizeMismatchError(f"{name}: truncated {encoding} data: the stream ends early")
    return bytes(out), False




def check_inflates_within(data: bytes, bound: int, name: str, what: str) -> None:
    """Refuse zlib or gzip `data` that inflates past `bound` bytes, inflating no further than that.

    Raises
    ------
    VolumeTooLargeError
        It expands past `bound` (a compression bomb); only about `bound` bytes were inflated.
    VolumeFormatError
        It is not zlib or gzip data.
    """
    decomp = zlib.decompressobj(zlib.MAX_WBITS | 32)
    out = 0
    pending = data
    try:
        while pending and out <= bound and not decomp.eof:
            out += len(decomp.decompress(pending, CHUNK_BYTES))
            pending = decomp.unconsumed_tail
    except zlib.error as exc:
        raise VolumeFormatError(f"{name}: corrupt compressed {what}: {exc}") from exc
    if out > bound:
        raise VolumeTooLargeError(f"{name}: compressed {what} expands past its {bound} bytes; "
                                  "refused before inflating the rest")
