"""One level set of the volume as a triangle mesh in world coordinates, and the points the bake lights.

A level set ``L_c = {x : f(x) = c}`` is extracted with marching cubes. Its normals point out of
the solid side: along ``-grad f``, out of the region ``f > c`` (out of a bright blob in a CT or
MRI volume), or with ``solid="below"`` along ``+grad f``, out of ``f < c`` (a distance field, low
inside its shape); every face winds counter-clockwise seen from the side its normals point to.

The bake extracts at the resolution its grid needs, not the volume's (`ExtractionVolume`): the
mesh only shadows and reflects light for the tracer and carries the representative points whose
radiance is splatted into grid cells, so samples finer than ``EXTRACTION_FRACTION`` of a grid
cell buy nothing but cost. Where the volume's spacing is finer, it is block-averaged by a whole
step per axis (`extraction_step`, `block_mean`): the coarse spacing stays at most that fraction of
a grid cell, so every cell still holds several vertices. And marching cubes visits only the bricks
of ``BRICK`` cells that the isovalue crosses (min/max per brick, `BrickRanges`): within the box
that spans them, which gives the very mesh of a whole-volume pass.
"""
from __future__ import annotations

import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from skimage.measure import marching_cubes

from illumgrid.worker.volume import Volume

if TYPE_CHECKING:
    from illumgrid.worker.grid import GridSpec

EXTRACTION_FRACTION = 0.5
"""The bake's level sets are extracted from samples at most this fraction of a grid cell apart."""
BRICK = 16
"""Cells per brick edge of the min/max table that lets marching cubes skip uncrossed bricks."""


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
        Unit normals out of the solid side, world xyz: along ``-grad f`` (out of the region
        ``f > c``), or ``+grad f`` for a level set extracted with ``solid="below"``.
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


@dataclass(frozen=True, eq=False)
class BrickRanges:
    """Value range of each brick of ``brick``^3 marching-cubes cells of a volume.

    Brick ``(a, b, c)`` (z, y, x) holds the cells whose first corner is sample
    ``[a*brick : (a+1)*brick, ...]``; its range covers their corners, the samples
    ``[a*brick : (a+1)*brick + 1, ...]``. NaN samples are left out.

    Attributes
    ----------
    lo, hi : ndarray, float32, shape (Bz, By, Bx)
        Smallest and largest sample per brick, in value units (NaN where a brick has none).
    brick : int
        Cells per brick edge.
    """

    lo: np.ndarray
    hi: np.ndarray
    brick: int

    def crossed(self, c: float) -> np.ndarray:
        """Bricks (Bz, By, Bx) whose range holds ``c``: the only ones marching cubes can cut."""
        return (self.lo <= c) & (c <= self.hi)

    def crossed_box(self, c: float, shape_zyx) -> tuple[slice, slice, slice] | None:
        """The samples (z, y, x slices) spanning every brick ``c`` crosses; None if it crosses none."""
        crossed = np.argwhere(self.crossed(c))
        if crossed.size == 0:
            return None
        lo = crossed.min(axis=0) * self.brick
        hi = np.minimum((crossed.max(axis=0) + 1) * self.brick + 1, shape_zyx)
        return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))


def brick_ranges(values: np.ndarray, brick: int = BRICK) -> BrickRanges:
    """Min and max of every brick of ``brick`` cells per edge (see `BrickRanges`), a z row at a time."""
    counts = [max(1, -(-(n - 1) // brick)) for n in values.shape]
    lo = np.empty(counts, np.float32)
    hi = np.empty(counts, np.float32)

    def fold(plane: np.ndarray, ufunc) -> np.ndarray:
        """ufunc over the (y, x) bricks of a (H, W) plane, each with its far row and column."""
        for axis, nb in ((0, counts[1]), (1, counts[2])):
            starts = np.arange(nb) * brick
            out = ufunc.reduceat(plane, starts, axis=axis)  # [start_i, start_i+1), the last to the end
            head = (slice(0, nb - 1), slice(None)) if axis == 0 else (slice(None), slice(0, nb - 1))
            out[head] = ufunc(out[head], np.take(plane, starts[1:], axis=axis))  # the shared corners
            plane = out
        return plane

    for a in range(counts[0]):  # fmin / fmax pass NaN over; an all-NaN brick stays NaN
        row = values[a * brick: (a + 1) * brick + 1]
        lo[a], hi[a] = fold(np.fmin.reduce(row, axis=0), np.fmin), fold(np.fmax.reduce(row, axis=0), np.fmax)
    return BrickRanges(lo=lo, hi=hi, brick=brick)


def extraction_step(volume_spacing, cell_spacing, fraction: float = EXTRACTION_FRACTION) -> tuple[int, int, int]:
    """Samples to average per block along x, y, z so the coarse spacing is at most ``fraction`` of a cell.

    The largest whole step ``s`` with ``s * volume_spacing <= fraction * cell_spacing`` per axis,
    at least 1 (a volume already that coarse is used as it is).

    Parameters
    ----------
    volume_spacing, cell_spacing : sequence of 3 floats
        The volume's sample spacing and the illumination grid's spacing, world units, x y z.
    fraction : float
    """
    ratio = fraction * np.asarray(cell_spacing, np.float64) / np.asarray(volume_spacing, np.float64)
    return tuple(int(max(1, np.floor(r + 1e-9))) for r in ratio)


def block_mean(volume: Volume, step, threads: int = 2) -> Volume:
    """The volume averaged over blocks of ``step`` (x, y, z) samples, placed at the blocks' centres.

    Only whole blocks are kept: up to ``step - 1`` samples at the far end of an axis are dropped,
    and the coarse samples span ``(step - 1) / 2`` fine samples less at either end. Averaged in z
    slabs (float64 sums) on `threads` threads, so the temporaries stay a slab of blocks per thread.

    Returns
    -------
    Volume
        Spacing ``step * spacing``; a volume with ``step`` all 1 is returned as it is.
    """
    sx, sy, sz = (int(s) for s in step)
    if (sx, sy, sz) == (1, 1, 1):
        return volume
    d, h, w = volume.values.shape
    nz, ny, nx = max(1, d // sz), max(1, h // sy), max(1, w // sx)
    sz, sy, sx = min(sz, d), min(sy, h), min(sx, w)
    out = np.empty((nz, ny, nx), np.float32)
    rows = max(1, (1 << 22) // (h * w * sz))  # coarse z rows per slab, about 4 M fine samples

    def rows_from(a: int) -> None:
        b = min(nz, a + rows)
        slab = volume.values[a * sz: b * sz, : ny * sy, : nx * sx]
        out[a:b] = slab.reshape(b - a, sz, ny, sy, nx, sx).mean(axis=(1, 3, 5), dtype=np.float64)

    with ThreadPoolExecutor(max_workers=threads) as pool:  # numpy's reductions release the GIL
        list(pool.map(rows_from, range(0, nz, rows)))
    spacing = np.asarray(volume.spacing) * (sx, sy, sz)
    origin = np.asarray(volume.origin) + 0.5 * (np.asarray((sx, sy, sz)) - 1) * np.asarray(volume.spacing)
    return Volume(out, spacing=tuple(spacing), origin=tuple(origin))


@dataclass(frozen=True, eq=False)
class ExtractionVolume:
    """What the bake extracts its level sets from: the volume at the grid's resolution, and its bricks.

    Attributes
    ----------
    volume : Volume
        The volume, block-averaged by ``step`` (world xyz frame of the original).
    step : tuple of 3 ints
        Samples averaged per block along x, y, z (all 1: the original volume).
    bricks : BrickRanges
        Min/max per brick of ``volume``.
    """

    volume: Volume
    step: tuple[int, int, int]
    bricks: BrickRanges

    @classmethod
    def prepare(cls, volume: Volume, step=(1, 1, 1), brick: int = BRICK) -> "ExtractionVolume":
        coarse = block_mean(volume, step)
        return cls(volume=coarse, step=tuple(int(s) for s in step), bricks=brick_ranges(coarse.values, brick))

    def expected_cost(self, c: float) -> int:
        """Bricks the level set ``f = c`` crosses: a proxy of its extraction and tracing work."""
        return int(np.count_nonzero(self.bricks.crossed(c)))

    def extract(self, c: float, *, solid: str = "above") -> LevelSet | None:
        """The level set ``f = c`` of the coarse volume, marching only the box of crossed bricks."""
        return extract_level_set(self.volume, c, bricks=self.bricks, solid=solid)


def extract_level_set(volume: Volume, c: float, *, bricks: BrickRanges | None = None,
                      solid: str = "above") -> LevelSet | None:
    """Extract the level set ``f = c`` with marching cubes.

    Parameters
    ----------
    volume : Volume
    c : float
        Isovalue, in the volume's value units.
    bricks : BrickRanges, optional
        The volume's brick ranges (`brick_ranges`): marching cubes then visits only the box
        spanning the bricks ``c`` crosses, and makes the same faces as a pass over the whole
        volume, with vertices equal to float32 rounding. Without it, the whole volume is marched
        (the reference path).
    solid : {"above", "below"}
        The side that is the object (`SceneSettings.solid`): the normals point out of ``f > c``
        (above) or out of ``f < c`` (below), and the faces wind to match.

    Returns
    -------
    LevelSet or None
        None when the level set is empty (``c`` outside the data range, or no triangle
        of non-zero area).
    """
    values = volume.values
    box = (slice(None),) * 3
    if bricks is None:
        finite = values[np.isfinite(values)]
        if finite.size == 0 or not (finite.min() < c < finite.max()):
            return None
        value_scale = float(np.abs(finite).max())
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN volume
            lo, hi = np.nanmin(bricks.lo), np.nanmax(bricks.hi)
        if not (lo < c < hi):
            return None
        # skimage's own `mask` still classifies every cell (measured: no faster), so crop instead
        box = bricks.crossed_box(c, values.shape)
        value_scale = float(max(abs(lo), abs(hi)))
    sx, sy, sz = volume.spacing
    verts_zyx, faces, normals_zyx, _ = marching_cubes(
        values[box], level=float(c), spacing=(sz, sy, sx), allow_degenerate=True
    )
    if faces.shape[0] == 0:
        return None
    corner = np.asarray([b.start or 0 for b in box]) * (sz, sy, sx)  # the box's first sample, z y x
    vertices = (verts_zyx[:, ::-1] + (corner[::-1] + np.asarray(volume.origin))).astype(np.float32)
    faces = faces.astype(np.int32)

    grad = gradient_at(volume, vertices)
    grad_mag = np.linalg.norm(grad, axis=1)
    # Where the one-voxel difference vanishes (a saddle, a plateau edge) skimage's own
    # gradient normal, also along -grad f, is the best we have.
    fallback = normals_zyx[:, ::-1]
    flat = grad_mag <= 1e-12 * max(1.0, value_scale)
    normals = np.where(flat[:, None], fallback, -grad / np.where(flat, 1.0, grad_mag)[:, None])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    if solid == "below":
        normals = -normals
    elif solid != "above":
        raise ValueError(f"solid must be 'above' or 'below', got {solid!r}")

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


def extraction_source(coarse: Volume, step) -> ExtractionVolume:
    """The `ExtractionVolume` of a volume whose block mean by `step` is `coarse` (its bricks'
    ranges made here): what a process needs to extract and light any of the plan's level sets."""
    return ExtractionVolume(volume=coarse, step=tuple(int(s) for s in step), bricks=brick_ranges(coarse.values))
