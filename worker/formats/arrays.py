"""Array formats: NumPy .npy files and raw bytes of a given (or file-name) layout."""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from illumgrid.worker.formats.checks import (
    Limits,
    VolumeDtypeError,
    VolumeFormatError,
    VolumeShapeError,
    VolumeSizeMismatchError,
    check_declared,
    read_exact,
    squeeze_trailing,
)

RAW_DTYPES = ("uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
               "float16", "float32", "float64")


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
        if str(self.dtype) not in RAW_DTYPES:
            raise VolumeDtypeError(
                f"raw dtype {self.dtype!r} is not one of {', '.join(RAW_DTYPES)}")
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
# The formats
# ---------------------------------------------------------------------------------------------
def read_npy(fh: BinaryIO, name: str, limits: Limits):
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
    shape = squeeze_trailing(shape)
    nbytes = check_declared(shape[::-1], dtype, name, limits)  # a C-order array is (z, y, x)
    data = read_exact(fh, nbytes, name, "samples")
    values = np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C")
    return values, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0)


def read_raw(fh: BinaryIO, name: str, limits: Limits, layout: RawLayout):
    dtype = layout.numpy_dtype
    nbytes = check_declared(layout.shape_xyz, dtype, name, limits)
    size = fh.seek(0, os.SEEK_END)
    expected = int(layout.header_bytes) + nbytes
    if size != expected:
        raise VolumeSizeMismatchError(
            f"{name}: raw layout {layout.shape_xyz[0]}x{layout.shape_xyz[1]}x{layout.shape_xyz[2]} "
            f"{layout.dtype} needs {expected} bytes ({layout.header_bytes} header + {nbytes} "
            f"data), the file has {size}" + (" (truncated)" if size < expected else ""))
    fh.seek(int(layout.header_bytes))
    data = read_exact(fh, nbytes, name, "samples")
    nx, ny, nz = layout.shape_xyz
    values = np.frombuffer(data, dtype=dtype).reshape(nz, ny, nx)
    return values, layout.spacing, layout.origin


