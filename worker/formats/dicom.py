"""DICOM series (pydicom): single-frame slices of one series, stacked into a volume in RAS+ mm.

The slices are ordered by their ImagePositionPatient projected on the slice normal (the cross
product of ImageOrientationPatient's row and column directions), and the slice spacing is the
step between those projections (SliceThickness is not a spacing). Stored values pass through the
modality LUT (RescaleSlope / RescaleIntercept: Hounsfield units for CT).

Placement: DICOM's patient frame is LPS+ in mm (+x toward the patient's left, +y posterior, +z
superior). The voxel-to-world transform it gives (IPP of the first slice, the row and column
directions times PixelSpacing, the normal times the slice spacing) is taken to RAS+ by
diag(-1, -1, 1) and then to the closest canonical orientation exactly as NIfTI and NRRD are
(`medical.to_canonical`): a standard axial series (rows running to the patient's left, columns
toward posterior) is flipped in x and y, so every spacing is positive and the origin is the world
position of the new first voxel.

Refused with a message: files of several series (naming their SeriesInstanceUIDs), multi-frame
or colour images, compressed pixel data without a decoder here, slices of different sizes or
orientations, two slices at one position, missing slices or uneven spacing, and gantry tilt (slice
positions drifting within the slice plane).
"""
from __future__ import annotations

import io
from collections import Counter

import numpy as np

from illumgrid.worker.formats.bundles import Bundle
from illumgrid.worker.formats.checks import (
    Limits,
    VolumeDtypeError,
    VolumeFormatError,
    VolumeShapeError,
    VolumeSpacingError,
    check_declared,
)
from illumgrid.worker.formats.medical import to_canonical

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
_REQUIRED = ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "Rows", "Columns",
             "BitsAllocated")


def read_dicom(bundle: Bundle, name: str, limits: Limits):
    """The series in `bundle` as (values_zyx, spacing_xyz, origin_xyz) in RAS+ mm.

    Raises
    ------
    VolumeFormatError, VolumeShapeError, VolumeSpacingError, VolumeDtypeError, VolumeTooLargeError
    """
    slices = _series(_images(bundle, name), name)
    first = slices[0][1]
    rows, cols = int(first.Rows), int(first.Columns)
    signed = int(first.get("PixelRepresentation", 0)) == 1
    bits = int(first.BitsAllocated)
    if bits not in (8, 16, 32):
        raise VolumeDtypeError(f"{name}: {bits} bits allocated per sample; expected 8, 16 or 32")
    check_declared((cols, rows, len(slices)), np.dtype(f"{'i' if signed else 'u'}{bits // 8}"), name, limits)
    row_dir, col_dir, normal, pixel_spacing = _plane(slices, name)
    slices, slice_spacing = _ordered(slices, normal, name)

    values = np.empty((len(slices), rows, cols), np.float32)  # (k, j, i): slice, row, column
    for k, (member, ds) in enumerate(slices):
        values[k] = _slice_values(ds, member, name, (rows, cols))
    affine = np.eye(4)  # voxel (i, j, k) -> LPS mm
    affine[:3, 0] = row_dir * pixel_spacing[1]  # along a row: the column index i, column spacing
    affine[:3, 1] = col_dir * pixel_spacing[0]  # down a column: the row index j, row spacing
    affine[:3, 2] = normal * slice_spacing
    affine[:3, 3] = _position(slices[0][1])
    return to_canonical(values.transpose(2, 1, 0), LPS_TO_RAS @ affine, name)


# ---------------------------------------------------------------------------------------------
# Steps
# ---------------------------------------------------------------------------------------------
def _images(bundle: Bundle, name: str) -> list[tuple[str, object]]:
    """Every DICOM file with pixel data as (member name, dataset); other files are passed over."""
    import pydicom
    from pydicom.errors import InvalidDicomError

    images, others = [], 0
    bundle.reserve(bundle.members)
    for m in bundle.members:
        data = bundle.read(m)
        try:
            ds = pydicom.dcmread(io.BytesIO(data))  # needs the 'DICM' preamble: other files are skipped
        except InvalidDicomError:
            others += 1
            continue
        except Exception as exc:  # pydicom raises many types on a corrupt file
            raise VolumeFormatError(f"{name}: {m.name} is not a readable DICOM file: "
                                    f"{type(exc).__name__}: {exc}") from exc
        if "PixelData" not in ds:  # DICOMDIR, structured reports
            others += 1
            continue
        images.append((m.name, ds))
    if not images:
        raise VolumeFormatError(f"{name}: no DICOM images (files with pixel data) among its "
                                f"{len(bundle.members)} files")
    return images


def _series(images, name: str):
    """The images of the one series; refuse a mix, multi-frame and colour images, missing tags."""
    uids = Counter(str(ds.get("SeriesInstanceUID", "")) for _, ds in images)
    if len(uids) > 1:
        found = "; ".join(f"{uid or '(none)'} ({n} files)" for uid, n in uids.most_common())
        raise VolumeFormatError(
            f"{name}: files of {len(uids)} series (SeriesInstanceUID {found}); upload one series")
    for member, ds in images:
        missing = [t for t in _REQUIRED if t not in ds]
        if missing:
            raise VolumeFormatError(f"{name}: {member} has no {', '.join(missing)}; a series "
                                    "needs them to place its slices")
        if int(ds.get("NumberOfFrames", 1) or 1) > 1:
            raise VolumeFormatError(f"{name}: {member} is a multi-frame image "
                                    f"({ds.NumberOfFrames} frames); expected single-frame slices")
        if int(ds.get("SamplesPerPixel", 1)) != 1:
            raise VolumeDtypeError(f"{name}: {member} has {ds.SamplesPerPixel} samples per pixel "
                                   "(colour); expected grey-scale slices")
        syntax = ds.file_meta.get("TransferSyntaxUID") if hasattr(ds, "file_meta") else None
        if syntax is not None and syntax.is_compressed and syntax != "1.2.840.10008.1.2.5":
            raise VolumeFormatError(
                f"{name}: {member} holds compressed pixel data ({syntax.name}); only uncompressed "
                "and RLE Lossless series are read: decompress it first (e.g. gdcmconv --raw)")
    sizes = Counter((int(ds.Rows), int(ds.Columns)) for _, ds in images)
    if len(sizes) > 1:
        raise VolumeShapeError(f"{name}: slices of different sizes (rows x columns: "
                               + ", ".join(f"{r}x{c} ({n})" for (r, c), n in sizes.items()) + ")")
    return images


def _vector(ds, tag: str, n: int, member: str, name: str) -> np.ndarray:
    try:
        v = np.asarray([float(x) for x in ds[tag].value], np.float64)
    except (TypeError, ValueError) as exc:
        raise VolumeSpacingError(f"{name}: {member}: {tag} is not numbers: {ds[tag].value!r}") from exc
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise VolumeSpacingError(f"{name}: {member}: {tag} needs {n} finite numbers, got {v.tolist()}")
    return v


def _position(ds) -> np.ndarray:
    return np.asarray([float(x) for x in ds.ImagePositionPatient], np.float64)


def _plane(slices, name: str):
    """Row and column directions, the slice normal (LPS) and the pixel spacing (row, column) in mm."""
    member, first = slices[0]
    iop = _vector(first, "ImageOrientationPatient", 6, member, name)
    spacing = _vector(first, "PixelSpacing", 2, member, name)
    for m, ds in slices:
        _vector(ds, "ImagePositionPatient", 3, m, name)
        if not np.allclose(_vector(ds, "ImageOrientationPatient", 6, m, name), iop, atol=1e-4):
            raise VolumeFormatError(f"{name}: {m} and {member} have different ImageOrientationPatient; "
                                    "the slices of a volume share one plane")
        if not np.allclose(_vector(ds, "PixelSpacing", 2, m, name), spacing, rtol=1e-4):
            raise VolumeSpacingError(f"{name}: {m} and {member} have different PixelSpacing")
    row_dir, col_dir = iop[:3], iop[3:]
    if (abs(np.linalg.norm(row_dir) - 1) > 1e-3 or abs(np.linalg.norm(col_dir) - 1) > 1e-3
            or abs(row_dir @ col_dir) > 1e-3):
        raise VolumeSpacingError(f"{name}: ImageOrientationPatient {iop.tolist()} is not two "
                                 "orthogonal unit vectors")
    if not np.all(spacing > 0):
        raise VolumeSpacingError(f"{name}: PixelSpacing {spacing.tolist()} must be positive")
    return row_dir, col_dir, np.cross(row_dir, col_dir), spacing


def _ordered(slices, normal: np.ndarray, name: str):
    """The slices sorted along the normal, and their spacing in mm; refuse gaps, tilt, repeats."""
    positions = np.array([_position(ds) for _, ds in slices])
    along = positions @ normal
    order = np.argsort(along, kind="stable")
    slices = [slices[i] for i in order]
    positions, along = positions[order], along[order]
    steps = np.diff(along)
    if steps.size == 0:
        raise VolumeShapeError(f"{name}: one slice; a DICOM volume needs at least 2 slices of one series")
    if np.any(steps < 1e-4):
        k = int(np.argmax(steps < 1e-4))
        raise VolumeFormatError(f"{name}: {slices[k][0]} and {slices[k + 1][0]} lie at the same "
                                f"position ({along[k]:g} mm along the slice normal)")
    spacing = float(np.median(steps))
    bad = np.abs(steps - spacing) > max(0.01 * spacing, 1e-3)
    if np.any(bad):
        k = int(np.argmax(bad))
        gap = steps[k] / spacing
        what = (f"missing slices: about {round(gap) - 1} between" if gap > 1.5 and abs(gap - round(gap)) < 0.1
                else "uneven slice spacing: a step of")
        raise VolumeSpacingError(
            f"{name}: {what} {slices[k][0]} and {slices[k + 1][0]} ({steps[k]:g} mm apart, the "
            f"others {spacing:g} mm)")
    drift = positions[-1] - positions[0]
    sideways = np.linalg.norm(drift - (drift @ normal) * normal)
    if sideways > 1e-3 * max(drift @ normal, 1.0):
        raise VolumeSpacingError(
            f"{name}: gantry tilt or a sheared stack: the slice positions drift {sideways:g} mm "
            f"within the slice plane over {drift @ normal:g} mm; resample it to an orthogonal grid first")
    return slices, spacing


def _slice_values(ds, member: str, name: str, shape) -> np.ndarray:
    """One slice's pixels through the modality LUT (RescaleSlope / Intercept), float32 (rows, columns)."""
    from pydicom.pixels import apply_modality_lut

    try:
        pixels = ds.pixel_array
        values = apply_modality_lut(pixels, ds)
    except Exception as exc:  # pydicom's decoders raise many types on bad pixel data
        raise VolumeFormatError(f"{name}: {member}: unreadable pixel data: {type(exc).__name__}: {exc}") from exc
    if values.shape != shape:
        raise VolumeShapeError(f"{name}: {member}: pixel data of shape {values.shape}, expected {shape}")
    with np.errstate(over="ignore", invalid="ignore"):  # non-finite results are refused later
        return values.astype(np.float32)
