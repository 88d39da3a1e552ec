"""What the viewer shows on a level set, computed off-line: the baked grid looked up at its vertices.

The viewer's view-independent radiance at a surface point x (world xyz, scene units W/(sr m^2)):

- ``grid``:   ``L = total(x)``, the grid's total radiance, trilinear with texel centres on grid
  points and clamp-to-edge (``worker.grid.sample_grid``), as ``texture(uGridTotal, tc)`` does;
- ``hybrid``: ``L = indirect(x, n) + Le + direct(x)``: the indirect light of the file's per-level
  ambient cubes (``worker.levelcubes``: the two baked level sets bracketing the isovalue, binned
  by the normal n), or of the grid where the file has none, plus the area light reflected once,
  traced exactly at x (the viewer's live area-light term).

`shade_level_set` returns the same arrays as `worker.bake.render_level_set`, so the two compare
vertex for vertex (`worker.accuracy`).
"""
from __future__ import annotations

import os
from typing import Literal

import numpy as np

from worker.bake import LevelSetRendering
from worker.grid import sample_grid
from worker.levelcubes import sample_level_cubes
from worker.gridfile import GridFile, read_grid
from worker.levelset import extract_level_set
from worker.scene import Scene, scene_geometry
from worker.transport import TransportSettings, estimate_radiance
from worker.volume import Volume

ShadeMode = Literal["grid", "hybrid"]


class ShadeError(ValueError):
    """A shading request that cannot be met (unknown mode, grid and volume that disagree)."""


def shade_level_set(grid_file: GridFile | str | os.PathLike, volume: Volume, isovalue: float,
                    mode: ShadeMode = "hybrid", *, direct_samples: int = 64,
                    rng: np.random.Generator, vertex_index: np.ndarray | None = None,
                    lookup: Literal["linear", "nearest"] = "linear",
                    transport: TransportSettings | None = None,
                    indirect: Literal["auto", "grid", "levels"] = "auto") -> LevelSetRendering | None:
    """Shade the level set ``f = isovalue`` as the viewer does, from a baked grid.

    Parameters
    ----------
    grid_file : GridFile or path
        The baked file (``worker.gridfile.read_grid``); its half-float grid is what the viewer
        uploads, so shading from the file includes the file's rounding.
    volume : Volume
        The volume the grid was baked from (world xyz frame of the grid).
    isovalue : float
        In the volume's value units; need not be a baked one.
    mode : {"grid", "hybrid"}
        ``grid``: the grid's total radiance; ``hybrid``: its indirect part plus direct light
        traced at each vertex.
    direct_samples : int
        Hybrid: light samples (shadow rays) per vertex for the direct term.
    rng : numpy.random.Generator
        Source of the light samples (hybrid).
    vertex_index : ndarray of int, optional
        Shade only these vertices of the level set (default all); the returned arrays hold
        those rows, ``faces`` still index the whole mesh.
    lookup : {"linear", "nearest"}
        Texture filter of the grid lookup.
    transport : TransportSettings, optional
        Offsets and batching of the direct-light estimate.
    indirect : {"auto", "grid", "levels"}
        Hybrid: where the indirect light comes from; ``auto`` is the per-level cubes when the
        file has them (as the viewer does), else the grid.

    Returns
    -------
    LevelSetRendering or None
        Radiance (W/(sr m^2), RGB) at the vertices; ``radiance_direct`` is the traced direct
        light (hybrid) or the grid's total minus indirect (grid); ``radiance_stderr`` the
        standard error of the traced part (zero in grid mode). None when the level set is empty.

    Raises
    ------
    ShadeError
        For an unknown mode or a grid file whose volume differs from `volume` in shape.
    """
    if mode not in ("grid", "hybrid"):
        raise ShadeError(f"unknown shading mode {mode!r}; use 'grid' or 'hybrid'")
    if indirect not in ("auto", "grid", "levels"):
        raise ShadeError(f"unknown indirect source {indirect!r}; use 'auto', 'grid' or 'levels'")
    gf = grid_file if isinstance(grid_file, GridFile) else read_grid(grid_file)
    if indirect == "levels" and gf.levels is None:
        raise ShadeError("the grid file holds no per-level cubes of indirect light (baked with level_resolution 0)")
    if tuple(gf.volume_dims) != tuple(volume.shape_xyz):
        raise ShadeError(f"grid was baked from a {gf.volume_dims} volume, got {volume.shape_xyz}")
    level_set = extract_level_set(volume, isovalue)
    if level_set is None:
        return None
    index = np.arange(len(level_set.vertices)) if vertex_index is None else np.asarray(vertex_index)
    points, normals = level_set.vertices[index], level_set.normals[index]
    spec = gf.grid.spec
    light = sample_grid(gf.grid.indirect[..., :3], spec, points, filter=lookup)  # indirect
    scene = Scene.from_json(gf.scene_json)
    if mode == "grid":
        total = sample_grid(gf.grid.total[..., :3], spec, points, filter=lookup)
        direct, stderr, rays = total - light, np.zeros_like(total), 0
    else:
        geometry = scene_geometry(scene, level_set.vertices, level_set.faces)
        # one bounce at most: `.direct` is next-event estimation at the points themselves
        settings = (transport or TransportSettings()).model_copy(update={"max_bounces": 1})
        est = estimate_radiance(geometry, points, normals, scene.object_material(),
                                samples=direct_samples, rng=rng, settings=settings)
        direct, stderr, rays = est.direct, est.direct_stderr, est.rays_traced
        if gf.levels is not None and indirect != "grid":
            light = sample_level_cubes(gf.levels, isovalue, points, normals)
        total = light + est.emitted + direct
    return LevelSetRendering(
        vertices=points, faces=level_set.faces, normals=normals,
        radiance=np.asarray(total, np.float32), radiance_direct=np.asarray(direct, np.float32),
        radiance_indirect=np.asarray(light, np.float32),
        radiance_stderr=np.nan_to_num(np.asarray(stderr, np.float32)),
        scene=gf.scene_json, rays=int(rays))

