"""The scalar volume as the bake sees it: values on a regular grid placed in world coordinates."""
from __future__ import annotations

import hashlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Iterable

import numpy as np

SLAB_SAMPLES = 1 << 24
"""Samples per slab of a pass over a volume (64 MiB of float32)."""


@dataclass(frozen=True, eq=False)
class Volume:
    """A 3D scalar field sampled on a regular grid.

    Attributes
    ----------
    values : ndarray, float32, shape (D, H, W)
        C-order samples indexed ``values[k, j, i]`` = (z, y, x).
    spacing : tuple of 3 floats
        Distance between neighbouring samples along x, y, z, in world units.
    origin : tuple of 3 floats
        World position (x, y, z) of sample ``values[0, 0, 0]``.
    """

    values: np.ndarray
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        v = np.ascontiguousarray(self.values, dtype=np.float32)
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "spacing", tuple(float(s) for s in self.spacing))
        object.__setattr__(self, "origin", tuple(float(o) for o in self.origin))

    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        """Sample counts along x, y, z."""
        d, h, w = self.values.shape
        return (w, h, d)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space bounding box (lo, hi) of the sample positions, xyz."""
        lo = np.asarray(self.origin, dtype=np.float64)
        hi = lo + (np.asarray(self.shape_xyz) - 1) * np.asarray(self.spacing)
        return lo, hi

    def world_to_index(self, points: np.ndarray) -> np.ndarray:
        """Continuous voxel indices (k, j, i) of world points (n, 3) xyz."""
        ijk = (np.asarray(points, dtype=np.float64) - self.origin) / self.spacing
        return ijk[:, ::-1]

    def sample_trilinear(self, points: np.ndarray) -> np.ndarray:
        """Trilinearly interpolated values at world points (n, 3) xyz; clamped at the border."""
        from scipy.ndimage import map_coordinates

        kji = self.world_to_index(points).T
        return map_coordinates(self.values, kji, order=1, mode="nearest").astype(np.float32)

    def content_hash(self) -> str:
        """Stable hex digest of values, spacing and origin."""
        return hash_volume_slabs(self.values.shape, self.spacing, self.origin, [self.values])


def hash_volume_slabs(shape_zyx, spacing, origin, slabs: Iterable[np.ndarray]) -> str:
    """`Volume.content_hash` of a volume given as consecutive z slabs, without joining them.

    Parameters
    ----------
    shape_zyx : tuple of 3 ints
        The whole volume's shape (D, H, W).
    spacing, origin : sequence of 3 floats
        World xyz, as in `Volume`.
    slabs : iterable of ndarray, shape (d_i, H, W)
        The samples ``[z0:z1]`` in z order, covering all D planes; any real dtype (hashed as
        little-endian float32, as `Volume` holds them).
    """
    h = hashlib.sha256()
    h.update(str(tuple(int(n) for n in shape_zyx)).encode())
    h.update(np.asarray(tuple(spacing) + tuple(origin), dtype="<f8").tobytes())
    for slab in slabs:
        h.update(np.ascontiguousarray(slab, dtype="<f4"))  # a buffer: no bytes copy of the slab
    return h.hexdigest()


@dataclass(frozen=True)
class ValueSummary:
    """What the isovalue choice needs of the fine samples: their finite range and whether they
    are all whole numbers (then their distinct values).

    Attributes
    ----------
    vmin, vmax : float
        Smallest and largest finite sample, value units (NaN, NaN when none is finite).
    distinct : ndarray of float64 or None
        The distinct finite values, ascending, of integer-valued data; None when some finite
        sample is not a whole number.
    fractional : float
        One finite sample that is not a whole number (NaN for integer-valued data).
    """

    vmin: float
    vmax: float
    distinct: np.ndarray | None
    fractional: float = np.nan

    @classmethod
    def of(cls, values: np.ndarray) -> "ValueSummary":
        ok = np.isfinite(values)
        finite = values.ravel() if ok.all() else values[ok]
        if finite.size == 0:
            return cls(np.nan, np.nan, np.zeros(0))
        vmin, vmax = float(finite.min()), float(finite.max())
        if vmax - vmin < 1 << 22 and -(1 << 31) < vmin and vmax < (1 << 31) - 1:
            ints = finite.astype(np.int32)  # equal to the samples exactly when they are whole numbers
            off = np.flatnonzero(ints.astype(finite.dtype) != finite)
            if off.size == 0:  # a bincount is far cheaper than np.unique on a slab
                return cls(vmin, vmax, np.flatnonzero(np.bincount(ints - np.int32(vmin))) + vmin)
        else:
            off = np.flatnonzero(finite != np.round(finite))
            if off.size == 0:
                return cls(vmin, vmax, np.unique(finite).astype(np.float64))
        return cls(vmin, vmax, None, float(finite[off[0]]))

    @classmethod
    def of_slabs(cls, values: np.ndarray, threads: int = 2, planes: int | None = None) -> "ValueSummary":
        """`of` the whole of `values` (D, H, W), in z slabs of `planes` planes (default about
        `SLAB_SAMPLES` samples) on `threads` threads (the array operations release the GIL)."""
        planes = planes or max(1, SLAB_SAMPLES // max(1, values[0].size))
        slabs = [values[a:a + planes] for a in range(0, len(values), planes)] or [values]
        with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
            parts = list(pool.map(cls.of, slabs))
        summary = parts[0]
        for part in parts[1:]:
            summary = summary.merge(part)
        return summary

    def merge(self, other: "ValueSummary") -> "ValueSummary":
        """The summary of both parts' samples together."""
        if not np.isfinite(self.vmin):
            return other
        if not np.isfinite(other.vmin):
            return self
        distinct, fractional = None, self.fractional if np.isfinite(self.fractional) else other.fractional
        if self.distinct is not None and other.distinct is not None:
            distinct = np.union1d(self.distinct, other.distinct)
        return ValueSummary(min(self.vmin, other.vmin), max(self.vmax, other.vmax), distinct, fractional)

    def stand_in(self) -> Volume:
        """A few samples whose uniform or explicit isovalue choice is the whole volume's: the
        same finite range and, for integer data, the same distinct values (else one sample that
        is not a whole number: all that choice looks at)."""
        if not np.isfinite(self.vmin):
            return Volume(np.zeros((1, 1, 1)))
        values = self.distinct if self.distinct is not None else [self.vmin, self.vmax, self.fractional]
        return Volume(np.asarray(values, np.float32).reshape(1, 1, -1))
