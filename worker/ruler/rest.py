"""The viewer at rest: a few bounces traced from the surface, the baked grid read where a path ends.

While the user sweeps, the viewer shows the baked light (``worker.ruler.shade``, hybrid). Once the view
rests it traces, per vertex of the extracted mesh and per vertex of the walls' mesh, paths of
exactly K bounces (no Russian roulette), with the area light's direct light by next-event
estimation at every hit, and at the K-th hit it reads the bake as a *cache* of the indirect light
still to come:

    L_ind(x) ~ mean over paths of  sum_{b=1..K} beta_b * Ld(y_b)  +  beta_K * C(y_K),
    beta_1 = albedo(x),  beta_{b+1} = beta_b * albedo(y_b),  wi cosine-weighted (pdf cos / pi),

with Ld the light reflected once at y_b (one uniform light point and a shadow ray) and C the
cache: at an object hit seen from the side its normals face (the outer side), the per-level
ambient cubes of the two baked levels bracketing the isovalue (``worker.levelcubes``), read with
the vertex normals interpolated at the hit; at an object hit on its inner side nothing (the bake
holds only outer sides, as the viewer's rule for inner sides says); at a wall hit the walls'
baked indirect colours at the isovalue (``worker.ruler.shade.wall_colours_at``), interpolated in the
wall's mesh cell as the rasteriser does. A path that leaves through the open side or meets the
light ends with nothing (next-event estimation counts the light). The cache's error reaches the
vertex only through K albedos and K hemisphere averages.

What the page shows there is that indirect light plus the live direct light and Le, so
`shade_at_rest` returns the arrays of ``worker.ruler.shade.shade_level_set`` (radiance W/(sr m^2) RGB,
world xyz). web/light/rest.js computes the same on the GPU; the tests hold the two equal.
"""
from __future__ import annotations

import os

import numpy as np

from illumgrid.worker.bake import LevelSetRendering
from illumgrid.worker.grid import sample_grid
from illumgrid.worker.gridfile import GridFile, read_grid
from illumgrid.worker.ruler.image import barycentric
from illumgrid.worker.levelcubes import sample_level_cubes
from illumgrid.worker.levelset import LevelSet, extract_level_set
from illumgrid.worker.scene import Scene, SceneGeometry, SurfaceMaterial, scene_geometry, wall_points
from illumgrid.worker.ruler.shade import ShadeError, interpolate_walls, wall_colours_at
from illumgrid.worker.transport import TransportSettings, estimate_radiance
from illumgrid.worker.volume import Volume

DEFAULT_BOUNCES = 3


class BakedCache:
    """The bake read where an at-rest path ends (`worker.transport.PathCache`).

    Parameters
    ----------
    grid_file : GridFile
        The bake: its per-level cubes (or, without them, the grid's indirect part) and walls.
    geometry : SceneGeometry
        The scene the paths run in (`worker.scene.scene_geometry` of the level set).
    level_set : LevelSet or None
        The object's mesh in `geometry` (its vertex normals give the cubes' normal at a hit).
    isovalue : float
        The level set's value, which picks the baked levels and the walls' colours.
    """

    def __init__(self, grid_file: GridFile, geometry: SceneGeometry, level_set: LevelSet | None,
                 isovalue: float):
        self.gf = grid_file
        self.isovalue = float(isovalue)
        self.scene = Scene.from_json(grid_file.scene_json)
        names = geometry.materials.names
        self.prim_material = geometry.material
        self.object_row = names.index("object") if "object" in names else -1
        # the wall index (into scene.walls) of each material row, -1 for rows that are no wall
        self.wall_of_row = np.full(len(names), -1)
        for k, w in enumerate(self.scene.walls):
            self.wall_of_row[names.index(w.name)] = k
        self.level_set = level_set
        if level_set is not None:
            self.first_face = int(np.flatnonzero(geometry.material == self.object_row)[0])
        self.walls = wall_colours_at(grid_file.walls.indirect, grid_file.isovalues, self.isovalue)

    def object_light(self, x: np.ndarray, n: np.ndarray, face: np.ndarray) -> np.ndarray:
        """Cached indirect radiance (m, 3) at points x (m, 3) of the level set's faces `face`,
        seen from the side n (m, 3) faces: the ambient cubes on the outer side, zero inside."""
        ls = self.level_set
        tri = ls.faces[face]
        w = np.clip(barycentric(ls.vertices[tri].astype(np.float64), x), 0.0, 1.0)
        ns = np.einsum("mk,mkc->mc", w, ls.normals[tri].astype(np.float64))
        ns /= np.maximum(np.linalg.norm(ns, axis=1, keepdims=True), 1e-12)
        outer = np.einsum("mc,mc->m", ns, n) > 0
        out = np.zeros((len(x), 3), np.float32)
        if outer.any():
            if self.gf.levels is not None:
                out[outer] = sample_level_cubes(self.gf.levels, self.isovalue, x[outer], ns[outer])
            else:
                out[outer] = sample_grid(self.gf.grid.indirect[..., :3], self.gf.grid.spec, x[outer])
        return out

    def wall_light(self, x: np.ndarray, wall: np.ndarray) -> np.ndarray:
        """The walls' baked indirect radiance (m, 3) at points x (m, 3) of walls `wall` (m,)."""
        st = np.empty((len(x), 2))
        for k in np.unique(wall):
            on = wall == k
            st[on] = self.scene.walls[k].coordinates(x[on])
        return interpolate_walls(self.walls, wall, np.clip(st, 0.0, 1.0)).astype(np.float32)

    def __call__(self, x: np.ndarray, n: np.ndarray, prim: np.ndarray) -> np.ndarray:
        out = np.zeros((len(prim), 3), np.float32)
        row = np.where(prim >= 0, self.prim_material.take(np.maximum(prim, 0)), -1)
        xt, nt = np.ascontiguousarray(x.T, np.float64), np.ascontiguousarray(n.T, np.float64)
        on_object = np.flatnonzero((row == self.object_row) & (prim >= 0))
        if len(on_object) and self.level_set is not None:
            out[on_object] = self.object_light(xt[on_object], nt[on_object], prim[on_object] - self.first_face)
        wall = np.where(row >= 0, self.wall_of_row.take(np.maximum(row, 0)), -1)
        on_wall = np.flatnonzero(wall >= 0)
        if len(on_wall):
            out[on_wall] = self.wall_light(xt[on_wall], wall[on_wall])
        return np.ascontiguousarray(out.T)


def _settings(transport: TransportSettings | None, bounces: int) -> TransportSettings:
    if bounces < 1:
        raise ShadeError(f"an at-rest estimate needs at least 1 bounce, got {bounces}")
    return (transport or TransportSettings()).model_copy(update={"max_bounces": int(bounces)})


def _scene_of(gf: GridFile, volume: Volume, isovalue: float):
    if tuple(gf.volume_dims) != tuple(volume.shape_xyz):
        raise ShadeError(f"grid was baked from a {gf.volume_dims} volume, got {volume.shape_xyz}")
    scene = Scene.from_json(gf.scene_json)
    level_set = extract_level_set(volume, isovalue, solid=scene.settings.solid)
    geometry = (scene_geometry(scene, None, None) if level_set is None
                else scene_geometry(scene, level_set.vertices, level_set.faces))
    return scene, level_set, geometry, BakedCache(gf, geometry, level_set, isovalue)


def shade_at_rest(grid_file: GridFile | str | os.PathLike, volume: Volume, isovalue: float, *, paths: int,
                  bounces: int = DEFAULT_BOUNCES, rng: np.random.Generator,
                  vertex_index: np.ndarray | None = None, direct_samples: int = 64,
                  transport: TransportSettings | None = None) -> LevelSetRendering | None:
    """What the viewer shows on the level set ``f = isovalue`` at rest, after `paths` paths per vertex.

    Parameters
    ----------
    grid_file : GridFile or path
        The bake, read as the cache at the paths' ends.
    volume : Volume
        The volume it was baked from (world xyz frame of the grid).
    isovalue : float
        In the volume's value units.
    paths : int
        Paths per vertex: the page's passes so far.
    bounces : int
        K, the bounces every path makes before it reads the cache.
    rng : numpy.random.Generator
    vertex_index : ndarray of int, optional
        Shade only these vertices (default all); ``faces`` still index the whole mesh.
    direct_samples : int
        Light samples per vertex of the direct term (the page's live shadows, converged).
    transport : TransportSettings, optional
        Offsets and batching.

    Returns
    -------
    LevelSetRendering or None
        ``radiance_indirect`` the at-rest estimate, ``radiance_direct`` the traced direct light,
        ``radiance_stderr`` the standard error of their sum; None for an empty level set.
    """
    gf = grid_file if isinstance(grid_file, GridFile) else read_grid(grid_file)
    scene, level_set, geometry, cache = _scene_of(gf, volume, isovalue)
    if level_set is None:
        return None
    index = np.arange(len(level_set.vertices)) if vertex_index is None else np.asarray(vertex_index)
    points, normals = level_set.vertices[index], level_set.normals[index]
    settings = _settings(transport, bounces)
    material = scene.object_material()
    rest = estimate_radiance(geometry, points, normals, material, samples=paths, rng=rng,
                             settings=settings, cache=cache)
    direct = estimate_radiance(geometry, points, normals, material, samples=direct_samples, rng=rng,
                               settings=settings.model_copy(update={"max_bounces": 1}))
    stderr = np.sqrt(np.nan_to_num(rest.indirect_stderr) ** 2 + np.nan_to_num(direct.direct_stderr) ** 2)
    return LevelSetRendering(
        vertices=points, faces=level_set.faces, normals=normals,
        radiance=(rest.indirect + direct.direct + rest.emitted).astype(np.float32),
        radiance_direct=direct.direct, radiance_indirect=rest.indirect,
        radiance_stderr=stderr.astype(np.float32), scene=gf.scene_json,
        rays=rest.rays_traced + direct.rays_traced)


def walls_at_rest(grid_file: GridFile | str | os.PathLike, volume: Volume, isovalue: float, *, paths: int,
                  bounces: int = DEFAULT_BOUNCES, rng: np.random.Generator, points: np.ndarray | None = None,
                  normals: np.ndarray | None = None, wall: np.ndarray | None = None,
                  transport: TransportSettings | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The walls' at-rest indirect radiance with the level set ``f = isovalue`` in the box.

    Paths start at `points` (m, 3) with inward `normals` on walls `wall` (m,) (default: the
    vertices of the file's wall mesh, `worker.scene.wall_points` at its resolution).

    Returns
    -------
    indirect, stderr : ndarray, (m, 3)
        W/(sr m^2): the estimate and its standard error.
    """
    gf = grid_file if isinstance(grid_file, GridFile) else read_grid(grid_file)
    scene, _, geometry, cache = _scene_of(gf, volume, isovalue)
    if points is None:
        r1 = int(round(np.sqrt(len(gf.walls.vertices) // 5)))
        mesh = wall_points(scene, r1 - 1)
        points, normals, wall = mesh.points, mesh.normals, mesh.wall
    albedo = np.asarray([scene.walls[k].albedo for k in np.asarray(wall)], np.float32)
    zero = np.zeros(3, np.float32)
    est = estimate_radiance(geometry, points, normals, SurfaceMaterial(albedo=albedo, transmission=zero, Le=zero),
                            samples=paths, rng=rng, settings=_settings(transport, bounces), cache=cache)
    return est.indirect.astype(np.float64), np.nan_to_num(est.indirect_stderr.astype(np.float64))
