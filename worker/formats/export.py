"""Export a grid file to formats other tools read: VTK ImageData XML (.vti) for ParaView / PyVista,
NRRD (pynrrd) and NIfTI-1 (nibabel) for 3D Slicer, ITK-SNAP, FSL and the like.

The .vti is written here directly (no vtk needed): one `ImageData` piece whose points are the
illumination grid's points, in world xyz, with the radiance arrays as point data and the bake's
volume frame and isovalues as field data, raw little-endian binary in an appended block.

The NRRD and NIfTI files hold one radiance field (the indirect part, or the total) on the grid's
points, placed in the volume's world frame: world xyz is RAS+ in the volume's units (mm for
medical volumes), as `worker.formats` reads NRRD's space fields and NIfTI's affine, so the file
read back by our readers or by the formats' own libraries lies on the volume it was baked from.
"""
from __future__ import annotations

import gzip
import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from illumgrid.worker.measure import luminance
from illumgrid.worker.files import write_atomic
from illumgrid.worker.grid import IlluminationGrid
from illumgrid.worker.gridfile import read_grid


class ExportError(ValueError):
    """A grid that cannot be exported as asked."""


def _read_for_export(grid_exr_path, out_path):
    """The grid file read, and the output path once its folder is known to exist."""
    g = read_grid(grid_exr_path)
    out = Path(out_path)
    if not out.parent.is_dir():
        raise ExportError(f"cannot write {out}: folder {out.parent} does not exist")
    return g, out


_VTK_TYPES = {np.dtype(np.float32): "Float32", np.dtype(np.float64): "Float64", np.dtype(np.int32): "Int32"}


def export_vti(grid_exr_path: str | os.PathLike, out_vti_path: str | os.PathLike) -> Path:
    """Write the illumination grid of a grid file as a VTK ImageData XML file.

    Parameters
    ----------
    grid_exr_path : path-like
        A grid file written by `worker.gridfile.write_grid`.
    out_vti_path : path-like
        The .vti to write (replaced atomically if it exists).

    Returns
    -------
    Path
        `out_vti_path`.

    Notes
    -----
    Point `(i, j, k)` of the image sits at world `Origin + (i, j, k) * Spacing`, the grid's own
    origin and spacing (world xyz), so the image overlays the volume's bounding box. Point data
    (float32, W/(sr m^2) in scene units): `total` and `indirect` (3 components, RGB radiance of
    the level set through the point) and `confidence` (1 component, in [0, 1]); `total` is the
    active vector array. Field data: `isovalues` (the baked level sets), `volumeDims` (x, y, z
    samples), `volumeOrigin` and `volumeSpacing` (world xyz), to rebuild the volume's frame.

    Raises
    ------
    GridFileError
        If the grid file cannot be read.
    ExportError
        If the output folder does not exist.
    """
    g, out = _read_for_export(grid_exr_path, out_vti_path)
    spec = g.grid.spec
    W, H, D = spec.dims_xyz
    # C-order (D, H, W) flattens x fastest, then y, then z: VTK's point order.
    point_data = {
        "total": g.grid.total[..., :3].reshape(-1, 3),
        "indirect": g.grid.indirect[..., :3].reshape(-1, 3),
        "confidence": g.grid.total[..., 3].reshape(-1),
    }
    field_data = {
        "isovalues": np.asarray(g.isovalues, np.float32),
        "volumeDims": np.asarray(g.volume_dims, np.int32),
        "volumeOrigin": np.asarray(g.volume_origin, np.float64),
        "volumeSpacing": np.asarray(g.volume_spacing, np.float64),
    }
    blocks: list[bytes] = []
    offset = 0

    def array_xml(name: str, a: np.ndarray, tuples_attr: bool = False) -> str:
        nonlocal offset
        a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
        comps = 1 if a.ndim == 1 else a.shape[1]
        vtk_type = _VTK_TYPES[np.dtype(a.dtype.newbyteorder("="))]
        body = a.tobytes()
        blocks.append(np.uint64(len(body)).astype("<u8").tobytes() + body)
        tuples = f' NumberOfTuples="{len(a)}"' if tuples_attr else ""
        xml = (f'<DataArray type="{vtk_type}" Name={quoteattr(name)} NumberOfComponents="{comps}"'
               f'{tuples} format="appended" offset="{offset}"/>')
        offset += len(blocks[-1])
        return xml

    fmt = lambda v: " ".join(repr(float(x)) for x in v)
    extent = f"0 {W - 1} 0 {H - 1} 0 {D - 1}"
    lines = [
        '<?xml version="1.0"?>',
        '<VTKFile type="ImageData" version="1.0" byte_order="LittleEndian" header_type="UInt64">',
        f'  <ImageData WholeExtent="{extent}" Origin="{fmt(spec.origin)}" Spacing="{fmt(spec.spacing)}"'
        ' Direction="1 0 0 0 1 0 0 0 1">',
        "    <FieldData>",
        *(f"      {array_xml(k, v, tuples_attr=True)}" for k, v in field_data.items()),
        "    </FieldData>",
        f'    <Piece Extent="{extent}">',
        '      <PointData Vectors="total" Scalars="confidence">',
        *(f"        {array_xml(k, v)}" for k, v in point_data.items()),
        "      </PointData>",
        "      <CellData/>",
        "    </Piece>",
        "  </ImageData>",
        '  <AppendedData encoding="raw">',
    ]

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(("\n".join(lines) + "\n   _").encode())
            for b in blocks:
                f.write(b)
            f.write(b"\n  </AppendedData>\n</VTKFile>\n")

    return write_atomic(out, write)


FIELDS = ("indirect", "total")
CHANNELS = ("rgb", "luminance")
_UNITS = "W/(sr m^2) (scene units)"


def grid_field(grid: IlluminationGrid, field: str = "indirect", channels: str = "rgb") -> np.ndarray:
    """One radiance field of the grid, C-order on the grid's points.

    Parameters
    ----------
    grid : IlluminationGrid
    field : {'indirect', 'total'}
        The indirect radiance (what the viewer's hybrid mode takes from the grid) or the total.
    channels : {'rgb', 'luminance'}
        Linear RGB radiance, or its Rec. 709 luminance (one scalar, for tools that read only those).

    Returns
    -------
    ndarray, float32, shape (D, H, W, 3) or (D, H, W)
        Radiance in W/(sr m^2) (scene units) at grid point (k, j, i) = (z, y, x).

    Raises
    ------
    ExportError
        An unknown `field` or `channels`.
    """
    if field not in FIELDS:
        raise ExportError(f"field must be one of {', '.join(FIELDS)}, got {field!r}")
    if channels not in CHANNELS:
        raise ExportError(f"channels must be one of {', '.join(CHANNELS)}, got {channels!r}")
    rgb = getattr(grid, field)[..., :3]
    return rgb if channels == "rgb" else luminance(rgb).astype(np.float32)


def grid_affine(grid: IlluminationGrid) -> np.ndarray:
    """(4, 4) map from grid indices (i, j, k) = (x, y, z) to world RAS+ xyz: the grid's spacing and origin."""
    affine = np.eye(4)
    affine[:3, :3] = np.diag(grid.spec.spacing)
    affine[:3, 3] = grid.spec.origin
    return affine


def export_nrrd(grid_exr_path: str | os.PathLike, out_path: str | os.PathLike, *,
                field: str = "indirect", channels: str = "rgb") -> Path:
    """Write one radiance field of a grid file as a NRRD file (gzip) in the volume's world frame.

    Parameters
    ----------
    grid_exr_path : path-like
        A grid file written by `worker.gridfile.write_grid`.
    out_path : path-like
        The .nrrd to write (replaced atomically if it exists).
    field, channels : str
        As `grid_field` takes them.

    Returns
    -------
    Path
        `out_path`.

    Notes
    -----
    Space ``right-anterior-superior``; ``space directions`` the grid's spacing along x, y, z and
    ``space origin`` the world xyz of grid point (0, 0, 0). RGB is the file's fastest axis (kind
    ``RGB-color``, space direction ``none``), then x, y, z; luminance is a plain 3D scalar volume.
    Key-value fields name the field, the unit and the baked isovalues.

    Raises
    ------
    GridFileError
        If the grid file cannot be read.
    ExportError
        If the output folder does not exist, or `field` / `channels` is unknown.
    """
    import nrrd

    g, out = _read_for_export(grid_exr_path, out_path)
    values = grid_field(g.grid, field, channels)
    spec = g.grid.spec
    directions = np.diag(spec.spacing)
    kinds = ["domain"] * 3
    if values.ndim == 4:
        directions = np.vstack([np.full((1, 3), np.nan), directions])
        kinds = ["RGB-color"] + kinds
    header = {"space": "right-anterior-superior", "space directions": directions,
              "space origin": np.asarray(spec.origin, np.float64), "kinds": kinds, "encoding": "gzip",
              "illumgrid field": f"{field} radiance, {channels}", "illumgrid units": _UNITS,
              "illumgrid isovalues": " ".join(repr(float(v)) for v in g.isovalues)}
    # The C-order (z, y, x[, c]) array reversed is the NRRD's fastest-first axis order, no copy.
    return write_atomic(out, lambda tmp: nrrd.write(str(tmp), values.T, header, index_order="F"))


def export_nifti(grid_exr_path: str | os.PathLike, out_path: str | os.PathLike, *,
                 field: str = "indirect", channels: str = "rgb") -> Path:
    """Write one radiance field of a grid file as NIfTI-1 (.nii, or gzip with .nii.gz) in the volume's world frame.

    Parameters, return value and errors as `export_nrrd`'s, for a `out_path` ending in .nii or
    .nii.gz (an ExportError otherwise).

    Notes
    -----
    The sform and qform (code "scanner") are the `grid_affine`: voxel (i, j, k) sits at world
    RAS+ ``origin + (i, j, k) * spacing``. RGB is stored as NIfTI's vector layout, shape
    (x, y, z, 1, 3) with intent ``vector``; luminance as a 3D scalar volume. Units mm, as the
    volume's world units are for medical volumes; ``descrip`` names the field.
    """
    import nibabel as nib

    if not str(out_path).lower().endswith((".nii", ".nii.gz")):
        raise ExportError(f"a NIfTI file's name ends in .nii or .nii.gz, got {Path(out_path).name}")
    g, out = _read_for_export(grid_exr_path, out_path)
    values = grid_field(g.grid, field, channels)
    xyz = values.transpose(2, 1, 0, 3)[:, :, :, None, :] if values.ndim == 4 else values.transpose(2, 1, 0)
    affine = grid_affine(g.grid)
    img = nib.Nifti1Image(xyz, affine)
    img.header.set_sform(affine, code="scanner")
    img.header.set_qform(affine, code="scanner")
    img.header.set_xyzt_units("mm")
    if values.ndim == 4:
        img.header.set_intent("vector")
    img.header["descrip"] = f"illumgrid {field} radiance {channels}".encode()[:80]
    body = img.to_bytes()
    return write_atomic(out, gzip.compress(body, 6) if out.name.lower().endswith(".gz") else body)
