"""Volumes in: read .npy, .nrrd, .nii / .nii.gz and raw bytes into a validated `Volume`.

Every reader ends in the same normal form (see docs/design.md): a C-order float32 array
``values[k, j, i]`` of shape (D, H, W) = (z, y, x), with ``spacing`` and ``origin`` in world xyz.
Files are checked before they are trusted: the sizes a header declares are checked against the
limits before any data is read, compressed data is inflated in bounded chunks and refused as
soon as it passes the byte limit, and the decoded values are checked (finite, not constant).

Medical formats are brought to one world frame, RAS+ in mm as in NIfTI (+x toward the
subject's right, +y anterior, +z superior): NRRD headers in LPS or LAS space are converted to it, and the
voxel axes are reordered and flipped to the closest canonical (RAS+) orientation, so that every
spacing is positive. What is left of an oblique affine (a rotation or shear after that
reordering) is dropped: each axis keeps only its step length as spacing, and the origin is the
world position of the first voxel.

The CLI and the HTTP service both use `read_volume` (uploads land on disk first), and the
service and workers share the canonical on-disk form of `save_normalised` / `load_normalised`.
"""
from __future__ import annotations

import bz2
import gzip
import io
import json
import os
import re
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from worker.files import write_atomic
from worker.volume import Volume

__all__ = [
    "DEFAULT_MAX_BYTES",
    "DEFAULT_MAX_VOXELS",
    "FORMATS",
    "RawLayout",
    "VolumeConstantError",
    "VolumeDtypeError",
    "VolumeError",
    "VolumeFormatError",
    "VolumeNonFiniteError",
    "VolumeShapeError",
    "VolumeSizeMismatchError",
    "VolumeSpacingError",
    "VolumeTooLargeError",
    "UnknownFormatError",
    "detect_format",
    "load_normalised",
    "raw_layout_from_name",
    "read_volume",
    "read_volume_bytes",
    "save_normalised",
    "validate_volume",
    "write_volume",
]

DEFAULT_MAX_VOXELS = 512**3
"""Largest volume accepted by default: 512^3 samples."""
DEFAULT_MAX_BYTES = 512**3 * 8
"""Largest decoded data accepted by default, in bytes (512^3 float64 samples: 1 GiB)."""

FORMATS = ("npy", "nrrd", "nifti", "raw")
"""Format names accepted by ``fmt=``."""
_FORMAT_ALIASES = {"nii": "nifti", "nii.gz": "nifti", "nifti1": "nifti", "nifti2": "nifti", "bin": "raw"}

_CHUNK = 1 << 20  # inflate in 1 MiB steps so a bomb is stopped within a chunk of the limit
_RAW_DTYPES = ("uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
               "float16", "float32", "float64")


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


# ---------------------------------------------------------------------------------------------
# Raw layout
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RawLayout:
    """How the samples of a headerless raw file are laid out.

    The file holds ``nx * ny * nz`` samples with x varying fastest, then y, then z (the C-order
    (z, y, x) array), after ``header_bytes`` bytes that are skipped.

    Attributes
    ----------
    shape_xyz : tuple of 3 ints
        Sample counts (nx, ny, nz) along x, y, z -- **xyz order**, as ``Volume.shape_xyz``.
    dtype : str
        Sample type: one of uint8 int8 uint16 int16 uint32 int32 uint64 int64 float16 float32
        float64.
    byte_order : {'little', 'big'}
        Byte order of multi-byte samples.
    spacing : tuple of 3 floats
        Distance between samples along x, y, z, in world units.
    origin : tuple of 3 floats
        World position (x, y, z) of the first sample.
    header_bytes : int
        Bytes to skip at the start of the file.
    """

    shape_xyz: tuple[int, int, int]
    dtype: str = "uint8"
    byte_order: str = "little"
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    header_bytes: int = 0

    def __post_init__(self):
        if len(self.shape_xyz) != 3:
            raise VolumeShapeError(f"raw layout needs 3 sizes (nx, ny, nz), got {self.shape_xyz!r}")
        object.__setattr__(self, "shape_xyz", tuple(int(n) for n in self.shape_xyz))
        if str(self.dtype) not in _RAW_DTYPES:
            raise VolumeDtypeError(
                f"raw dtype {self.dtype!r} is not one of {', '.join(_RAW_DTYPES)}")
        if self.byte_order not in ("little", "big"):
            raise VolumeFormatError(f"raw byte_order must be 'little' or 'big', got {self.byte_order!r}")
        if int(self.header_bytes) < 0:
            raise VolumeFormatError(f"raw header_bytes must be >= 0, got {self.header_bytes}")

    @property
    def numpy_dtype(self) -> np.dtype:
        """The numpy dtype with its byte order."""
        return np.dtype(str(self.dtype)).newbyteorder("<" if self.byte_order == "little" else ">")


_RAW_NAME = re.compile(r"(\d+)x(\d+)x(\d+)_(u?int(?:8|16|32|64)|float(?:16|32|64))", re.IGNORECASE)


def raw_layout_from_name(name: str | os.PathLike) -> RawLayout | None:
    """Layout from a file name in the common ``name_NXxNYxNZ_dtype.raw`` pattern, or None.

    The sizes are taken in xyz order (x fastest), little-endian, spacing 1, origin 0; this is
    how the Open SciVis collection names its files (e.g. ``skull_256x256x256_uint8.raw``).
    """
    m = _RAW_NAME.search(Path(name).name)
    if m is None:
        return None
    nx, ny, nz, dtype = m.groups()
    return RawLayout(shape_xyz=(int(nx), int(ny), int(nz)), dtype=dtype.lower())


# ---------------------------------------------------------------------------------------------
# Public readers
# ---------------------------------------------------------------------------------------------
def detect_format(path: str | os.PathLike, head: bytes | None = None) -> str:
    """Format name (one of `FORMATS`) from the file name, else from the first bytes.

    Parameters
    ----------
    path : path-like
        File name; its suffix decides (.npy, .nrrd, .nii, .nii.gz, .raw).
    head : bytes, optional
        The first bytes of the file (at least 348), used when the suffix says nothing.

    Raises
    ------
    UnknownFormatError
        Neither the suffix nor the content is recognised.
    """
    name = Path(path).name.lower()
    if name.endswith(".npy"):
        return "npy"
    if name.endswith(".nrrd"):
        return "nrrd"
    if name.endswith(".nhdr"):
        raise VolumeFormatError(
            f"{Path(path).name}: detached NRRD headers (.nhdr) are not supported; "
            "save the volume as a single .nrrd file")
    if name.endswith((".nii", ".nii.gz")):
        return "nifti"
    if name.endswith(".raw"):
        return "raw"
    if head is not None:
        sniffed = _sniff(head)
        if sniffed is not None:
            return sniffed
    raise UnknownFormatError(
        f"{Path(path).name}: unknown volume format; expected .npy, .nrrd, .nii, .nii.gz or .raw "
        "(or pass fmt= one of " + ", ".join(FORMATS) + ")")


def read_volume(
    path: str | os.PathLike,
    *,
    fmt: str | None = None,
    raw: RawLayout | None = None,
    spacing: tuple[float, float, float] | None = None,
    origin: tuple[float, float, float] | None = None,
    max_voxels: int = DEFAULT_MAX_VOXELS,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> Volume:
    """Read a volume file into a validated `Volume` (C-order (z, y, x) float32, world xyz).

    Parameters
    ----------
    path : path-like
        The file: ``.npy``, ``.nrrd`` (raw, gzip, bzip2 or ascii encoding, attached data),
        ``.nii`` / ``.nii.gz`` (NIfTI-1 or -2), or raw samples.
    fmt : {'npy', 'nrrd', 'nifti', 'raw'}, optional
        Format; by default from the file name (or its first bytes). ``raw=`` implies 'raw'.
    raw : RawLayout, optional
        Layout of a raw file; by default parsed from a ``name_NXxNYxNZ_dtype.raw`` file name.
    spacing : 3 floats, optional
        Sample spacing (sx, sy, sz) in world units; overrides what the file says (.npy files say
        nothing: 1, 1, 1).
    origin : 3 floats, optional
        World position (x, y, z) of sample [0, 0, 0]; overrides the file (default 0, 0, 0).
    max_voxels : int
        Largest accepted sample count.
    max_bytes : int
        Largest accepted decoded data size in bytes, checked on the declared size before reading
        and while inflating compressed data.

    Returns
    -------
    Volume

    Raises
    ------
    VolumeError
        One of its subclasses, with a message that names the problem.
    """
    path = Path(path)
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise VolumeFormatError(f"{path.name}: cannot open: {exc.strerror or exc}") from exc
    with fh:
        head = fh.read(544)
        fh.seek(0)
        if fmt is None:
            fmt = "raw" if raw is not None else detect_format(path, head)
        if fmt == "raw" and raw is None:
            raw = raw_layout_from_name(path)
        return _read_stream(fh, fmt, name=path.name, raw=raw, spacing=spacing, origin=origin,
                            max_voxels=max_voxels, max_bytes=max_bytes)


def read_volume_bytes(
    data: bytes,
    fmt: str,
    *,
    raw: RawLayout | None = None,
    spacing: tuple[float, float, float] | None = None,
    origin: tuple[float, float, float] | None = None,
    max_voxels: int = DEFAULT_MAX_VOXELS,
    max_bytes: int = DEFAULT_MAX_BYTES,
    name: str = "<bytes>",
) -> Volume:
    """Read a volume from the bytes of a file; the parameters are those of `read_volume`.

    ``fmt`` is required (there is no file name to tell it); ``name`` only labels messages.
    """
    return _read_stream(io.BytesIO(data), fmt, name=name, raw=raw, spacing=spacing,
                        origin=origin, max_voxels=max_voxels, max_bytes=max_bytes)


def validate_volume(
    values: np.ndarray,
    spacing=(1.0, 1.0, 1.0),
    origin=(0.0, 0.0, 0.0),
    *,
    max_voxels: int = DEFAULT_MAX_VOXELS,
    name: str = "volume",
) -> Volume:
    """Check a C-order (z, y, x) array with its world xyz spacing and origin; make a `Volume`.

    Boolean arrays are accepted as 0 / 1 masks; other non-real types are refused.

    Raises
    ------
    VolumeShapeError, VolumeTooLargeError, VolumeDtypeError, VolumeNonFiniteError,
    VolumeConstantError, VolumeSpacingError
    """
    values = np.asarray(values)
    _check_dtype(values.dtype, name)
    _check_shape(values.shape[::-1], name, max_voxels, axes="xyz")  # report sizes as x, y, z
    spacing = _check_vector(spacing, "spacing", name, positive=True)
    origin = _check_vector(origin, "origin", name, positive=False)
    _check_finite(values, name, "")
    with np.errstate(over="ignore"):  # overflow is reported just below
        as32 = values.astype(np.float32)
    if values.dtype.kind == "f" and values.dtype.itemsize > 4:
        _check_finite(as32, name, " after conversion to float32 (values beyond +-3.4e38)")
    lo, hi = float(as32.min()), float(as32.max())
    if lo == hi:
        raise VolumeConstantError(
            f"{name}: every voxel has the value {lo:g}; a constant volume has no level set to bake")
    return Volume(values=as32, spacing=spacing, origin=origin)


def write_volume(volume: Volume, path: str | os.PathLike) -> Path:
    """Write a volume as .nrrd, .nii / .nii.gz (spacing and origin kept) or .npy (values only).

    NRRD is written in RAS space (gzip); NIfTI with a diagonal affine; both read back with
    `read_volume` to the same values, spacing and origin. A ``.npy`` keeps only the values.

    Raises
    ------
    UnknownFormatError
        Any other suffix.
    """
    path = Path(path)
    fmt = detect_format(path)
    values_xyz = volume.values.transpose(2, 1, 0)
    if fmt == "npy":
        np.save(path, volume.values)
    elif fmt == "nrrd":
        import nrrd

        nrrd.write(str(path), values_xyz, {
            "space": "right-anterior-superior", "space directions": np.diag(volume.spacing),
            "space origin": np.asarray(volume.origin), "encoding": "gzip"}, index_order="F")
    elif fmt == "nifti":
        import nibabel as nib

        affine = np.eye(4)
        affine[:3, :3] = np.diag(volume.spacing)
        affine[:3, 3] = volume.origin
        img = nib.Nifti1Image(np.asfortranarray(values_xyz), affine)
        img.header.set_xyzt_units("mm")
        nib.save(img, str(path))
    else:
        raise UnknownFormatError(f"{path.name}: volumes are written as .nrrd, .nii, .nii.gz or .npy")
    return path


# ---------------------------------------------------------------------------------------------
# Canonical on-disk form
# ---------------------------------------------------------------------------------------------
def save_normalised(volume: Volume, path: str | os.PathLike) -> Path:
    """Write a volume in the canonical form the service and workers share, atomically.

    One uncompressed ``.npz`` holding ``values`` (float32, C-order (z, y, x)), ``spacing`` and
    ``origin`` (float64, world xyz) and ``meta`` (a JSON string: shape_xyz, content_hash),
    written with `write_atomic`, so a reader sees either the old file or the whole new one.

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = json.dumps({"format": "illumgrid-volume", "version": 1,
                       "shape_xyz": list(volume.shape_xyz), "content_hash": volume.content_hash()})

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:  # a file object: np.savez would add ".npz" to another name
            np.savez(fh, values=volume.values, spacing=np.asarray(volume.spacing, np.float64),
                     origin=np.asarray(volume.origin, np.float64), meta=np.asarray(meta))

    return write_atomic(path, write, fsync=True)


def load_normalised(path: str | os.PathLike) -> Volume:
    """Read a volume written by `save_normalised`.

    Raises
    ------
    VolumeFormatError
        The file is missing, not an ``.npz`` of that form, or its arrays are malformed.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            values, spacing, origin = z["values"], z["spacing"], z["origin"]
    except (OSError, ValueError, KeyError, zlib.error, EOFError) as exc:
        raise VolumeFormatError(f"{path.name}: not a normalised volume file: {exc}") from exc
    if values.dtype != np.float32 or values.ndim != 3 or spacing.shape != (3,) or origin.shape != (3,):
        raise VolumeFormatError(
            f"{path.name}: not a normalised volume file: values {values.dtype} {values.shape}, "
            f"spacing {spacing.shape}, origin {origin.shape}")
    return Volume(values=values, spacing=tuple(spacing), origin=tuple(origin))


# ---------------------------------------------------------------------------------------------
# Dispatch
# ---------------------------------------------------------------------------------------------
def _read_stream(fh: BinaryIO, fmt: str, *, name, raw, spacing, origin, max_voxels, max_bytes) -> Volume:
    readers = {"npy": _read_npy, "nrrd": _read_nrrd, "nifti": _read_nifti, "raw": _read_raw}
    fmt = _FORMAT_ALIASES.get(str(fmt).lower().lstrip("."), str(fmt).lower().lstrip("."))
    if fmt not in readers:
        raise UnknownFormatError(f"{name}: unknown volume format {fmt!r}; expected one of "
                                 + ", ".join(FORMATS))
    limits = _Limits(max_voxels=int(max_voxels), max_bytes=int(max_bytes))
    if fmt == "raw" and raw is None:
        raise VolumeFormatError(
            f"{name}: a raw file needs its layout (RawLayout: shape_xyz, dtype, byte order); "
            "none given and the name is not of the form name_NXxNYxNZ_dtype.raw")
    try:
        if fmt == "raw":
            values_zyx, file_spacing, file_origin = _read_raw(fh, name, limits, raw)
        else:
            values_zyx, file_spacing, file_origin = readers[fmt](fh, name, limits)
    except (VolumeError, MemoryError):
        raise
    except Exception as exc:  # last net: a library's own exception never escapes as is
        raise VolumeFormatError(f"{name}: unreadable {fmt} file: {type(exc).__name__}: {exc}") from exc
    return validate_volume(
        values_zyx,
        spacing if spacing is not None else file_spacing,
        origin if origin is not None else file_origin,
        max_voxels=max_voxels, name=name)


@dataclass(frozen=True)
class _Limits:
    max_voxels: int
    max_bytes: int


def _sniff(head: bytes) -> str | None:
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head.startswith(b"NRRD"):
        return "nrrd"
    if head.startswith(b"\x1f\x8b"):
        return "nifti"  # the only gzip-wrapped format we read
    if len(head) >= 348 and head[344:348] in (b"n+1\x00", b"ni1\x00"):
        return "nifti"
    if len(head) >= 8 and head[4:8] in (b"n+2\x00", b"ni2\x00"):
        return "nifti"
    return None


# ---------------------------------------------------------------------------------------------
# Checks shared by the readers
# ---------------------------------------------------------------------------------------------
def _squeeze_trailing(shape: tuple[int, ...]) -> tuple[int, ...]:
    """Drop length-1 axes after the third (a 4D NIfTI with one time point is a 3D volume)."""
    shape = tuple(int(n) for n in shape)
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    return shape


def _check_shape(shape, name: str, max_voxels: int, axes: str = "xyz") -> None:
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


def _check_declared(shape_xyz, dtype: np.dtype, name: str, limits: _Limits) -> int:
    """Check a header's declared xyz shape and type before reading; return its data bytes."""
    _check_dtype(dtype, name)
    _check_shape(shape_xyz, name, limits.max_voxels)
    nbytes = int(np.prod(np.asarray(shape_xyz, dtype=np.int64))) * dtype.itemsize
    if nbytes > limits.max_bytes:
        raise VolumeTooLargeError(
            f"{name}: the data is {nbytes} bytes, over the limit of {limits.max_bytes} bytes")
    return nbytes


def _check_dtype(dtype: np.dtype, name: str) -> None:
    if dtype.kind not in "biuf" or dtype.fields is not None or dtype.subdtype is not None:
        raise VolumeDtypeError(
            f"{name}: samples of type {dtype} are not real numbers; expected integer, float "
            "or bool samples")


def _check_vector(vec, what: str, name: str, *, positive: bool) -> tuple[float, float, float]:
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


def _check_finite(values: np.ndarray, name: str, when: str) -> None:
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
def _read_exact(fh: BinaryIO, nbytes: int, name: str, what: str) -> bytes:
    data = fh.read(nbytes)
    if len(data) < nbytes:
        raise VolumeSizeMismatchError(
            f"{name}: truncated: the header declares {nbytes} bytes of {what}, the file holds "
            f"only {len(data)}")
    return data


def _inflate(fh: BinaryIO, encoding: str, name: str, limit: int) -> tuple[bytes, bool]:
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
                    pending = fh.read(_CHUNK)
                    if not pending:
                        break
                out += decomp.decompress(pending, _CHUNK)  # max_length bounds each step
                pending = decomp.unconsumed_tail
            else:
                chunk = fh.read(_CHUNK) if decomp.needs_input else b""
                if decomp.needs_input and not chunk:
                    break
                out += decomp.decompress(chunk, _CHUNK)
    except (zlib.error, OSError, EOFError, ValueError) as exc:
        raise VolumeFormatError(f"{name}: corrupt {encoding} data: {exc}") from exc
    if len(out) > limit:
        return bytes(out[: limit + 1]), True
    if not decomp.eof:
        raise VolumeSizeMismatchError(f"{name}: truncated {encoding} data: the stream ends early")
    return bytes(out), False


# ---------------------------------------------------------------------------------------------
# Orientation (NIfTI and NRRD)
# ---------------------------------------------------------------------------------------------
def _to_canonical(values_xyz: np.ndarray, affine: np.ndarray, name: str):
    """Reorder / flip xyz-indexed samples to RAS+; return (values_zyx, spacing_xyz, origin_xyz).

    ``affine`` (4, 4) maps voxel indices (i, j, k) to world RAS+ mm. Whatever rotation or shear
    is left after the reordering is dropped (oblique volumes become axis-aligned).
    """
    from nibabel import orientations

    if not np.all(np.isfinite(affine)):
        raise VolumeSpacingError(f"{name}: the voxel-to-world transform is not finite: {affine[:3].tolist()}")
    if abs(np.linalg.det(affine[:3, :3])) == 0:
        raise VolumeSpacingError(
            f"{name}: the voxel-to-world transform is singular (an axis has zero spacing): "
            f"{affine[:3, :3].tolist()}")
    ornt = orientations.io_orientation(affine)
    values = orientations.apply_orientation(values_xyz, ornt)
    canonical = affine @ orientations.inv_ornt_aff(ornt, values_xyz.shape)
    spacing = np.linalg.norm(canonical[:3, :3], axis=0)
    origin = canonical[:3, 3]
    return np.ascontiguousarray(values.transpose(2, 1, 0)), tuple(spacing), tuple(origin)


# ---------------------------------------------------------------------------------------------
# The formats
# ---------------------------------------------------------------------------------------------
def _read_npy(fh: BinaryIO, name: str, limits: _Limits):
    from numpy.lib import format as npformat

    try:
        version = npformat.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = npformat.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, fortran, dtype = npformat.read_array_header_2_0(fh)
        else:
            shape, fortran, dtype = npformat._read_array_header(fh, version)
    except Exception as exc:  # a corrupt header can fail anywhere in numpy's parser
        raise VolumeFormatError(f"{name}: not a readable .npy file: {exc}") from exc
    if dtype.hasobject:
        raise VolumeDtypeError(f"{name}: samples of type {dtype} hold Python objects; "
                               "expected integer, float or bool samples")
    shape = _squeeze_trailing(shape)
    nbytes = _check_declared(shape[::-1], dtype, name, limits)  # a C-order array is (z, y, x)
    data = _read_exact(fh, nbytes, name, "samples")
    values = np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C")
    return values, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0)


def _read_raw(fh: BinaryIO, name: str, limits: _Limits, layout: RawLayout):
    dtype = layout.numpy_dtype
    nbytes = _check_declared(layout.shape_xyz, dtype, name, limits)
    size = fh.seek(0, os.SEEK_END)
    expected = int(layout.header_bytes) + nbytes
    if size != expected:
        raise VolumeSizeMismatchError(
            f"{name}: raw layout {layout.shape_xyz[0]}x{layout.shape_xyz[1]}x{layout.shape_xyz[2]} "
            f"{layout.dtype} needs {expected} bytes ({layout.header_bytes} header + {nbytes} "
            f"data), the file has {size}" + (" (truncated)" if size < expected else ""))
    fh.seek(int(layout.header_bytes))
    data = _read_exact(fh, nbytes, name, "samples")
    nx, ny, nz = layout.shape_xyz
    values = np.frombuffer(data, dtype=dtype).reshape(nz, ny, nx)
    return values, layout.spacing, layout.origin


# NRRD spaces and the diagonal that takes them to RAS+
_NRRD_SPACE_TO_RAS = {
    "right-anterior-superior": (1, 1, 1), "ras": (1, 1, 1),
    "left-anterior-superior": (-1, 1, 1), "las": (-1, 1, 1),
    "left-posterior-superior": (-1, -1, 1), "lps": (-1, -1, 1),
    "scanner-xyz": (1, 1, 1), "3d-right-handed": (1, 1, 1),
}
_NRRD_ENCODINGS = {"raw": "raw", "gzip": "gzip", "gz": "gzip", "bzip2": "bzip2", "bz2": "bzip2",
                   "ascii": "ascii", "txt": "ascii", "text": "ascii"}


def _read_nrrd(fh: BinaryIO, name: str, limits: _Limits):
    import nrrd
    from nrrd.reader import _determine_datatype

    try:
        header = nrrd.read_header(fh)
        dtype = _determine_datatype(header)
        sizes = tuple(int(n) for n in header["sizes"])
        encoding = header["encoding"].lower()
    except Exception as exc:  # pynrrd's parser raises many types on a corrupt header
        raise VolumeFormatError(f"{name}: not a readable NRRD header: {exc}") from exc
    if header.get("data file", header.get("datafile")) is not None:
        raise VolumeFormatError(
            f"{name}: detached NRRD data ('data file' field) is not supported; "
            "save the volume as a single .nrrd file")
    if encoding not in _NRRD_ENCODINGS:
        raise VolumeFormatError(f"{name}: unsupported NRRD encoding {header['encoding']!r}")
    encoding = _NRRD_ENCODINGS[encoding]
    if int(header.get("dimension", len(sizes))) != len(sizes):
        raise VolumeFormatError(
            f"{name}: NRRD header says dimension {header['dimension']}, sizes has {len(sizes)} entries")
    shape_xyz = _squeeze_trailing(sizes)
    nbytes = _check_declared(shape_xyz, dtype, name, limits)
    line_skip = int(header.get("line skip", header.get("lineskip", 0)))
    byte_skip = int(header.get("byte skip", header.get("byteskip", 0)))
    for n in range(max(line_skip, 0)):
        if not fh.readline():  # a huge line skip must end at the end of the file, not loop on
            raise VolumeSizeMismatchError(
                f"{name}: truncated: the NRRD header skips {line_skip} lines, the file has {n}")

    if encoding == "raw":
        if byte_skip == -1:
            fh.seek(-nbytes, os.SEEK_END)
        else:
            fh.seek(byte_skip, os.SEEK_CUR)
        data = _read_exact(fh, nbytes, name, "NRRD samples")
        if fh.read(1):
            raise VolumeSizeMismatchError(
                f"{name}: the NRRD header declares {nbytes} bytes of samples, the file holds more")
        flat = np.frombuffer(data, dtype=dtype)
    elif encoding in ("gzip", "bzip2"):
        skip = max(byte_skip, 0)
        # data past the declared size is an error too, so inflate no further than that
        wanted = nbytes + skip if byte_skip != -1 else limits.max_bytes
        data, over = _inflate(fh, encoding, name, min(wanted, limits.max_bytes))
        if over and wanted >= limits.max_bytes:
            raise VolumeTooLargeError(
                f"{name}: {encoding} data expands past the limit of {limits.max_bytes} bytes; "
                "refused before inflating the rest")
        if over:
            raise VolumeSizeMismatchError(
                f"{name}: the {encoding} data holds more than the {nbytes} bytes of samples the "
                "NRRD header declares; refused before inflating the rest")
        data = data[-nbytes:] if byte_skip == -1 and len(data) >= nbytes else data[skip:]
        if len(data) != nbytes:
            raise VolumeSizeMismatchError(
                f"{name}: truncated: the NRRD header declares {nbytes} bytes of samples, the "
                f"{encoding} data holds {len(data)}")
        flat = np.frombuffer(data, dtype=dtype)
    else:
        text = fh.read(max(limits.max_bytes, 64 * nbytes // dtype.itemsize))
        try:
            flat = np.array(text.split(), dtype=np.float64).astype(dtype.newbyteorder("="))
        except ValueError as exc:
            raise VolumeFormatError(f"{name}: unreadable NRRD ascii samples: {exc}") from exc
        count = int(np.prod(shape_xyz))
        if flat.size != count:
            raise VolumeSizeMismatchError(
                f"{name}: the NRRD header declares {count} samples, the ascii data holds {flat.size}")
    values_xyz = flat.reshape(shape_xyz[::-1]).transpose(2, 1, 0)  # x varies fastest in the file
    return _to_canonical(values_xyz, _nrrd_affine(header, name), name)


def _nrrd_affine(header, name: str) -> np.ndarray:
    """Voxel (i, j, k) -> world RAS+ transform from a NRRD header's space fields."""
    affine = np.eye(4)
    if "space directions" in header:
        dirs = np.asarray(header["space directions"], dtype=np.float64)
        spatial = dirs[~np.all(np.isnan(dirs), axis=1)] if dirs.ndim == 2 else dirs
        if spatial.shape != (3, 3):
            raise VolumeFormatError(
                f"{name}: NRRD 'space directions' needs 3 vectors of 3 for a 3D volume, "
                f"got {dirs.tolist()}")
        if not np.all(np.isfinite(spatial)):
            raise VolumeSpacingError(f"{name}: NRRD 'space directions' {dirs.tolist()} must be finite")
        affine[:3, :3] = spatial.T  # column a is the world step of voxel axis a
    elif "spacings" in header:
        sp = np.asarray(header["spacings"], dtype=np.float64)[:3]
        if sp.shape != (3,) or not np.all(np.isfinite(sp) & (sp > 0)):
            raise VolumeSpacingError(
                f"{name}: NRRD 'spacings' {np.asarray(header['spacings']).tolist()} must be 3 "
                "finite, positive numbers")
        affine[:3, :3] = np.diag(sp)
    if "space origin" in header:
        o = np.asarray(header["space origin"], dtype=np.float64)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise VolumeFormatError(f"{name}: NRRD 'space origin' needs 3 finite values, got {o.tolist()}")
        affine[:3, 3] = o
    space = str(header.get("space", "right-anterior-superior")).lower()
    if space not in _NRRD_SPACE_TO_RAS:
        raise VolumeFormatError(f"{name}: unsupported NRRD space {header.get('space')!r}")
    return np.diag(_NRRD_SPACE_TO_RAS[space] + (1,)) @ affine


def _read_nifti(fh: BinaryIO, name: str, limits: _Limits):
    import nibabel as nib

    start = fh.read(2)
    fh.seek(0)
    # GzipFile.read(n) inflates only as far as n: no more than the declared size is ever inflated
    src = gzip.GzipFile(fileobj=fh, mode="rb") if start == b"\x1f\x8b" else fh

    def reader(n: int) -> bytes:
        try:
            return src.read(n)
        except (gzip.BadGzipFile, zlib.error, OSError) as exc:
            raise VolumeFormatError(f"{name}: corrupt gzip data: {exc}") from exc
        except EOFError as exc:
            raise VolumeSizeMismatchError(f"{name}: truncated gzip data: the stream ends early") from exc

    head = reader(540)
    if len(head) < 348:
        raise VolumeSizeMismatchError(f"{name}: truncated: {len(head)} bytes, a NIfTI header needs 348")
    sizeof = int.from_bytes(head[:4], "little")
    if sizeof not in (348, 540):
        sizeof = int.from_bytes(head[:4], "big")
    klass = {348: nib.Nifti1Image, 540: nib.Nifti2Image}.get(sizeof)
    if klass is None:
        raise VolumeFormatError(f"{name}: not a NIfTI file (header size field {sizeof}, expected 348 or 540)")
    magic = head[344:348] if sizeof == 348 else head[4:8]
    if magic not in (b"n+1\x00", b"n+2\x00"):
        pair = magic in (b"ni1\x00", b"ni2\x00")
        raise VolumeFormatError(
            f"{name}: " + ("a NIfTI header of a .hdr/.img pair; save it as a single .nii file"
                           if pair else f"not a NIfTI file (magic {magic!r})"))
    try:
        # check=False: nibabel would log and 'fix' bad fields; the checks below refuse them
        hdr = klass.header_class.from_fileobj(io.BytesIO(head[:sizeof]), check=False)
        shape = hdr.get_data_shape()
        dtype = hdr.get_data_dtype()
        offset = int(hdr.get_data_offset())
    except Exception as exc:  # nibabel raises many types on a corrupt header
        raise VolumeFormatError(f"{name}: not a readable NIfTI header: {exc}") from exc
    shape = _squeeze_trailing(shape)
    nbytes = _check_declared(shape, dtype, name, limits)
    needed = max(offset, sizeof + 4) + nbytes
    if needed - nbytes > limits.max_bytes:  # extensions alone past the limit
        raise VolumeTooLargeError(f"{name}: the NIfTI header claims {offset} bytes before the data")
    body = head + reader(needed - len(head))
    if len(body) < needed:
        raise VolumeSizeMismatchError(
            f"{name}: truncated: the NIfTI header declares {nbytes} bytes of samples after "
            f"{offset} header bytes, the file holds {max(len(body) - offset, 0)}")
    try:
        img = klass.from_bytes(body)
        values_xyz = np.asanyarray(img.dataobj).reshape(shape)
        affine = np.asarray(img.affine, dtype=np.float64)
        if int(hdr["sform_code"]) == 0 and int(hdr["qform_code"]) == 0:
            # NIfTI "method 1": voxel axes scaled by pixdim, no flip (nibabel would flip x here)
            affine = np.diag([*(float(z) for z in hdr.get_zooms()[:3]), 1.0])
    except Exception as exc:
        raise VolumeFormatError(f"{name}: unreadable NIfTI data: {exc}") from exc
    return _to_canonical(values_xyz, affine, name)
