"""A baked volume in a Python session: the volume with its illumination grid file, to shade,
save and view.

Arrays are C-order (z, y, x), as `illumgrid.worker.volume.Volume` holds them and tifffile reads
stacks; arrays read as (x, y, z) (nibabel, pynrrd) pass ``axes="xyz"``. Spacing and origin are
always world xyz, in the volume's world unit.
"""
from __future__ import annotations

import os
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from illumgrid.worker.bake import BakePlan, BakeSettings, LevelSetRendering, write_bake
from illumgrid.worker.driver import bake as bake_volume
from illumgrid.worker.files import write_atomic
from illumgrid.worker.gridfile import GridFile, read_grid
from illumgrid.worker.ruler.shade import ShadeError, ShadeMode, shade_level_set
from illumgrid.worker.volume import Volume
from illumgrid.worker.formats import read_volume, validate_volume

VolumeLike = Volume | np.ndarray | str | os.PathLike


class BakeMismatchError(ValueError):
    """A volume that is not the one a grid file was baked from (its sample counts differ)."""


def as_volume(volume: VolumeLike, spacing=None, origin=None, *, axes: str = "zyx") -> Volume:
    """The `Volume` of an array, a volume file or a `Volume`.

    Parameters
    ----------
    volume : ndarray, path or Volume
        A 3D array of samples (any real dtype; booleans as 0 / 1), a file the command line reads
        (``.npy``, ``.nrrd``, ``.nii``, ``.nii.gz``, ``name_NXxNYxNZ_dtype.raw``), or a Volume.
    spacing : 3 floats, optional
        Distance between neighbouring samples along x, y, z, world units; overrides the file's
        or the Volume's (default for arrays: 1, 1, 1).
    origin : 3 floats, optional
        World position (x, y, z) of the first sample; overrides as `spacing` (default 0, 0, 0).
    axes : {"zyx", "xyz"}
        The order of an array's axes; ignored for files and Volumes.

    Raises
    ------
    ValueError
        An unknown `axes`.
    illumgrid.worker.formats.VolumeError
        One of its subclasses, naming what is wrong with the array or the file.
    """
    if isinstance(volume, Volume):
        return Volume(volume.values, volume.spacing if spacing is None else spacing,
                      volume.origin if origin is None else origin)
    if isinstance(volume, (str, os.PathLike)):
        return read_volume(volume, spacing=spacing, origin=origin)
    if axes not in ("zyx", "xyz"):
        raise ValueError(f"axes must be 'zyx' (C-order, as Volume) or 'xyz', got {axes!r}")
    values = np.asarray(volume)
    if axes == "xyz" and values.ndim == 3:
        values = values.transpose(2, 1, 0)
    return validate_volume(values, (1.0, 1.0, 1.0) if spacing is None else spacing,
                           (0.0, 0.0, 0.0) if origin is None else origin, name="the array")


def progress_bar(desc: str) -> Callable[[int, int], None]:
    """A `progress(done, total)` callback drawing a tqdm bar (a notebook's own in Jupyter)."""
    from tqdm.auto import tqdm

    state = {}

    def progress(done: int, total: int) -> None:
        if "bar" not in state:
            state["bar"] = tqdm(total=total, desc=desc, unit="level set", file=sys.stderr)
        state["bar"].update(done - state["bar"].n)
        if done >= total:
            state["bar"].close()

    return progress


class IlluminatedVolume:
    """A volume and the illumination grid baked from it.

    Attributes
    ----------
    volume : Volume
        The samples, C-order (z, y, x), placed in world xyz.
    grid_file : GridFile
        The grid file as read back (half floats, as the viewer uploads it).
    file_bytes : bytes
        The grid file itself (OpenEXR), as `save` writes it.
    plan : BakePlan or None
        The bake's plan, for a volume baked in this session; None for one reopened by `open`.
    """

    def __init__(self, volume: Volume, file_bytes: bytes, plan: BakePlan | None = None,
                 grid_file: GridFile | None = None):
        if grid_file is None:  # read back from the bytes: the file's rounding, as the viewer sees it
            with tempfile.TemporaryDirectory() as tmp:
                path = Path(tmp) / "grid.exr"
                path.write_bytes(file_bytes)
                grid_file = read_grid(path)
        if tuple(grid_file.volume_dims) != tuple(volume.shape_xyz):
            raise BakeMismatchError(f"the grid file was baked from a volume of {grid_file.volume_dims} samples "
                                    f"(x, y, z), this one has {volume.shape_xyz}")
        self.volume, self.grid_file, self.file_bytes, self.plan = volume, grid_file, file_bytes, plan

    @property
    def isovalues(self) -> np.ndarray:
        """The baked isovalues, ascending, in the volume's value units."""
        return np.asarray(self.grid_file.isovalues)

    @property
    def warnings(self) -> list[str]:
        """What the bake found wrong, each naming the setting to change (e.g. an object lit from
        its solid side: ``settings={"scene": {"solid": "below"}}``); empty for a sound bake."""
        return list(self.grid_file.bake_meta.get("warnings") or [])

    def __repr__(self) -> str:
        iso = self.isovalues
        return (f"<IlluminatedVolume {'x'.join(map(str, self.volume.shape_xyz))} (x, y, z), "
                f"{len(iso)} level sets {iso[0]:.4g}..{iso[-1]:.4g}, "
                f"grid {'x'.join(map(str, self.grid_file.grid.spec.dims_xyz))}>")

    def shade(self, isovalue: float, mode: ShadeMode = "hybrid", *, direct_samples: int = 64,
              seed: int = 0) -> LevelSetRendering:
        """The level set ``f = isovalue`` lit as the viewer lights it (`worker.ruler.shade.shade_level_set`).

        Parameters
        ----------
        isovalue : float
            In the volume's value units; need not be a baked one.
        mode : {"hybrid", "grid"}
            ``hybrid``: the grid's indirect light plus the area light's direct light traced at
            each vertex; ``grid``: the grid's total radiance.
        direct_samples : int
            Hybrid: shadow rays per vertex.
        seed : int
            Seed of the direct light's samples.

        Returns
        -------
        LevelSetRendering
            ``vertices`` (n, 3) world xyz, ``faces`` (m, 3), ``normals``, and ``radiance`` (n, 3)
            RGB in W/(sr m^2) (scene units), with its direct and indirect parts.

        Raises
        ------
        ShadeError
            An unknown mode, or no surface at `isovalue`.
        """
        r = shade_level_set(self.grid_file, self.volume, float(isovalue), mode,
                            direct_samples=direct_samples, rng=np.random.default_rng(seed))
        if r is None:
            lo, hi = float(self.volume.values.min()), float(self.volume.values.max())
            raise ShadeError(f"the level set at isovalue {isovalue} is empty (the volume spans {lo:g}..{hi:g})")
        return r

    def save(self, path: str | os.PathLike) -> Path:
        """Write the grid file (OpenEXR, docs/design.md) atomically; returns its path."""
        return write_atomic(path, self.file_bytes)

    def show(self, isovalue: float | None = None, *, height: int = 480):
        """The viewer of the page in web/ as a notebook widget (`illumgrid.widget.ViewerWidget`).

        Parameters
        ----------
        isovalue : float, optional
            The isovalue shown first (default: the viewer's, mid-range); the widget's
            ``isovalue`` trait follows the slider and moves it when set.
        height : int
            The view's height in CSS pixels.
        """
        from illumgrid.widget import ViewerWidget  # anywidget is for notebooks: imported on use

        return ViewerWidget.of(self, isovalue=isovalue, height=height)


def bake(volume: VolumeLike, spacing=None, origin=None, *, axes: str = "zyx",
         settings: BakeSettings | dict | None = None, processes: int = 2,
         cache_dir: str | os.PathLike | None = None, progress: bool = True) -> IlluminatedVolume:
    """Bake a volume's global illumination into an illumination grid, as ``illumgrid bake`` does.

    Parameters
    ----------
    volume, spacing, origin, axes
        As `as_volume`: an array (C-order (z, y, x) unless ``axes="xyz"``), a volume file or a
        Volume; spacing and origin world xyz.
    settings : BakeSettings or dict, optional
        The bake settings, or a dict of them as ``illumgrid settings`` prints them (nested:
        ``{"transport": {"samples": 32}, "grid": {"resolution": 48}}``); default the defaults.
    processes : int
        Worker processes tracing the level sets (1: this process).
    cache_dir : path, optional
        A folder that keeps finished level sets, so an interrupted bake resumes.
    progress : bool
        Draw a progress bar over the level sets.

    Returns
    -------
    IlluminatedVolume
        Its `warnings` are also issued as Python warnings (`UserWarning`), e.g. for a field that
        is low inside its shape baked with the default ``scene.solid = "above"``.

    Raises
    ------
    pydantic.ValidationError
        Settings that are not bake settings (the message names the field).
    illumgrid.worker.bake.BakeError
        Nothing to bake (no level set in the chosen range).
    """
    volume = as_volume(volume, spacing, origin, axes=axes)
    if not isinstance(settings, BakeSettings):
        settings = BakeSettings.model_validate(settings or {})
    plan, assembled = bake_volume(volume, settings, processes=processes, cache_dir=cache_dir,
                                  progress=progress_bar("illuminating") if progress else None)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "grid.exr"
        write_bake(path, volume, plan, assembled)
        baked = IlluminatedVolume(volume, path.read_bytes(), plan)
    for text in baked.warnings:
        warnings.warn(text, UserWarning, stacklevel=2)
    return baked


def open_bake(path: str | os.PathLike, volume: VolumeLike, spacing=None, origin=None, *,
              axes: str = "zyx") -> IlluminatedVolume:
    """Reopen a saved grid file with the volume it was baked from (``illumgrid.open``).

    `volume` is as `bake` takes it; an array's spacing and origin default to those the grid file
    recorded.

    Raises
    ------
    illumgrid.worker.gridfile.GridFileError
        A missing, corrupt or foreign file.
    BakeMismatchError
        A volume of other sample counts than the file's.
    """
    grid_file = read_grid(path)
    if not isinstance(volume, (Volume, str, os.PathLike)):  # an array says nothing of its placement
        spacing = grid_file.volume_spacing if spacing is None else spacing
        origin = grid_file.volume_origin if origin is None else origin
    return IlluminatedVolume(as_volume(volume, spacing, origin, axes=axes), Path(path).read_bytes(),
                             grid_file=grid_file)
