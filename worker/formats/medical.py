"""Medical formats: NRRD and NIfTI-1/2, brought to the RAS+ world frame (see `worker.formats`)."""
from __future__ import annotations

import gzip
import io
import os
import zlib
from typing import BinaryIO

import numpy as np

from illumgrid.worker.formats.checks import (
    Limits,
    VolumeFormatError,
    VolumeSizeMismatchError,
    VolumeSpacingError,
    VolumeTooLargeError,
    check_declared,
    inflate,
    read_exact,
    squeeze_trailing,
)


# ---------------------------------------------------------------------------------------------
# Orientation (NIfTI and NRRD)
# ---------------------------------------------------------------------------------------------
def to_canonical(values_xyz: np.ndarray, affine: np.ndarray, name: str):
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


# NRRD spaces and the diagonal that takes them to RAS+
_NRRD_SPACE_TO_RAS = {
    "right-anterior-superior": (1, 1, 1), "ras": (1, 1, 1),
    "left-anterior-superior": (-1, 1, 1), "las": (-1, 1, 1),
    "left-posterior-superior": (-1, -1, 1), "lps": (-1, -1, 1),
    "scanner-xyz": (1, 1, 1), "3d-right-handed": (1, 1, 1),
}
_NRRD_ENCODINGS = {"raw": "raw", "gzip": "gzip", "gz": "gzip", "bzip2": "bzip2", "bz2": "bzip2",
                   "ascii": "ascii", "txt": "ascii", "text": "ascii"}


def read_nrrd(fh: BinaryIO, name: str, limits: Limits):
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
    shape_xyz = squeeze_trailing(sizes)
    nbytes = check_declared(shape_xyz, dtype, name, limits)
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
        data = read_exact(fh, nbytes, name, "NRRD samples")
        if fh.read(1):
            raise VolumeSizeMismatchError(
                f"{name}: the NRRD header declares {nbytes} bytes of samples, the file holds more")
        flat = np.frombuffer(data, dtype=dtype)
    elif encoding in ("gzip", "bzip2"):
        skip = max(byte_skip, 0)
        # data past the declared size is an error too, so inflate no further than that
        wanted = nbytes + skip if byte_skip != -1 else limits.max_bytes
        data, over = inflate(fh, encoding, name, min(wanted, limits.max_bytes))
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
    return to_canonical(values_xyz, _nrrd_affine(header, name), name)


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


def read_nifti(fh: BinaryIO, name: str, limits: Limits):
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
    shape = squeeze_trailing(shape)
    nbytes = check_declared(shape, dtype, name, limits)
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
    return to_canonical(values_xyz, affine, name)
