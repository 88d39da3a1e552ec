"""A volume on disk too big for one process's memory: a C-order float32 `.npy` read in z slabs
(a file of its own, or a job's normalised `volume.npy`, `save_normalised`).

The bake needs the fine samples only for what it derives from them once: the volume's hash, its
value range (and, for integer data, its distinct values), and the block mean it extracts the
level sets from (`worker.levelset.block_mean`, at the plan's extraction step: at most about
``(2 x grid resolution)^3`` samples whatever the volume's size). Each of these is computed here
slab by slab with plain file reads, so a process never holds more than one slab, and no mapping
of the whole file stays resident (a mapping's touched pages count in the process's resident
memory, which a Dask worker's memory limit watches). `worker.bake.plan_bake` given those
summaries plans as it does for the volume in memory, for uniform and explicit isovalues; the
adaptive choice takes its gradient statistics from the block mean.

`NpyVolume.mapped` gives the whole volume as a read-only memory map for what reads a few samples
of it (the grid's trilinear look-ups in `assemble`, read plane by plane; the file's dims and
placement in `write_bake`).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from illumgrid.worker.volume import SLAB_SAMPLES, ValueSummary, Volume, hash_volume_slabs
from illumgrid.worker.levelset import block_mean


class VolumeFileError(ValueError):
    """A file the chunked path cannot read in z slabs (not a 3-D C-order float32 .npy)."""


@dataclass(frozen=True)
class NpyVolume:
    """A volume stored as a 3-D C-order little-endian float32 `.npy`, placed in the world.

    Picklable (a path and numbers): what travels to the processes that read it.

    Attributes
    ----------
    path : str
        The file; every process that reads it sees it at this path.
    shape_zyx : tuple of 3 ints
        (D, H, W) samples.
    offset : int
        Bytes before the first sample (the .npy header).
    spacing, origin : tuple of 3 floats
        World xyz, as in `Volume`.
    """

    path: str
    shape_zyx: tuple[int, int, int]
    offset: int
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def open(cls, path: str | os.PathLike, spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0)) -> "NpyVolume":
        """Read the header of the .npy at `path` (no samples).

        Raises
        ------
        VolumeFileError
            Not a .npy, not 3-D, Fortran-ordered or not little-endian float32.
        """
        path = Path(path).resolve()
        fmt = np.lib.format
        try:
            with open(path, "rb") as fh:
                version = fmt.read_magic(fh)
                read = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}.get(version)
                if read is None:
                    raise ValueError(f".npy format version {version}")
                shape, fortran, dtype = read(fh)
                data = fh.tell()
        except (OSError, ValueError) as e:
            raise VolumeFileError(f"{path}: not a readable .npy file ({e})") from None
        if len(shape) != 3:
            raise VolumeFileError(f"{path}: a volume is 3-D, this array has shape {shape}")
        if dtype != np.dtype("<f4"):
            raise VolumeFileError(f"{path}: read in slabs only as little-endian float32, not {dtype}")
        if fortran and min(shape) > 1:
            raise VolumeFileError(f"{path}: Fortran-ordered; z slabs need C order (z, y, x)")
        return cls(str(path), tuple(int(n) for n in shape), int(data),
                   tuple(float(s) for s in spacing), tuple(float(o) for o in origin))


    def slab(self, z0: int, z1: int) -> np.ndarray:
        """Samples ``[z0:z1]``, float32 (z1 - z0, H, W), read from the file (nothing stays mapped)."""
        d, h, w = self.shape_zyx
        z0, z1 = max(0, int(z0)), min(d, int(z1))
        with open(self.path, "rb") as fh:
            fh.seek(self.offset + 4 * z0 * h * w)
            out = np.fromfile(fh, dtype="<f4", count=max(0, z1 - z0) * h * w)
        if out.size != max(0, z1 - z0) * h * w:
            raise VolumeFileError(f"{self.path}: shorter than its header says (planes {z0}..{z1})")
        return out.reshape(-1, h, w)

    def slabs(self, planes: int | None = None, z0: int = 0, z1: int | None = None) -> Iterator[np.ndarray]:
        """Consecutive slabs of `planes` planes (default about `SLAB_SAMPLES` samples) over ``[z0:z1]``."""
        d, h, w = self.shape_zyx
        z1 = d if z1 is None else z1
        planes = planes or max(1, SLAB_SAMPLES // (h * w))
        for a in range(z0, z1, planes):
            yield self.slab(a, min(z1, a + planes))

    def mapped(self) -> "MappedVolume":
        """The whole volume over a read-only memory map (`MappedVolume`): nothing is read until asked."""
        values = np.memmap(self.path, dtype="<f4", mode="r", offset=self.offset, shape=self.shape_zyx)
        return MappedVolume(values, spacing=self.spacing, origin=self.origin, file=self)

    def content_hash(self) -> str:
        """`Volume.content_hash` of the volume, from one pass of slabs."""
        return hash_volume_slabs(self.shape_zyx, self.spacing, self.origin, self.slabs())

    def coarse_rows(self, step, a: int, b: int) -> tuple[Volume, ValueSummary]:
        """Rows ``[a:b]`` (z) of the volume's `block_mean` by `step` (x, y, z), and the summary of
        the fine planes they are made of.

        Returns
        -------
        rows : Volume
            The block mean's rows ``[a:b]``, values (b - a, ny, nx), placed as `block_mean` places
            the whole (so rows from ``a = 0`` carry the whole block mean's origin and spacing).
        summary : ValueSummary
            Of the fine planes ``[a*sz : b*sz]`` (the last rows' also of the planes past the last
            whole block, which `block_mean` drops but the value range keeps).
        """
        d = self.shape_zyx[0]
        sz = min(int(step[2]), d)
        nz = max(1, d // sz)
        z0, z1 = a * sz, (d if b >= nz else b * sz)
        fine = self.slab(z0, z1)
        origin = np.asarray(self.origin) + (0.0, 0.0, z0 * self.spacing[2])
        whole = fine[: (b - a) * sz]
        rows = block_mean(Volume(whole, spacing=self.spacing, origin=tuple(origin)), step)
        return rows, ValueSummary.of(fine)

    def block_mean(self, step, rows: int | None = None) -> tuple[Volume, ValueSummary]:
        """`block_mean` of the whole volume and the `ValueSummary` of its samples, `rows` coarse
        z rows (default: a slab of about `SLAB_SAMPLES` fine samples) at a time."""
        parts = [self.coarse_rows(step, a, b) for a, b in row_ranges(self.shape_zyx, step, rows)]
        return join_rows(parts)


@dataclass(frozen=True, eq=False)
class MappedVolume(Volume):
    """A `Volume` over a read-only memory map of its file (`NpyVolume.mapped`), for what reads few
    of its samples: the placement, or trilinear look-ups at a grid's points.

    `sample_trilinear` reads the two planes each look-up needs from the file with plain reads
    instead of through the map: the kernel maps a run of pages around every touched one, which
    stays resident, so look-ups at a 64-point grid's planes through the map would make an eighth
    of a 1024^3 volume resident. Its values equal `Volume.sample_trilinear`'s of the volume in
    memory. Pickled, it is mapped again where it is unpickled (the samples do not travel).
    """

    file: NpyVolume | None = None

    def __reduce__(self):
        return (NpyVolume.mapped, (self.file,))

    def sample_trilinear(self, points: np.ndarray) -> np.ndarray:
        """Trilinearly interpolated values at world points (n, 3) xyz; clamped at the border.

        Reads two planes (z) per distinct cell layer the points fall in, one layer at a time.
        """
        from scipy.ndimage import map_coordinates

        kji = self.world_to_index(points)
        d = self.values.shape[0]
        out = np.empty(len(kji), np.float32)
        layer = np.floor(kji[:, 0]).astype(np.int64)
        order = np.argsort(layer, kind="stable")
        layers, starts = np.unique(layer[order], return_index=True)
        for p, sel in zip(layers, np.split(order, starts[1:])):
            lo, hi = (int(np.clip(q, 0, d - 1)) for q in (p, p + 1))
            coords = kji[sel].T.copy()
            coords[0] -= lo  # exact: the same interpolation weights as in the whole volume
            out[sel] = map_coordinates(self.file.slab(lo, hi + 1), coords, order=1, mode="nearest")
        return out


def row_ranges(shape_zyx, step, rows: int | None = None) -> list[tuple[int, int]]:
    """The block mean's z rows in consecutive ranges ``(a, b)`` of `rows` rows (default: about
    `SLAB_SAMPLES` fine samples each): the pieces `NpyVolume.coarse_rows` computes."""
    d, h, w = shape_zyx
    sz = min(int(step[2]), d)
    nz = max(1, d // sz)
    rows = rows or max(1, SLAB_SAMPLES // (h * w * sz))
    return [(a, min(nz, a + rows)) for a in range(0, nz, rows)]


def join_rows(parts: list[tuple[Volume, ValueSummary]]) -> tuple[Volume, ValueSummary]:
    """The block mean and summary from its row ranges' (`coarse_rows`), given in z order."""
    first = parts[0][0]
    values = np.concatenate([rows.values for rows, _ in parts]) if len(parts) > 1 else first.values
    summary = parts[0][1]
    for _, s in parts[1:]:
        summary = summary.merge(s)
    return Volume(values, spacing=first.spacing, origin=first.origin), summary
