"""One level set of the volume as a triangle mesh in world coordinates, and the points the bake lights.

A level set ``L_c = {x : f(x) = c}`` is extracted with marching cubes. Its normals follow
``-grad f``: they point out of the region ``f > c`` (out of a bright blob in a CT or MRI volume),
and every face winds counter-clockwise seen from the side its normals point to.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from skimage.measure import marching_cubes

from illumgrid.worker.volume import Volume

if TYPE_CHECKING:
    from illumgrid.worker.grid import GridSpec


@dataclass(frozen=True, eq=False)
class LevelSet:
    """A triangulated level set ``f = isovalue``.

    Attributes
    ----------
    isovalue : float
        The value ``c`` of the level set, in the volume's value units.
    vertices : ndarray, float32, shape (n, 3)
        Vertex positions, world xyz.
    faces : ndarray, int32, shape (m, 3)
        Vertex indices, counter-clockwise seen from the side the normals point to.
    normals : ndarray, float32, shape (n, 3)
        Unit normals along ``-grad f`` (out of the region ``f > c``), world xyz.
    grad_mag : ndarray, float32, shape (n,)
        ``|grad f|`` at the vertices, in value units per world unit.
    """

    isovalue: float
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    grad_mag: np.ndarray


def gradient_at(volume: Volume, points: np.ndarray) -> np.ndarray:
    """Gradient of the trilinear volume at world points, by central differences one voxel wide.

    Differencing the trilinear interpolant one voxel either side equals trilinearly
    interpolating the grid's central-difference gradient, so this needs no gradient volume.

    Parameters
    ----------
    volume : Volume
    points : ndarray, shape (n, 3)
        World xyz.

    Returns
    -------
    ndarray, float32, shape (n, 3)
        ``grad f`` in value units per world unit, world xyz components.
    """
    points = np.asarray(points, dtype=np.float64)
    spacing = np.asarray(volume.spacing)
    grad = np.empty(points.shape, dtype=np.float32)
    for axis in range(3):  # three axes, each a whole-array lookup
        step = np.zeros(3)
        step[axis] = spacing[axis]
        ahead = volume.sample_trilinear(points + step)
        behind = volume.sample_trilinear(points - step)
        grad[:, axis] = (ahead - behind) / (2.0 * spacing[axis])
    return grad


def extract_level_set(volume: Volume, c: float) -> LevelSet | None:
    """Extract the level set ``f = c`` with marching cubes.

    Parameters
    ----------
    volume : Volume
    c : float
        Isovalue, in the volume's value units.

    Returns
    -------
    LevelSet or None
        None when the level set is empty (``c`` outside the data range, or no triangle
        of non-zero area).
    """
    values = volume.values
    finite = values[np.isfinite(values)]
    if finite.size == 0 or not (finite.min() < c < finite.max()):
        return None
    sx, sy, sz = volume.spacing
    verts_zyx, faces, normals_zyx, _ = marching_cubes(
        values, level=float(c), spacing=(sz, sy, sx), allow_degenerate=True
    )
    vertices = (verts_zyx[:, ::-1] + np.asarray(volume.origin)).astype(np.float32)
    faces = faces.astype(np.int32)

    grad = gradient_at(volume, vertices)
    grad_mag = np.linalg.norm(grad, axis=1)
    # Where the one-voxel difference vanishes (a saddle, a plateau edge) skimage's own
    # gradient normal, also along -grad f, is the best we have.
    fallback = normals_zyx[:, ::-1]
    flat = grad_mag <= 1e-12 * max(1.0, float(np.abs(finite).max()))
    normals = np.where(flat[:, None], fallback, -grad / np.where(flat, 1.0, grad_mag)[:, None])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)

    faces = _drop_degenerate(vertices, faces)
    if faces.shape[0] == 0:
        return None
    faces = _orient_faces(vertices, faces, normals)
    return LevelSet(
        isovalue=float(c),
        vertices=vertices,
        faces=faces,
        normals=normals.astype(np.float32),
        grad_mag=grad_mag.astype(np.float32),
    )


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unnormalised face normals ``(v1 - v0) x (v2 - v0)``, length twice the area, world xyz."""
    v = vertices.astype(np.float64)
    return np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])


def _drop_degenerate(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces with non-zero area (marching cubes emits some with collapsed corners)."""
    area2 = np.linalg.norm(face_normals(vertices, faces), axis=1)
    return faces[area2 > 0.0]


def _orient_faces(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Re-wind faces whose geometric normal disagrees with their vertices' mean normal."""
    mean_normal = normals[faces].sum(axis=1)
    flip = np.einsum("ij,ij->i", face_normals(vertices, faces), mean_normal) < 0.0
    out = faces.copy()
    out[flip, 1], out[flip, 2] = faces[flip, 2], faces[flip, 1]
    return out


def representative_points(level_set: LevelSet, grid_spec: GridSpec) -> np.ndarray:
    """One vertex per occupied illumination-grid cell: the one nearest the cell's grid point.

    A cell is a texel of the illumination grid: the box within half a grid spacing of a
    grid point (texel centres sit on grid points), so its centre is the grid point itself.

    Parameters
    ----------
    level_set : LevelSet
    grid_spec : GridSpec
        The illumination grid (world xyz origin and spacing).

    Returns
    -------
    ndarray, int64, shape (p,)
        Indices into ``level_set.vertices``, sorted ascending, one per occupied cell.
    """
    vertices = level_set.vertices.astype(np.float64)
    if vertices.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    origin = np.asarray(grid_spec.origin)
    spacing = np.asarray(grid_spec.spacing)
    dims = np.asarray(grid_spec.dims_xyz)
    s = (vertices - origin) / spacing
    cell = np.clip(np.rint(s), 0, dims - 1).astype(np.int64)
    cell_id = np.ravel_multi_index(cell[:, ::-1].T, tuple(dims[::-1]))
    d2 = np.sum((s - cell) ** 2 * spacing**2, axis=1)
    order = np.lexsort((d2, cell_id))
    _, first = np.unique(cell_id[order], return_index=True)
    return np.sort(order[first])
