"""TIFF stacks (tifffile): a multi-page TIFF, an OME-TIFF or an ImageJ hyperstack in one file, or a
folder (archive) of 2D slices, as a C-order (z, y, x) volume.

Placement: sample (k, j, i) -- page k, image row j (top row first), column i -- lies at world
(x, y, z) = (i sx, j sy, k sz), origin 0; the axes are neither flipped nor reordered, as for .npy.
Spacing, in the file's own length unit (micrometres for most microscopes): OME-XML's
PhysicalSizeX/Y/Z (a Z or Y unit that differs from X's is converted to it), else ImageJ's
`spacing` (z) and the X/YResolution tags (pixels per unit), else 1, 1, 1. A folder of slices
takes x and y from its first slice and z from ImageJ's `spacing` there, else 1.

Refused: colour (several samples per pixel), several channels or time points, fewer than 2
pages, and compression other than none or deflate (the others need codecs we do not install).
Deflate strips and tiles are first inflated in bounded steps, each no further than its declared
size, so a compressed bomb is refused before tifffile decodes it.
"""
from __future__ import annotations

import io
import re
import xml.etree.ElementTree as ET
from typing import BinaryIO

import numpy as np

from illumgrid.worker.formats.bundles import TIFF_MAGIC, Bundle, peek
from illumgrid.worker.formats.checks import (
    LENGTH_UNITS_M,
    Limits,
    VolumeDtypeError,
    VolumeFormatError,
    VolumeShapeError,
    VolumeSpacingError,
    VolumeTooLargeError,
    check_declared,
    check_inflates_within,
)

_DEFLATE = (8, 32946, 50013)


def read_tiff(fh: BinaryIO, name: str, limits: Limits):
    """A multi-page TIFF's first series as (values_zyx, spacing_xyz, origin_xyz).

    Raises
    ------
    VolumeFormatError, VolumeShapeError, VolumeDtypeError, VolumeTooLargeError
    """
    with _open(fh, name) as tif:
        series = _first_series(tif, name)
        depth_axes = _depth_axes(series, name)
        shape = series.shape
        check_declared(tuple(shape[a] for a in depth_axes)[::-1], np.dtype(series.dtype), name, limits)
        values = np.transpose(_decode(tif, series, name), depth_axes + _other_axes(shape, depth_axes))
        values = values.reshape(values.shape[:3])
        return values, _spacing(tif, name), (0.0, 0.0, 0.0)


def read_tiff_slices(bundle: Bundle, name: str, limits: Limits):
    """A folder's (an archive's) 2D TIFF slices, in natural order of their names, stacked along z."""
    members = sorted((m for m in bundle.members if peek(bundle, m, 4) in TIFF_MAGIC),
                     key=lambda m: [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", m.name)])
    if not members:
        raise VolumeFormatError(f"{name}: no TIFF files among its {len(bundle.members)} files")
    bundle.reserve(members, "its TIFF files")
    tifs = []
    try:
        for m in members:
            tif = _open(io.BytesIO(bundle.read(m)), f"{name}: {m.name}")
            tifs.append((m.name, tif, _first_series(tif, f"{name}: {m.name}")))
        first_name, first, series = tifs[0]
        shapes = {tuple(s.shape) for _, _, s in tifs}
        dtypes = {np.dtype(s.dtype) for _, _, s in tifs}
        if len(shapes) > 1 or len(dtypes) > 1:
            raise VolumeShapeError(f"{name}: slices of different shapes or types: "
                                   f"{sorted(shapes)} {sorted(map(str, dtypes))}")
        plane = (series.shape[series.axes.index("Y")], series.shape[series.axes.index("X")])
        if int(np.prod(series.shape)) != plane[0] * plane[1]:
            raise VolumeShapeError(f"{name}: {first_name} is not a 2D grey-scale slice (axes "
                                   f"{series.axes}, sizes {tuple(series.shape)})")
        check_declared((plane[1], plane[0], len(tifs)), np.dtype(series.dtype), name, limits)
        values = np.stack([_decode(t, s, f"{name}: {n}").reshape(plane) for n, t, s in tifs])
        return values, _spacing(first, name), (0.0, 0.0, 0.0)
    finally:
        for _, tif, _ in tifs:
            tif.close()


# ---------------------------------------------------------------------------------------------
# Steps
# ---------------------------------------------------------------------------------------------
def _open(fh: BinaryIO, name: str):
    import tifffile

    try:
        return tifffile.TiffFile(fh)
    except Exception as exc:  # tifffile raises many types on a corrupt file
        raise VolumeFormatError(f"{name}: not a readable TIFF file: {type(exc).__name__}: {exc}") from exc


def _first_series(tif, name: str):
    try:
        series = tif.series[0]
        axes, shape = series.axes, tuple(int(n) for n in series.shape)
    except Exception as exc:
        raise VolumeFormatError(f"{name}: no readable image series: {type(exc).__name__}: {exc}") from exc
    if "Y" not in axes or "X" not in axes:
        raise VolumeShapeError(f"{name}: the image series has axes {axes!r}, sizes {shape}; no Y and X")
    if "S" in axes and shape[axes.index("S")] > 1:
        raise VolumeDtypeError(f"{name}: {shape[axes.index('S')]} samples per pixel (colour); "
                               "expected grey-scale images")
    return series


def _depth_axes(series, name: str) -> tuple[int, int, int]:
    """Array axes of (depth, Y, X); refuse more than one axis of length > 1 besides Y and X."""
    axes, shape = series.axes, series.shape
    extra = [a for a in range(len(axes)) if axes[a] not in "YX" and shape[a] > 1]
    if len(extra) > 1:
        raise VolumeShapeError(
            f"{name}: axes {axes} of sizes {tuple(shape)}: more than one of them besides Y and X "
            "holds several planes (channels or time points); save one channel at one time as a z stack")
    if not extra:
        raise VolumeShapeError(f"{name}: one page of {shape[axes.index('Y')]} x "
                               f"{shape[axes.index('X')]}; a volume needs at least 2 pages")
    return extra[0], axes.index("Y"), axes.index("X")


def _other_axes(shape, kept) -> tuple[int, ...]:
    return tuple(a for a in range(len(shape)) if a not in kept)


def _decode(tif, series, name: str) -> np.ndarray:
    """The series' samples; each deflate segment is first inflated no further than its size."""
    for page in series.pages:
        if page is None:
            continue
        key = page.keyframe
        compression = int(key.compression)
        if compression == 1:
            continue
        if compression not in _DEFLATE:
            raise VolumeFormatError(
                f"{name}: TIFF compression {key.compression.name} is not read here; save the stack "
                "uncompressed or with deflate (zlib)")
        itemsize = np.dtype(key.dtype).itemsize if key.dtype is not None else 1
        if key.is_tiled:
            bound = key.tilewidth * key.tilelength * key.tiledepth * key.samplesperpixel * itemsize
        else:
            bound = min(key.rowsperstrip, key.imagelength) * key.imagewidth * key.samplesperpixel * itemsize
        for offset, count in zip(page.dataoffsets, page.databytecounts):
            tif.filehandle.seek(offset)
            check_inflates_within(tif.filehandle.read(count), bound, name, f"TIFF segment at byte {offset}")
    try:
        return np.asarray(series.asarray())
    except (MemoryError, VolumeTooLargeError):
        raise
    except Exception as exc:
        raise VolumeFormatError(f"{name}: unreadable TIFF samples: {type(exc).__name__}: {exc}") from exc


def _spacing(tif, name: str) -> tuple[float, float, float]:
    """(sx, sy, sz) from OME-XML, else ImageJ's spacing and resolution tags, else 1, 1, 1."""
    if tif.is_ome:
        return _ome_spacing(tif.ome_metadata, name)
    if tif.is_imagej:
        page = tif.pages.first
        meta = tif.imagej_metadata or {}
        sx, sy = (_per_pixel(page, tag, name) for tag in ("XResolution", "YResolution"))
        return sx, sy, float(meta.get("spacing", 1.0))
    return 1.0, 1.0, 1.0


def _per_pixel(page, tag: str, name: str) -> float:
    """Pixel size from a resolution tag (pixels per unit, as a rational)."""
    entry = page.tags.get(tag)
    if entry is None:
        return 1.0
    num, den = entry.value if isinstance(entry.value, tuple) else (entry.value, 1)
    if not num or not den:
        raise VolumeSpacingError(f"{name}: TIFF {tag} {num}/{den} is not a resolution")
    return float(den) / float(num)


def _ome_spacing(xml: str | None, name: str) -> tuple[float, float, float]:
    try:
        root = ET.fromstring(xml or "")
    except ET.ParseError as exc:
        raise VolumeFormatError(f"{name}: unreadable OME-XML: {exc}") from exc
    pixels = next((e for e in root.iter() if e.tag.rsplit("}", 1)[-1] == "Pixels"), None)
    if pixels is None:
        return 1.0, 1.0, 1.0
    unit_x = pixels.get("PhysicalSizeXUnit", "µm")
    out = []
    for axis in "XYZ":
        try:
            size = float(pixels.get(f"PhysicalSize{axis}", 1.0))
        except ValueError:
            raise VolumeSpacingError(f"{name}: OME PhysicalSize{axis} "
                                     f"{pixels.get(f'PhysicalSize{axis}')!r} is not a number") from None
        unit = pixels.get(f"PhysicalSize{axis}Unit", "µm")
        if f"PhysicalSize{axis}" in pixels.attrib and unit != unit_x and unit in LENGTH_UNITS_M and unit_x in LENGTH_UNITS_M:
            size *= LENGTH_UNITS_M[unit] / LENGTH_UNITS_M[unit_x]
        out.append(size)
    return tuple(out)
