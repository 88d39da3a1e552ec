"""The scalar volume as the bake sees it: values on a regular grid placed in world coordinates."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Iterable

import numpy as np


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
