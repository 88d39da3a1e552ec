"""Export a grid file to formats other tools read: VTK ImageData XML (.vti) for ParaView / PyVista.

The .vti is written here directly (no vtk needed): one `ImageData` piece whose points are the
illumination grid's points, in world xyz, with the radiance arrays as point data and the bake's
volume frame and isovalues as field data, raw little-endian binary in an appended block.
"""
from __future__ import annotations

import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from illumgrid.worker.files import write_atomic
from illumgrid.worker.gridfile import read_grid


class ExportError(ValueError):
    """A grid that cannot be exported as asked."""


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
    g = read_grid(grid_exr_path)
    out = Path(out_vti_path)
    if not out.parent.is_dir():
        raise ExportError(f"cannot write {out}: folder {out.parent} does not exist")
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
