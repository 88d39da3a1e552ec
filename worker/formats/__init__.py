"""Volumes in: read .npy, .nrrd, .nii / .nii.gz, raw bytes, DICOM series, TIFF stacks, OME-Zarr
and MetaImage into a validated `Volume`.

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
The readers live in `arrays` (.npy, raw), `medical` (NRRD, NIfTI), `dicom` (DICOM series), `tiff`
(TIFF stacks), `omezarr` (OME-Zarr) and `metaimage` (.mha / .mhd); `checks` holds the errors, limits and bounded reads they
share, `bundles` the many-file inputs (a folder, a .zip) read within one byte budget. How each
format is placed in the world frame: docs/formats.md.
"""
from __future__ import annotations

import io
import json
import os
import zlib
from pathlib import Path
from typing import BinaryIO

import numpy as np

from illumgrid.worker.formats.arrays import RawLayout, raw_layout_from_name, read_npy, read_raw
from illumgrid.worker.formats.bundles import TIFF_MAGIC, Bundle, FolderBundle, ZipBundle, bundle_format, is_zip
from illumgrid.worker.formats.checks import (  # the errors and limits are part of this package's API
    DEFAULT_MAX_BYTES, DEFAULT_MAX_VOXELS, Limits, UnknownFormatError, VolumeConstantError,
    VolumeDtypeError, VolumeError, VolumeFormatError, VolumeNonFiniteError, VolumeShapeError,
    VolumeSizeMismatchError, VolumeSpacingError, VolumeTooLargeError, check_dtype, check_finite,
    check_shape, check_vector,
)
from illumgrid.worker.formats.dicom import read_dicom
from illumgrid.worker.formats.medical import read_nifti, read_nrrd
from illumgrid.worker.formats.metaimage import MAGIC as METAIMAGE_MAGIC
from illumgrid.worker.formats.metaimage import read_metaimage
from illumgrid.worker.formats.omezarr import read_omezarr
from illumgrid.worker.formats.tiff import read_tiff, read_tiff_slices
from illumgrid.worker.files import write_atomic
from illumgrid.worker.volume import Volume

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


FORMATS = ("npy", "nrrd", "nifti", "raw", "tiff", "dicom", "omezarr", "metaimage", "zip")
"""Format names accepted by ``fmt=``; 'zip' is an archive told by its contents (a DICOM series,
TIFF slices or an OME-Zarr)."""
_FORMAT_ALIASES = {"nii": "nifti", "nii.gz": "nifti", "nifti1": "nifti", "nifti2": "nifti", "bin": "raw",
                   "tif": "tiff", "ome.tif": "tiff", "ome.tiff": "tiff", "dcm": "dicom", "ome-zarr": "omezarr",
                   "zarr": "omezarr", "mha": "metaimage", "mhd": "metaimage"}
_BUNDLE_FORMATS = ("dicom", "omezarr", "zip")


# ---------------------------------------------------------------------------------------------
# Public readers
# ---------------------------------------------------------------------------------------------
def detect_format(path: str | os.PathLike, head: bytes | None = None) -> str:
    """Format name (one of `FORMATS`) from the file name, else from the first bytes.

    Parameters
    ----------
    path : path-like
        File name; its suffix decides (.npy, .nrrd, .nii, .nii.gz, .raw, .tif, .tiff, .mha, .mhd,
        .dcm, .zip). A folder is told by the files in it (`bundles.bundle_format`).
    head : bytes, optional
        The first bytes of the file (at least 348), used when the suffix says nothing.

    Raises
    ------
    UnknownFormatError
        Neither the suffix nor the content is recognised.
    """
    if Path(path).is_dir():
        bundle = FolderBundle(Path(path), Limits(DEFAULT_MAX_VOXELS, 1 << 62))
        return bundle_format(bundle)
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
    if name.endswith((".tif", ".tiff")):
        return "tiff"
    if name.endswith(".dcm"):
        return "dicom"
    if name.endswith((".mha", ".mhd")):
        return "metaimage"
    if name.endswith(".zip"):
        return "zip"
    if head is not None:
        sniffed = _sniff(head)
        if sniffed is not None:
            return sniffed
    raise UnknownFormatError(
        f"{Path(path).name}: unknown volume format; expected .npy, .nrrd, .nii, .nii.gz, .raw, "
        ".tif, .tiff, .mha, .mhd, or a .zip of a DICOM series, TIFF slices or an OME-Zarr "
        "(or pass fmt= one of " + ", ".join(FORMATS) + ")")


def read_volume(
    path: str | os.PathLike,
    *,
    fmt: str | None = None,
    raw: RawLayout | None = None,
    spacing: tuple[float, float, float] | None = None,
    origin: tuple[float, float, float] | None = None,
    level: int | None = None,
    max_voxels: int = DEFAULT_MAX_VOXELS,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> Volume:
    """Read a volume file into a validated `Volume` (C-order (z, y, x) float32, world xyz).

    Parameters
    ----------
    path : path-like
        The file: ``.npy``, ``.nrrd`` (raw, gzip, bzip2 or ascii encoding, attached data),
        ``.nii`` / ``.nii.gz`` (NIfTI-1 or -2), raw samples, a multi-page ``.tif`` / ``.tiff``
        (OME-TIFF, ImageJ), a MetaImage ``.mha`` (or ``.mhd`` with its data file beside it); or a
        folder or ``.zip`` of a DICOM series, of 2D TIFF slices or of an OME-Zarr image
        (docs/formats.md).
    fmt : {'npy', 'nrrd', 'nifti', 'raw', 'tiff', 'dicom', 'omezarr', 'metaimage', 'zip'}, optional
        Format; by default from the file name (or its first bytes, or a folder's files).
        ``raw=`` implies 'raw'.
    raw : RawLayout, optional
        Layout of a raw file; by default parsed from a ``name_NXxNYxNZ_dtype.raw`` file name.
    spacing : 3 floats, optional
        Sample spacing (sx, sy, sz) in world units; overrides what the file says (.npy files say
        nothing: 1, 1, 1).
    origin : 3 floats, optional
        World position (x, y, z) of sample [0, 0, 0]; overrides the file (default 0, 0, 0).
    level : int, optional
        OME-Zarr only: the multiscale level (0 the finest); by default the finest that fits.
    max_voxels : int
        Largest accepted sample count.
    max_bytes : int
        Largest accepted decoded data size in bytes, checked on the declared size before reading
        and while inflating compressed data (for a folder or archive: also its files' total).

    Returns
    -------
    Volume

    Raises
    ------
    VolumeError
        One of its subclasses, with a message that names the problem.
    """
    path = Path(path)
    if path.is_dir():
        limits = Limits(max_voxels=int(max_voxels), max_bytes=int(max_bytes))
        return _read_bundle(FolderBundle(path, limits), fmt, name=path.name, spacing=spacing,
                            origin=origin, level=level, max_voxels=max_voxels)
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
        # only a .mhd header named on a path may point at a data file beside it
        data_dir = path.parent if path.name.lower().endswith(".mhd") else None
        return _read_stream(fh, fmt, name=path.name, raw=raw, spacing=spacing, origin=origin,
                            level=level, max_voxels=max_voxels, max_bytes=max_bytes, data_dir=data_dir)


def read_volume_bytes(
    data: bytes,
    fmt: str,
    *,
    raw: RawLayout | None = None,
    spacing: tuple[float, float, float] | None = None,
    origin: tuple[float, float, float] | None = None,
    level: int | None = None,
    max_voxels: int = DEFAULT_MAX_VOXELS,
    max_bytes: int = DEFAULT_MAX_BYTES,
    name: str = "<bytes>",
) -> Volume:
    """Read a volume from the bytes of a file; the parameters are those of `read_volume`.

    ``fmt`` is required (there is no file name to tell it); ``name`` only labels messages.
    """
    return _read_stream(io.BytesIO(data), fmt, name=name, raw=raw, spacing=spacing,
                        origin=origin, level=level, max_voxels=max_voxels, max_bytes=max_bytes)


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
    check_dtype(values.dtype, name)
    check_shape(values.shape[::-1], name, max_voxels, axes="xyz")  # report sizes as x, y, z
    spacing = check_vector(spacing, "spacing", name, positive=True)
    origin = check_vector(origin, "origin", name, positive=False)
    check_finite(values, name, "")
    with np.errstate(over="ignore"):  # overflow is reported just below
        as32 = values.astype(np.float32)
    if values.dtype.kind == "f" and values.dtype.itemsize > 4:
        check_finite(as32, name, " after conversion to float32 (values beyond +-3.4e38)")
    lo, hi = float(as32.min()), float(as32.max())
    if lo == hi:
        raise VolumeConstantError(
            f"{name}: every voxel has the value {lo:g}; a constant volume has no level set to bake")
    return Volume(values=as32, spacing=spacing, origin=origin)


def write_volume(volume: Volume, path: str | os.PathLike, dtype: str | np.dtype | None = None) -> Path:
    """Write a volume as .nrrd, .nii / .nii.gz (spacing and origin kept) or .npy (values only).

    NRRD is written in RAS space (gzip); NIfTI with a diagonal affine; both read back with
    `read_volume` to the same values, spacing and origin. A ``.npy`` keeps only the values.
    ``dtype`` (default float32, the volume's own) is the sample type written, e.g. int16 for
    values that are whole numbers in its range.

    Raises
    ------
    UnknownFormatError
        Any other suffix.
    """
    path = Path(path)
    fmt = detect_format(path)
    values = volume.values if dtype is None else volume.values.astype(dtype)
    values_xyz = values.transpose(2, 1, 0)
    if fmt == "npy":
        np.save(path, values)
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
    """Write a volume's samples in the canonical form the service, the workers and the page share.

    One ``.npy`` file: float32, C-order (z, y, x), little-endian; written with `write_atomic`
    (fsynced), so a reader sees either the old file or the whole new one. It is the job's only
    copy of the volume, read in place by every process (`load_normalised`, or
    `volumefile.NpyVolume` in slabs) and served to the page as it is. The placement (spacing and
    origin, world xyz) is the bake plan's (`worker.bake.BakePlan.volume_spacing`, `volume_origin`),
    and the plan's `volume_hash` is the hash of both.

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    values = np.ascontiguousarray(volume.values, dtype="<f4")
    return write_atomic(path, lambda tmp: np.save(tmp, values), fsync=True)


def load_normalised(path: str | os.PathLike, spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0), *,
                    content_hash: str | None = None) -> Volume:
    """The volume of a `save_normalised` file placed at `spacing` and `origin` (world xyz).

    With `content_hash` (the plan's `volume_hash`), the samples and placement are checked against
    it: a file damaged on disk is refused rather than baked.

    Raises
    ------
    VolumeFormatError
        The file is missing, not a 3-D float32 ``.npy``, or does not match `content_hash`.
    """
    path = Path(path)
    try:
        values = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise VolumeFormatError(f"{path.name}: not a normalised volume file: {exc}") from exc
    if values.dtype != np.float32 or values.ndim != 3:
        raise VolumeFormatError(f"{path.name}: not a normalised volume file: values {values.dtype} {values.shape}")
    volume = Volume(values=values, spacing=tuple(map(float, spacing)), origin=tuple(map(float, origin)))
    if content_hash is not None and volume.content_hash() != content_hash:
        raise VolumeFormatError(f"{path.name}: the volume file is damaged: its content hash differs from the plan's")
    return volume


# ---------------------------------------------------------------------------------------------
# Dispatch
# ---------------------------------------------------------------------------------------------
def _canonical_format(fmt, name: str) -> str:
    fmt = str(fmt).lower().lstrip(".")
    fmt = _FORMAT_ALIASES.get(fmt, fmt)
    if fmt not in FORMATS:
        raise UnknownFormatError(f"{name}: unknown volume format {fmt!r}; expected one of "
                                 + ", ".join(FORMATS))
    return fmt


def _read_stream(fh: BinaryIO, fmt: str, *, name, raw, spacing, origin, level, max_voxels,
                 max_bytes, data_dir: Path | None = None) -> Volume:
    readers = {"npy": read_npy, "nrrd": read_nrrd, "nifti": read_nifti, "tiff": read_tiff,
               "metaimage": lambda f, n, lim: read_metaimage(f, n, lim, data_dir=data_dir)}
    fmt = _canonical_format(fmt, name)
    limits = Limits(max_voxels=int(max_voxels), max_bytes=int(max_bytes))
    head = fh.read(4)
    fh.seek(0)
    if fmt in _BUNDLE_FORMATS or (fmt == "tiff" and is_zip(head)):
        if fmt == "dicom" and not is_zip(head):
            raise VolumeShapeError(f"{name}: one DICOM file is one slice; send the series' folder "
                                   "as a .zip (on the command line: the folder)")
        return _read_bundle(ZipBundle(fh, name, limits), fmt, name=name, spacing=spacing,
                            origin=origin, level=level, max_voxels=max_voxels)
    if level is not None:
        raise VolumeFormatError(f"{name}: a multiscale level applies only to OME-Zarr, not {fmt}")
    if fmt == "raw" and raw is None:
        raise VolumeFormatError(
            f"{name}: a raw file needs its layout (RawLayout: shape_xyz, dtype, byte order); "
            "none given and the name is not of the form name_NXxNYxNZ_dtype.raw")
    read = (lambda: read_raw(fh, name, limits, raw)) if fmt == "raw" else (lambda: readers[fmt](fh, name, limits))
    return _validated(read, fmt, name, spacing, origin, max_voxels)


def _read_bundle(bundle: Bundle, fmt: str | None, *, name, spacing, origin, level, max_voxels) -> Volume:
    """A folder's or an archive's DICOM series, TIFF slices or OME-Zarr image."""
    try:
        fmt = bundle_format(bundle) if fmt in (None, "zip") else _canonical_format(fmt, name)
        if level is not None and fmt != "omezarr":
            raise VolumeFormatError(f"{name}: a multiscale level applies only to OME-Zarr, not {fmt}")
        readers = {"dicom": read_dicom, "tiff": read_tiff_slices,
                   "omezarr": lambda b, n, lim: read_omezarr(b, n, lim, level=level)}
        if fmt not in readers:
            raise VolumeFormatError(f"{name}: a folder or archive holds a DICOM series, TIFF slices "
                                    f"or an OME-Zarr, not {fmt}")
        return _validated(lambda: readers[fmt](bundle, name, bundle.limits), fmt, name, spacing,
                          origin, max_voxels)
    finally:
        bundle.close()


def _validated(read, fmt: str, name: str, spacing, origin, max_voxels: int) -> Volume:
    """Run a reader (values_zyx, spacing, origin); wrap a library's own errors; validate."""
    try:
        values_zyx, file_spacing, file_origin = read()
    except (VolumeError, MemoryError):
        raise
    except Exception as exc:  # last net: a library's own exception never escapes as is
        raise VolumeFormatError(f"{name}: unreadable {fmt} file: {type(exc).__name__}: {exc}") from exc
    return validate_volume(
        values_zyx,
        spacing if spacing is not None else file_spacing,
        origin if origin is not None else file_origin,
        max_voxels=max_voxels, name=name)


def _sniff(head: bytes) -> str | None:
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head.startswith(b"NRRD"):
        return "nrrd"
    if head[:4] in TIFF_MAGIC:
        return "tiff"
    if is_zip(head):
        return "zip"
    if head.startswith(METAIMAGE_MAGIC):
        return "metaimage"
    if len(head) >= 132 and head[128:132] == b"DICM":
        return "dicom"
    if head.startswith(b"\x1f\x8b"):
        return "nifti"  # the only gzip-wrapped format we read
    if len(head) >= 348 and head[344:348] in (b"n+1\x00", b"ni1\x00"):
        return "nifti"
    if len(head) >= 8 and head[4:8] in (b"n+2\x00", b"ni2\x00"):
        return "nifti"
    return None


