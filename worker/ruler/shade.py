"""What the viewer shows on a level set, computed off-line: the baked grid looked up at its vertices.

The viewer's view-independent radiance at a surface point x (world xyz, scene units W/(sr m^2)):

- ``grid``:   ``L = total(x)``, the grid's total radiance, trilinear with texel centres on grid
  points and clamp-to-edge (``worker.grid.sample_grid``), as ``texture(uGridTotal, tc)`` does;
- ``hybrid``: ``L = indirect(x, n) + Le + direct(x)``: the indirect light of the file's per-level
  ambient cubes (``worker.levelcubes``: the two baked level sets bracketing the isovalue, binned
  by the normal n), or of the grid where the file has none, plus the area light reflected once,
  traced exactly at x (the viewer's live area-light term).

`shade_level_set` returns the same arrays as `worker.bake.render_level_set`, so the two compare
vertex for vertex (`worker.ruler.accuracy`).
"""
from __future__ import annotations

import os
from typing import Literal

import numpy as np

from illumgrid.worker.bake import LevelSetRendering
from illumgrid.worker.grid import sample_grid
from illumgrid.worker.levelcubes import sample_level_cubes
from illumgrid.worker.gridfile import GridFile, read_grid
from illumgrid.worker.levelset import extract_level_set
from illumgrid.worker.scene import Scene, SurfaceMaterial, scene_geometry
from illumgrid.worker.transport import TransportSettings, estimate_radiance
from illumgrid.worker.volume import Volume

ShadeMode = Literal["grid", "hybrid"]


class ShadeError(ValueError):
    """A shading request that cannot be met (unknown mode, grid and volume that disagree)."""


def shade_level_set(grid_file: GridFile | str | os.PathLike, volume: Volume, isovalue: float,
                    mode: ShadeMode = "hybrid", *, direct_samples: int = 64,
                    rng: np.random.Generator, vertex_index: np.ndarray | None = None,
                    lookup: Literal["linear", "nearest"] = "linear",
                    transport: TransportSettings | None = None,
                    indirect: Literal["auto", "grid", "levels"] = "auto",
                    blend: float | None = None) -> LevelSetRendering | None:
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
    blend : float, optional
        Hybrid with level cubes: the weight of the upper bracketing level in place of the
        viewer's linear blend in value (an oracle for benchmarks; `sample_level_cubes`).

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
    scene = Scene.from_json(gf.scene_json)
    level_set = extract_level_set(volume, isovalue, solid=scene.settings.solid)
    if level_set is None:
        return None
    index = np.arange(len(level_set.vertices)) if vertex_index is None else np.asarray(vertex_index)
    points, normals = level_set.vertices[index], level_set.normals[index]
    spec = gf.grid.spec
    light = sample_grid(gf.grid.indirect[..., :3], spec, points, filter=lookup)  # indirect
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
            light = sample_level_cubes(gf.levels, isovalue, points, normals, blend=blend)
        total = light + est.emitted + direct
    return LevelSetRendering(
        vertices=points, faces=level_set.faces, normals=normals,
        radiance=np.asarray(total, np.float32), radiance_direct=np.asarray(direct, np.float32),
        radiance_indirect=np.asarray(light, np.float32),
        radiance_stderr=np.nan_to_num(np.asarray(stderr, np.float32)),
        scene=gf.scene_json, rays=int(rays))



def wall_colours_at(walls_total: np.ndarray, isovalues: np.ndarray, isovalue: float) -> np.ndarray:
    """The walls' vertex colours (n, 3) at `isovalue`, as the viewer mixes them: a monotone cubic
    in value (`monotone_slope`, Hermite) through the baked levels around it, clamped at the
    ends. `walls_total` is (L, n, 3); two levels mix linearly.

    The walls' light changes fast in value near the volume's low values and slowly elsewhere;
    a monotone cubic follows the curve there without overshooting between two levels (on the
    head demo's 16-cell walls it erred 3.7 % where the linear mix erred 4.2 %, docs/accuracy.md).
    """
    iso = np.asarray(isovalues, np.float64)
    L = len(iso)
    if L == 1:
        return walls_total[0].astype(np.float64)
    l = int(np.clip(np.searchsorted(iso, isovalue) - 1, 0, L - 2))
    h = iso[l + 1] - iso[l] or 1.0
    t = float(np.clip((isovalue - iso[l]) / h, 0.0, 1.0))
    near = range(max(l - 1, 0), min(l + 3, L))  # the slopes at l and l + 1 need one level either side
    y = {k: walls_total[k].astype(np.float64) for k in near}
    m0, m1 = (monotone_slope(iso, y, k) for k in (l, l + 1))
    t2, t3 = t * t, t * t * t
    return ((2 * t3 - 3 * t2 + 1) * y[l] + (t3 - 2 * t2 + t) * h * m0
            + (-2 * t3 + 3 * t2) * y[l + 1] + (t3 - t2) * h * m1)


def monotone_slope(x: np.ndarray, y: dict, k: int) -> np.ndarray:
    """The slope at knot `k` of the monotone piecewise cubic through ``(x[j], y[j])`` (Fritsch and
    Carlson's condition, Fritsch-Butland's weighted harmonic mean of the two secants; zero where
    they differ in sign; the secant at either end). `y` maps the knots k - 1..k + 1 it has to
    arrays of one shape; web/draw/render.js computes the same per vertex."""
    L = len(x)
    secant = lambda j: (y[j + 1] - y[j]) / ((x[j + 1] - x[j]) or 1.0)
    if k == 0:
        return secant(0)
    if k == L - 1:
        return secant(L - 2)
    d0, d1 = secant(k - 1), secant(k)
    h0, h1 = x[k] - x[k - 1], x[k + 1] - x[k]
    w0, w1 = 2 * h1 + h0, h1 + 2 * h0
    same = d0 * d1 > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        m = (w0 + w1) / (w0 / np.where(same, d0, 1.0) + w1 / np.where(same, d1, 1.0))
    return np.where(same, m, 0.0)


def interpolate_walls(colours: np.ndarray, wall: np.ndarray, st: np.ndarray) -> np.ndarray:
    """Vertex colours (n_v, 3) of `worker.scene.wall_points`' mesh, read at wall coordinates
    `st` (m, 2) of walls `wall` (m,) as the rasteriser does: barycentric in the cell's triangle
    (cells split along the diagonal from (i, j) to (i+1, j+1))."""
    per_wall = len(colours) // 5
    r1 = int(round(np.sqrt(per_wall)))
    if r1 * r1 * 5 != len(colours):
        raise ShadeError(f"{len(colours)} wall vertices are not five square grids")
    res = r1 - 1
    g = np.clip(np.asarray(st, np.float64) * res, 0, res - 1e-9)
    i, j = np.floor(g).astype(int).T
    fs, ft = (g - np.floor(g)).T
    base = np.asarray(wall) * r1 * r1
    a, b = colours[base + i * r1 + j], colours[base + (i + 1) * r1 + j]
    c, d = colours[base + (i + 1) * r1 + j + 1], colours[base + i * r1 + j + 1]
    lower = (ft <= fs)[:, None]
    return np.where(lower, a + fs[:, None] * (b - a) + ft[:, None] * (c - b),
                    a + ft[:, None] * (d - a) + fs[:, None] * (c - d))


def shade_walls(grid_file: GridFile | str | os.PathLike, volume: Volume, isovalue: float,
                reference, mode: ShadeMode = "hybrid", *, direct_samples: int = 64,
                rng: np.random.Generator, transport: TransportSettings | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """What the viewer shows on the walls at the points of a wall reference
    (`worker.ruler.accuracy.reference_walls`), with the level set ``f = isovalue`` in the box.

    ``grid``: the baked colour vectors' total; ``hybrid``: their indirect part plus the area
    light's direct light traced at the points (the page's live term).

    Returns
    -------
    radiance, stderr : ndarray, (m, 3)
        W/(sr m^2); the standard error of the traced direct part (zero in grid mode).
    """
    if mode not in ("grid", "hybrid"):
        raise ShadeError(f"unknown shading mode {mode!r}; use 'grid' or 'hybrid'")
    gf = grid_file if isinstance(grid_file, GridFile) else read_grid(grid_file)
    wall, st = np.asarray(reference.meta["wall"]), np.asarray(reference.meta["st"])
    source = gf.walls.total if mode == "grid" else gf.walls.indirect
    shown = interpolate_walls(wall_colours_at(source, gf.isovalues, isovalue), wall, st)
    if mode == "grid":
        return shown, np.zeros_like(shown)
    scene = Scene.from_json(gf.scene_json)
    level_set = extract_level_set(volume, isovalue)
    geometry = (scene_geometry(scene, None, None) if level_set is None
                else scene_geometry(scene, level_set.vertices, level_set.faces))
    albedo = np.asarray([scene.walls[k].albedo for k in wall], np.float32)
    zero = np.zeros(3, np.float32)
    settings = (transport or TransportSettings()).model_copy(update={"max_bounces": 1})
    est = estimate_radiance(geometry, reference.points, reference.normals,
                            SurfaceMaterial(albedo=albedo, transmission=zero, Le=zero),
                            samples=direct_samples, rng=rng, settings=settings)
    return shown + est.direct, np.nan_to_num(est.direct_stderr.astype(np.float64))
