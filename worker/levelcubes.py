"""Indirect light per baked level set, binned by surface normal: the hybrid viewer's indirect term.

The single illumination grid (``worker.grid``) holds in one texel the light of whichever level
set passes through it; where the volume's value changes fast, the eight texels around a point of
one level set belong to level sets of very different value (scalp, skull and cortex a voxel
apart), and the lookup mixes their light. Here every baked level set ``l`` gets a coarse grid of
its own, filled from its samples only, and each grid point keeps six RGB values: the indirect
radiance of nearby samples whose normals face ``+x, -x, +y, -y, +z, -z`` (an ambient cube), since
surfaces facing the floor and facing the ceiling in one cell see very different indirect light.

Evaluation at isovalue ``c`` (``c_l <= c <= c_h``, the two baked level sets with samples that
bracket it; the end one outside the baked range), world point ``x`` and unit normal ``n``::

    L(x, n) = (1 - t) A_l(x, n) + t A_h(x, n),       t = (c - c_l) / (c_h - c_l)
    A_l(x, n) = sum_b u_b(n) V_lb(x),                u_b(n) = max(0, n . a_b)^2

with ``V_lb`` the bin's grid looked up trilinearly (texel centres on grid points, clamp to edge,
as ``worker.grid.sample_grid`` and a GPU 3D texture do) and ``a_b`` the six axes; for a unit
normal the ``u_b`` sum to 1.

Arrays are C-order ``(L, D, H, W, 6, 3)``: level, z, y, x, bin, RGB; radiance in W/(sr m^2).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from illumgrid.worker.grid import GridError, GridSpec, _fill_unreached, sample_grid

AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float64)
BIN_NAMES = ("px", "nx", "py", "ny", "pz", "nz")
_CHUNK = 1 << 14  # grid points per query: bounds the (chunk, k, 6, 3) temporaries


def cube_weights(normals: np.ndarray) -> np.ndarray:
    """Bin weights ``u_b(n) = max(0, n . a_b)^2`` (n, 6), normalised to sum 1 (0 for n = 0)."""
    u = np.clip(np.asarray(normals, np.float64) @ AXES.T, 0.0, None) ** 2
    s = u.sum(axis=1, keepdims=True)
    return u / np.where(s > 0, s, 1.0)


@dataclass(frozen=True, eq=False)
class LevelCubes:
    """The per-level ambient cubes of indirect light.

    Attributes
    ----------
    values : ndarray, float32, shape (L, D, H, W, 6, 3)
        Indirect radiance per level, grid point, bin (``BIN_NAMES``) and RGB channel.
    spec : GridSpec
        Where the grid points sit (world xyz), shared by all levels.
    isovalues : ndarray, float64, shape (L,)
        Ascending, as the bake's.
    samples : ndarray, int64, shape (L,)
        Samples each level's cubes were built from; levels with none bracket nothing.
    """

    values: np.ndarray
    spec: GridSpec
    isovalues: np.ndarray
    samples: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "values", np.ascontiguousarray(self.values, np.float32))
        object.__setattr__(self, "isovalues", np.asarray(self.isovalues, np.float64).ravel())
        object.__setattr__(self, "samples", np.asarray(self.samples, np.int64).ravel())
        levels = self.isovalues.size
        if self.values.shape != (levels,) + self.spec.shape + (6, 3) or self.samples.shape != (levels,):
            raise GridError(f"level cubes {self.values.shape} with {levels} isovalues and {self.samples.shape} "
                            f"counts do not fit a {self.spec.shape} grid")


def splat_level_cubes(points: np.ndarray, normals: np.ndarray, values: np.ndarray, spec: GridSpec, *,
                      k: int = 32, smoothing: float | None = None, radius: float | None = None,
                      prior: float = 0.01) -> np.ndarray:
    """One level set's samples onto its ambient-cube grid.

    At each grid point the ``k`` nearest samples within ``radius`` get weights
    ``w = 1 / (d^2 + h^2)``, and the six bins ``V_b`` are the weighted least-squares fit of the
    cube's own evaluation to them, with a ridge toward the plain weighted mean ``m``::

        minimise  sum_i w_i |sum_b u_b(n_i) V_b - v_i|^2 + prior W sum_b |V_b - m|^2,  W = sum w

    so a bin no nearby sample faces falls back to the mean, and a sample facing between two axes
    informs both bins as the lookup will blend them (a per-bin weighted average would not: it
    measured 6.1 % against 5.5 % held-out error on the head's indirect light). Bins are clamped
    at 0. Grid points with no sample in reach take the nearest reached point's cube.

    Parameters
    ----------
    points, normals : ndarray, shape (N, 3)
        Sample positions and unit normals, world xyz.
    values : ndarray, shape (N, 3)
        Indirect radiance at the samples (W/(sr m^2)).
    spec : GridSpec
    k : int
        Nearest samples per grid point (the fit has six unknowns per channel).
    smoothing : float, optional
        ``h`` in world units; default one cell.
    radius : float, optional
        Reach in world units; default three cells.
    prior : float
        Ridge toward the mean, as a fraction of the total weight.

    Returns
    -------
    ndarray, float32, shape (D, H, W, 6, 3)
    """
    points = np.asarray(points, np.float64)
    normals = np.asarray(normals, np.float64)
    values = np.asarray(values, np.float64)
    n = points.shape[0]
    if points.shape != (n, 3) or normals.shape != (n, 3) or values.shape != (n, 3):
        raise GridError(f"points {points.shape}, normals {normals.shape}, values {values.shape} disagree")
    out = np.zeros((spec.size, 6, 3), np.float32)
    if n == 0:
        return out.reshape(spec.shape + (6, 3))
    h = spec.cell if smoothing is None else smoothing
    radius = 3.0 * spec.cell if radius is None else radius
    k = min(k, n)
    tree = cKDTree(points)
    u_all = cube_weights(normals)
    reached = np.zeros(spec.size, bool)
    for start in range(0, spec.size, _CHUNK):
        sl = slice(start, min(start + _CHUNK, spec.size))
        d, j = tree.query(spec.points(np.arange(sl.start, sl.stop)), k=k, distance_upper_bound=radius, workers=-1)
        d, j = d.reshape(-1, k), j.reshape(-1, k)
        ok = np.isfinite(d)
        j = np.where(ok, j, 0)
        w = np.where(ok, 1.0 / (np.where(ok, d, 0.0) ** 2 + h * h + 1e-30), 0.0)
        W = w.sum(axis=1)
        v = values[j]  # (q, k, 3)
        mean = np.einsum("qk,qkc->qc", w, v) / np.where(W > 0, W, 1.0)[:, None]
        u = u_all[j]  # (q, k, 6)
        ridge = np.where(W > 0, prior * W, 1.0)[:, None, None]  # unreached points: V = m = 0
        A = np.einsum("qk,qka,qkb->qab", w, u, u) + ridge * np.eye(6)
        rhs = np.einsum("qk,qka,qkc->qac", w, u, v) + ridge * mean[:, None, :]
        out[sl] = np.clip(np.linalg.solve(A, rhs), 0.0, None)
        reached[sl] = W > 0
    flat = out.reshape(spec.size, 18)
    _fill_unreached(flat, reached, spec)
    return flat.reshape(spec.shape + (6, 3))


def bracket_levels(isovalues: np.ndarray, samples: np.ndarray, isovalue: float) -> tuple[int, int, float]:
    """The two baked levels with samples that bracket ``isovalue``, and the blend ``t`` of the upper.

    Outside the range of those levels, the end one with ``t = 0``. Raises GridError if no level
    has samples.
    """
    present = np.flatnonzero(np.asarray(samples) > 0)
    if present.size == 0:
        raise GridError("no baked level set has samples")
    c = np.asarray(isovalues, np.float64)[present]
    hi = int(np.searchsorted(c, isovalue, side="left"))
    if hi == 0:
        return int(present[0]), int(present[0]), 0.0
    if hi == present.size:
        return int(present[-1]), int(present[-1]), 0.0
    lo = hi - 1
    span = c[hi] - c[lo]
    t = float((isovalue - c[lo]) / span) if span > 0 else 0.0
    return int(present[lo]), int(present[hi]), t


def sample_level_cubes(cubes: LevelCubes, isovalue: float, points: np.ndarray, normals: np.ndarray,
                       blend: float | None = None) -> np.ndarray:
    """Indirect radiance (n, 3) float32 at world points with unit normals on the level set ``isovalue``.

    ``blend``, if given, replaces the linear blend ``t`` between the two bracketing levels.
    """
    lo, hi, t = bracket_levels(cubes.isovalues, cubes.samples, isovalue)
    if blend is not None and lo != hi:
        t = float(blend)
    u = cube_weights(normals)

    def at(level):
        v = sample_grid(cubes.values[level].reshape(cubes.spec.shape + (18,)), cubes.spec, points)
        return np.einsum("nb,nbc->nc", u, v.reshape(-1, 6, 3))

    out = at(lo) if t == 0.0 or lo == hi else (1.0 - t) * at(lo) + t * at(hi)
    return out.astype(np.float32)
