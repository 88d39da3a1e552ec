"""The illumination grid (paper section 3.2): scatter level-set radiance samples onto grid points.

Grid point ``(k, j, i)`` sits at world ``origin + (i, j, k) * spacing`` (xyz); the corner
points lie on the volume's bounding box. Arrays on the grid are C-order ``(D, H, W, C)`` =
(z, y, x, channel), the layout ``texImage3D`` takes, with texel centres on grid points.

Two scattered-data interpolators:

- ``shepard``: the paper's Shepard (inverse-distance) interpolation over every sample.
- ``bracket``: at grid point ``x`` take ``f(x)``, find the two baked isovalues bracketing it,
  interpolate by inverse distance within each of those two level sets only and blend the two
  linearly in value. Level sets that nearly touch in space but lie far apart in value do not
  leak into each other.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

from illumgrid.worker.volume import Volume

_QUERY_CHUNK = 1 << 17  # grid points per KD-tree query: bounds the (chunk, k) temporaries


class GridError(ValueError):
    """Inputs to the grid that cannot be interpolated (shape mismatch, unknown method)."""


@dataclass(frozen=True)
class GridSpec:
    """Placement of the illumination grid in world coordinates.

    Attributes
    ----------
    dims_xyz : tuple of 3 ints
        Grid points along x, y, z (``W, H, D``).
    origin : tuple of 3 floats
        World xyz of grid point ``(0, 0, 0)``.
    spacing : tuple of 3 floats
        World distance between neighbouring grid points along x, y, z.
    """

    dims_xyz: tuple[int, int, int]
    origin: tuple[float, float, float]
    spacing: tuple[float, float, float]

    def __post_init__(self):
        object.__setattr__(self, "dims_xyz", tuple(int(d) for d in self.dims_xyz))
        object.__setattr__(self, "origin", tuple(float(o) for o in self.origin))
        object.__setattr__(self, "spacing", tuple(float(s) for s in self.spacing))
        if min(self.dims_xyz) < 1 or min(self.spacing) <= 0.0:
            raise GridError(f"grid needs dims >= 1 and spacing > 0, got {self.dims_xyz}, {self.spacing}")

    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape ``(D, H, W)`` (z, y, x)."""
        w, h, d = self.dims_xyz
        return (d, h, w)

    @property
    def size(self) -> int:
        """Number of grid points."""
        return int(np.prod(self.dims_xyz))

    @property
    def cell(self) -> float:
        """The grid's cell size in world units: its largest spacing."""
        return max(self.spacing)

    def to_dict(self) -> dict:
        """JSON-ready form: ``dims_xyz``, ``origin``, ``spacing`` as lists (xyz)."""
        return {"dims_xyz": list(self.dims_xyz), "origin": list(self.origin), "spacing": list(self.spacing)}

    @classmethod
    def from_dict(cls, d: dict) -> GridSpec:
        """Inverse of ``to_dict``."""
        return cls(tuple(d["dims_xyz"]), tuple(d["origin"]), tuple(d["spacing"]))

    def points(self, flat_index: np.ndarray | None = None) -> np.ndarray:
        """World xyz (n, 3) float64 of grid points given by C-order flat indices (all if None)."""
        if flat_index is None:
            flat_index = np.arange(self.size)
        kji = np.stack(np.unravel_index(flat_index, self.shape), axis=1)
        return np.asarray(self.origin) + kji[:, ::-1] * np.asarray(self.spacing)


def grid_spec_for(volume: Volume, resolution: int = 64) -> GridSpec:
    """The grid covering the volume's bounding box with ``resolution`` points along its longest axis.

    The other axes get as many points as keep their spacing at most the longest axis's; the
    corner points lie on the bounding box. A flat axis (one voxel) gets one grid point.

    Parameters
    ----------
    volume : Volume
    resolution : int
        Grid points along the longest axis of the bounding box (>= 2).

    Returns
    -------
    GridSpec
    """
    if resolution < 2:
        raise GridError(f"resolution must be >= 2, got {resolution}")
    lo, hi = volume.bounds()
    extent = hi - lo
    longest = float(extent.max())
    if longest <= 0.0:
        return GridSpec((1, 1, 1), tuple(lo), tuple(volume.spacing))
    cell = longest / (resolution - 1)
    dims = np.where(extent > 0, np.ceil(extent / cell - 1e-9).astype(int) + 1, 1)
    dims[np.argmax(extent)] = resolution
    spacing = np.where(dims > 1, extent / np.maximum(dims - 1, 1), cell)
    return GridSpec(tuple(dims), tuple(lo), tuple(spacing))


@dataclass(frozen=True, eq=False)
class IlluminationGrid:
    """The baked grid: total radiance and its indirect part, alpha = confidence.

    Attributes
    ----------
    total : ndarray, float32, shape (D, H, W, 4)
        RGB total exitant radiance (W/(sr m^2), scene units) of the level set through each
        grid point; A the confidence in [0, 1].
    indirect : ndarray, float32, shape (D, H, W, 4)
        RGB indirect part alone; A the same confidence.
    spec : GridSpec
    """

    total: np.ndarray
    indirect: np.ndarray
    spec: GridSpec

    def __post_init__(self):
        shape = self.spec.shape + (4,)
        for name in ("total", "indirect"):
            a = np.ascontiguousarray(getattr(self, name), dtype=np.float32)
            if a.shape != shape:
                raise GridError(f"{name} has shape {a.shape}, the grid needs {shape}")
            object.__setattr__(self, name, a)

    @classmethod
    def from_rgb(cls, total_rgb, indirect_rgb, confidence, spec: GridSpec) -> IlluminationGrid:
        """Build from (D, H, W, 3) radiance arrays and a (D, H, W) confidence."""
        alpha = np.asarray(confidence, dtype=np.float32)[..., None]
        return cls(
            total=np.concatenate([np.asarray(total_rgb, np.float32), alpha], axis=-1),
            indirect=np.concatenate([np.asarray(indirect_rgb, np.float32), alpha], axis=-1),
            spec=spec,
        )


def confidence_from_distance(distance: np.ndarray, cell: float, full: float = 1.0, zero: float = 3.0) -> np.ndarray:
    """Confidence in [0, 1] of a grid value whose nearest sample lies ``distance`` away.

    1 up to ``full`` grid cells, falling smoothly (smoothstep) to 0 at ``zero`` cells (at
    least half a cell beyond ``full``); 0 at infinite distance.
    """
    zero = max(zero, full + 0.5)
    t = np.clip((np.asarray(distance) / cell - full) / (zero - full), 0.0, 1.0)
    return (1.0 - t * t * (3.0 - 2.0 * t)).astype(np.float32)


def splat_to_grid(
    points: np.ndarray,
    values: np.ndarray | dict[str, np.ndarray],
    level_index: np.ndarray,
    isovalues: np.ndarray,
    volume: Volume,
    spec: GridSpec,
    method: Literal["bracket", "shepard"] = "bracket",
    *,
    k: int = 8,
    power: float = 2.0,
    radius: float | None = None,
    smoothing: float = 0.0,
) -> tuple[np.ndarray | dict[str, np.ndarray], np.ndarray]:
    """Interpolate radiance samples on level sets onto the grid points.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Sample positions, world xyz.
    values : ndarray (N, C) or dict of name -> ndarray (N, C_name)
        Radiance (or any quantity) at the samples.
    level_index : ndarray of int, shape (N,)
        Index into ``isovalues`` of the level set each sample lies on.
    isovalues : ndarray, shape (L,)
        Baked isovalues, ascending, in the volume's value units.
    volume : Volume
        The scalar field, for ``f(x)`` at grid points (``bracket``).
    spec : GridSpec
    method : {"bracket", "shepard"}
    k : int
        Nearest samples per interpolation (per level set for ``bracket``).
    power : float
        Inverse-distance weight exponent ``w = 1 / d**power``.
    smoothing : float
        World distance ``h`` added to every sample distance, ``w = 1 / (d**2 + h**2)**(power/2)``.
        With 0 (the paper's Shepard) the sample nearest a grid point dominates and its Monte
        Carlo noise goes into the grid unaveraged; about one cell averages the ``k`` nearest.
    radius : float, optional
        Only samples within this world distance are blended; default three grid cells.
        Confidence falls from 1 at one cell to 0 at ``radius``. A grid point with no sample
        in reach gets confidence 0 and the value of the nearest grid point that has one.

    Returns
    -------
    values_grid : ndarray (D, H, W, C) float32, or dict of such
        Same form as ``values``.
    confidence : ndarray, float32, shape (D, H, W)
        In [0, 1]: 1 within one cell of a sample, 0 at ``radius`` and beyond (see
        ``confidence_from_distance``); for ``bracket`` the value-blend of the two levels'.

    Raises
    ------
    GridError
        On mismatched shapes or an unknown method.
    """
    names, table = _as_table(values)
    points = np.asarray(points, dtype=np.float64)
    level_index = np.asarray(level_index, dtype=np.int64)
    isovalues = np.asarray(isovalues, dtype=np.float64)
    n = points.shape[0]
    if points.shape != (n, 3) or table.shape[0] != n or level_index.shape != (n,):
        raise GridError(f"points {points.shape}, values {table.shape}, level_index {level_index.shape} disagree")
    if n and (level_index.min() < 0 or level_index.max() >= isovalues.size):
        raise GridError(f"level_index out of range for {isovalues.size} isovalues")
    if radius is None:
        radius = 3.0 * spec.cell

    if n == 0:
        out = np.zeros((spec.size, table.shape[1]), np.float32)
        conf = np.zeros(spec.size, np.float32)
    elif method == "shepard":
        out, conf = _shepard(points, table, spec, k, power, radius, smoothing)
    elif method == "bracket":
        out, conf = _bracket(points, table, level_index, isovalues, volume, spec, k, power, radius, smoothing)
    else:
        raise GridError(f"unknown splat method {method!r}; use 'bracket' or 'shepard'")
    out = out.reshape(spec.shape + (table.shape[1],))
    return _from_table(names, values, out), conf.reshape(spec.shape)


def _as_table(values) -> tuple[list[tuple[str, int]] | None, np.ndarray]:
    """Stack a dict of (N, C_i) arrays into one (N, sum C_i) table, remembering the split."""
    if isinstance(values, dict):
        arrays = [_as_columns(v) for v in values.values()]
        names = [(name, a.shape[1]) for name, a in zip(values, arrays)]
        return names, np.concatenate(arrays, axis=1)
    return None, _as_columns(values)


def _as_columns(a) -> np.ndarray:
    """(N,) or (N, C) as float32 (N, C)."""
    a = np.asarray(a, dtype=np.float32)
    return a[:, None] if a.ndim == 1 else a


def _from_table(names, values, out):
    if names is None:
        return out if np.ndim(values) > 1 else out[..., 0]
    split = np.cumsum([c for _, c in names])[:-1]
    return {name: part for (name, _), part in zip(names, np.split(out, split, axis=-1))}


def _idw(tree: cKDTree, table: np.ndarray, queries: np.ndarray, k: int, power: float, radius: float,
         smoothing: float = 0.0):
    """Inverse-distance weighted values (q, C) and nearest-sample distance (q,) at query points.

    Queries with no sample within ``radius`` get value 0 and distance inf: an unbounded
    query from far away costs tens of times a bounded one (see ``_fill_unreached``).
    """
    k = min(k, tree.n)
    d, idx = tree.query(queries, k=k, distance_upper_bound=radius, workers=-1)
    d = d.reshape(len(queries), k)
    idx = idx.reshape(len(queries), k)
    reached = np.isfinite(d)
    # Without smoothing an exact hit dominates; unreached neighbours (index == tree.n) weigh nothing.
    d2 = np.where(reached, d, 0.0) ** 2 + smoothing * smoothing
    w = np.where(reached, 1.0 / np.maximum(d2, 1e-24) ** (0.5 * power), 0.0)
    wsum = w.sum(axis=1)
    out = np.einsum("qk,qkc->qc", w, table[np.where(reached, idx, 0)]) / np.where(wsum > 0, wsum, 1.0)[:, None]
    return out.astype(np.float32), d[:, 0]


def _fill_unreached(out: np.ndarray, reached: np.ndarray, spec: GridSpec) -> None:
    """Give grid points with no sample in reach the value of the nearest grid point with one.

    One Euclidean distance transform over the grid (world spacing) instead of a nearest-sample
    query per far grid point. Left at 0 if no grid point has a sample in reach.
    """
    if reached.all() or not reached.any():
        return
    nearest = distance_transform_edt(
        ~reached.reshape(spec.shape), sampling=spec.spacing[::-1], return_distances=False, return_indices=True
    )
    source = np.ravel_multi_index(tuple(nearest), spec.shape).ravel()
    lost = ~reached
    out[lost] = out[source[lost]]


def _shepard(points, table, spec, k, power, radius, smoothing):
    tree = cKDTree(points)
    out = np.empty((spec.size, table.shape[1]), np.float32)
    nearest = np.empty(spec.size)
    for start in range(0, spec.size, _QUERY_CHUNK):
        sl = slice(start, min(start + _QUERY_CHUNK, spec.size))
        out[sl], nearest[sl] = _idw(tree, table, spec.points(np.arange(sl.start, sl.stop)), k, power, radius,
                                    smoothing)
    _fill_unreached(out, np.isfinite(nearest), spec)
    return out, confidence_from_distance(nearest, spec.cell, zero=radius / spec.cell)


def _bracket(points, table, level_index, isovalues, volume, spec, k, power, radius, smoothing):
    present = np.unique(level_index)  # levels with samples; empty level sets bracket nothing
    c = isovalues[present]
    order = np.argsort(c)
    present, c = present[order], c[order]
    f = np.empty(spec.size)
    for start in range(0, spec.size, _QUERY_CHUNK):
        sl = slice(start, min(start + _QUERY_CHUNK, spec.size))
        f[sl] = volume.sample_trilinear(spec.points(np.arange(sl.start, sl.stop)))
    # Position among the present levels: below the first / above the last use that level only.
    lower = np.clip(np.searchsorted(c, f, side="right") - 1, 0, len(c) - 1)
    upper = np.clip(np.searchsorted(c, f, side="left"), 0, len(c) - 1)
    span = c[upper] - c[lower]
    t = np.where(span > 0, (f - c[lower]) / np.where(span > 0, span, 1.0), 0.0)

    w_lo = np.where(lower == upper, 1.0, 1.0 - t).astype(np.float32)
    w_hi = np.where(lower == upper, 0.0, t).astype(np.float32)

    trees = [cKDTree(points[level_index == level]) for level in present]  # one per level set
    tables = [table[level_index == level] for level in present]
    val = {role: np.zeros((spec.size, table.shape[1]), np.float32) for role in ("lo", "hi")}
    dist = {role: np.full(spec.size, np.inf) for role in ("lo", "hi")}
    slots = {"lo": lower, "hi": upper}

    def query(slot, q, bound):
        for start in range(0, q.size, _QUERY_CHUNK):
            part = q[start : start + _QUERY_CHUNK]
            v, d = _idw(trees[slot], tables[slot], spec.points(part), k, power, bound, smoothing)
            for role in ("lo", "hi"):
                mine = slots[role][part] == slot
                val[role][part[mine]], dist[role][part[mine]] = v[mine], d[mine]

    for slot in range(len(present)):
        query(slot, np.flatnonzero((lower == slot) | (upper == slot)), radius)
    # Between two level sets one of which is out of reach, still blend in value: look the far
    # one up without a bound. Only these few points pay for an unbounded query.
    one_missing = (lower != upper) & (np.isfinite(dist["lo"]) != np.isfinite(dist["hi"]))
    for role in ("lo", "hi"):
        for slot in range(len(present)):
            q = np.flatnonzero(one_missing & ~np.isfinite(dist[role]) & (slots[role] == slot))
            if q.size:
                query_far = _idw(trees[slot], tables[slot], spec.points(q), 1, power, np.inf)
                val[role][q], dist[role][q] = query_far

    out = w_lo[:, None] * val["lo"] + w_hi[:, None] * val["hi"]
    conf = sum(w * confidence_from_distance(dist[role], spec.cell, zero=radius / spec.cell)
               for role, w in (("lo", w_lo), ("hi", w_hi)))
    _fill_unreached(out, np.isfinite(dist["lo"]), spec)
    return out, conf.astype(np.float32)


def sample_grid(
    grid_array: np.ndarray,
    spec: GridSpec,
    points: np.ndarray,
    filter: Literal["linear", "nearest"] = "linear",
) -> np.ndarray:
    """Look up a grid at world points as a GPU 3D texture does (texel centres on grid points).

    ``linear`` is trilinear filtering with CLAMP_TO_EDGE: the continuous texel coordinate
    ``s = (x - origin) / spacing`` is clamped to ``[0, dims - 1]`` and the 8 surrounding texels
    are blended. ``nearest`` takes texel ``floor(s + 0.5)``, clamped.

    Parameters
    ----------
    grid_array : ndarray, shape (D, H, W) or (D, H, W, C)
    spec : GridSpec
    points : ndarray, shape (n, 3)
        World xyz.
    filter : {"linear", "nearest"}

    Returns
    -------
    ndarray, float32, shape (n,) or (n, C)
    """
    grid_array = np.asarray(grid_array)
    if grid_array.shape[:3] != spec.shape:
        raise GridError(f"grid array {grid_array.shape} does not match the spec's {spec.shape}")
    flat = grid_array.reshape(spec.shape + (-1,))
    dims_kji = np.asarray(spec.shape)
    s = (np.asarray(points, np.float64) - spec.origin) / np.asarray(spec.spacing)
    s = np.clip(s[:, ::-1], 0.0, dims_kji - 1)  # (k, j, i)
    if filter == "nearest":
        kji = np.minimum(np.floor(s + 0.5).astype(np.int64), dims_kji - 1)
        out = flat[kji[:, 0], kji[:, 1], kji[:, 2]].astype(np.float32)
    elif filter == "linear":
        base = np.minimum(np.floor(s).astype(np.int64), np.maximum(dims_kji - 2, 0))
        frac = s - base
        nxt = np.minimum(base + 1, dims_kji - 1)
        out = np.zeros((len(s), flat.shape[-1]), np.float64)
        for corner in range(8):  # the 8 texels of the filter footprint
            pick = [(corner >> a) & 1 for a in range(3)]
            idx = [np.where(pick[a], nxt[:, a], base[:, a]) for a in range(3)]
            w = np.prod([frac[:, a] if pick[a] else 1.0 - frac[:, a] for a in range(3)], axis=0)
            out += w[:, None] * flat[idx[0], idx[1], idx[2]]
        out = out.astype(np.float32)
    else:
        raise GridError(f"unknown filter {filter!r}; use 'linear' or 'nearest'")
    return out if grid_array.ndim == 4 else out[:, 0]
