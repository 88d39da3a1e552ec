"""Light transport: the radiance leaving points of two-sided Lambertian surfaces, by path tracing.

At a point x with unit normal n, reflectance `albedo` and diffuse transmittance `transmission`
(RGB, world xyz, radiance in scene units W/(sr m^2)):

    Lo(x, n) = Le + albedo/pi * E(x, n) + transmission/pi * E(x, -n)

estimated as `emitted + direct + indirect`: `direct` is the area light reflected once (next-event
estimation with a shadow ray), `indirect` everything else (paths of two or more bounces and light
from other emitters: the emissive sphere, emissive walls). A whole batch of paths advances through
each bounce as arrays (wavefront), dead paths are dropped after every bounce.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from illumgrid.worker.rays import QueryLog, offset
from illumgrid.worker.scene import Material, MaterialTable, SceneGeometry, SurfaceMaterial

INV_PI = np.float32(1.0 / np.pi)
_SHADOW_TMAX = np.float32(1 - 1e-5)  # fraction of the way to the light sample


class TransportError(ValueError):
    """Inputs the estimator cannot use."""


class PathCache(Protocol):
    """Indirect radiance (3, m) leaving the vertices ``x`` (3, m) of triangles ``prim`` (m,) of the
    scene's soup (-1: the path left the scene) toward the side ``n`` (3, m) faces, world xyz,
    W/(sr m^2): where a path of the at-rest estimator ends."""

    def __call__(self, x: np.ndarray, n: np.ndarray, prim: np.ndarray) -> np.ndarray: ...


class TransportSettings(BaseModel):
    """How radiance is estimated."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    samples: int = Field(16, ge=1, le=1 << 16, description="paths per point")
    max_bounces: int = Field(64, ge=1, le=1024, description="hard cap on path length")
    rr_start: int = Field(2, ge=0, description="bounces a path makes before Russian roulette may end it")
    eps: float = Field(1e-5, gt=0, lt=1e-2,
                       description="ray-origin offset, fraction of the scene's bounding-box diagonal")
    batch_paths: int = Field(1 << 17, ge=1, description="paths advanced together (memory ~ 200 B each)")
    threads: int = Field(1, ge=1, le=64, description="threads per ray query")


@dataclass(frozen=True, eq=False)
class RadianceEstimate:
    """Exitant radiance toward the normal at each point, (n, 3) float32 RGB, W/(sr m^2).

    `direct_stderr`, `indirect_stderr` are standard errors of the means (NaN with one sample);
    `queries` counts the rays and seconds of the Embree queries (and holds the batches kept when
    ``record_every`` was given).
    """

    direct: np.ndarray
    indirect: np.ndarray
    emitted: np.ndarray
    direct_stderr: np.ndarray
    indirect_stderr: np.ndarray
    samples_per_point: int
    rays_traced: int
    queries: QueryLog | None = None

    @property
    def total(self) -> np.ndarray:
        return self.emitted + self.direct + self.indirect


def estimate_radiance(geometry: SceneGeometry, points: np.ndarray, normals: np.ndarray,
                      material: Material | SurfaceMaterial, samples: int | None = None,
                      rng: np.random.Generator | None = None,
                      settings: TransportSettings | None = None,
                      cache: PathCache | None = None, record_every: int = 0) -> RadianceEstimate:
    """Estimate emitted, direct and indirect radiance leaving `points` toward `normals`.

    With a `cache`, every path makes exactly ``settings.max_bounces`` bounces (no Russian
    roulette) and then takes the cache's indirect radiance at its last vertex: the at-rest
    estimator of the viewer (`worker.ruler.rest`).

    Parameters
    ----------
    geometry : SceneGeometry
        The scene the points sit in (their own surface is usually part of it).
    points, normals : ndarray, shape (n, 3)
        World xyz positions and unit normals; radiance is estimated toward `normals`.
    material : Material or SurfaceMaterial
        The points' surface (per point or shared).
    samples : int, optional
        Paths per point (default `settings.samples`).
    rng : numpy.random.Generator
        Source of every random number.
    settings : TransportSettings, optional
    cache : PathCache, optional
        Indirect radiance leaving a path's last vertex toward where the path came from.
    record_every : int
        Keep a copy of every `record_every`-th batch of rays of each query kind in the
        estimate's `queries` (0: none), to replay them bare (`worker.rays.replay`).

    Returns
    -------
    RadianceEstimate

    Raises
    ------
    TransportError
        For mismatched point and normal arrays or a missing generator.
    """
    settings = settings or TransportSettings()
    samples = int(samples or settings.samples)
    if rng is None:
        raise TransportError("estimate_radiance needs a numpy Generator (rng=)")
    points, normals, surface = _inputs(points, normals, SurfaceMaterial.of(material))
    tracer = _Tracer(geometry, settings, rng, QueryLog(record_every))
    sums = _Sums(len(points), samples)
    for chunk in _point_chunks(len(points), samples, settings.batch_paths):
        path = tracer.start(points[chunk], normals[chunk], surface, chunk, samples)
        # next-event estimation at the points themselves: the area light reflected once
        direct = tracer.sample_light(path)
        for bounce in range(1, settings.max_bounces + 1):
            # continue: reflect or transmit by their weights, wi cosine-weighted, then roulette
            path = tracer.scatter(path, roulette=cache is None and bounce > settings.rr_start)
            if path.size == 0:
                break
            # trace wi to the next vertex, collect emitters other than the area light there
            path = tracer.trace(path)
            tracer.add_emission(path)
            # next-event estimation at that vertex
            path.L += path.throughput * tracer.sample_light(path)
        if cache is not None and path.size and path.prim is not None:
            # the path's end: the light it would gather from here on, read from the cache
            path.L += path.throughput * cache(path.x, path.n, path.prim)
        sums.add(chunk, direct, path.finish())
    emitted = np.broadcast_to(surface.Le, points.shape).astype(np.float32)
    return sums.estimate(emitted, tracer.rays_traced, tracer.queries)


# ----------------------------------------------------------------------------- helpers


def _inputs(points, normals, surface: SurfaceMaterial):
    p = np.ascontiguousarray(points, np.float32).reshape(-1, 3)
    n = np.ascontiguousarray(normals, np.float32).reshape(-1, 3)
    if len(p) != len(n):
        raise TransportError(f"{len(p)} points but {len(n)} normals")
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = n / np.where(length > 0, length, 1)
    shape = (len(p), 3)
    per_point = SurfaceMaterial(*(np.ascontiguousarray(np.broadcast_to(np.asarray(a, np.float32), shape))
                                  for a in (surface.albedo, surface.transmission, surface.Le)))
    return p, n, per_point


def _point_chunks(n_points: int, samples: int, batch_paths: int):
    step = max(1, batch_paths // samples)
    for start in range(0, n_points, step):
        yield slice(start, min(n_points, start + step))


# Paths are stored component-major, vectors as (3, m) arrays: numpy broadcasts over a long inner
# axis many times faster than over a length-3 one. Embree gets (m, 3) copies.


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _max3(a: np.ndarray) -> np.ndarray:
    return np.maximum(np.maximum(a[0], a[1]), a[2])


@dataclass(eq=False)
class _Paths:
    """The live paths of a batch: vertex x, normal n on the side wo came from, material row `mat`,
    throughput, radiance L gathered so far, index `id` into the batch; wi and origin once
    scattered; `prim` the triangle x lies on once traced (-1 off the scene). Vectors (3, m).
    Dropped paths leave their L in `out` (3, batch)."""

    x: np.ndarray
    n: np.ndarray
    mat: np.ndarray
    throughput: np.ndarray
    L: np.ndarray
    id: np.ndarray
    out: np.ndarray
    wi: np.ndarray | None = None
    origin: np.ndarray | None = None
    prim: np.ndarray | None = None

    @property
    def size(self) -> int:
        return len(self.id)

    def keep(self, mask: np.ndarray) -> "_Paths":
        """The paths where `mask` holds; the others' radiance goes to `out`."""
        idx = np.flatnonzero(mask)
        if len(idx) == len(mask):
            return self
        gone = np.flatnonzero(~mask)
        self.out[:, self.id.take(gone)] = self.L.take(gone, axis=1)
        vec = lambda a: None if a is None else a.take(idx, axis=1)
        return _Paths(vec(self.x), vec(self.n), self.mat.take(idx), vec(self.throughput),
                      vec(self.L), self.id.take(idx), self.out, vec(self.wi), vec(self.origin),
                      None if self.prim is None else self.prim.take(idx))

    def finish(self) -> np.ndarray:
        """Radiance (3, batch) gathered by every path of the batch."""
        self.out[:, self.id] = self.L
        return self.out


class _Materials:
    """The material rows the paths index: the scene's, a black `void` row (paths that left the
    scene) and one per shading point of the current chunk, with what each bounce needs per row.
    Per-row RGB tables are (3, rows)."""

    def __init__(self, table: MaterialTable, albedo: np.ndarray, transmission: np.ndarray, Le_light):
        self.void = len(table.names)
        self.first_point = self.void + 1
        zero = np.zeros((1, 3), np.float32)
        rho = np.concatenate([table.albedo, zero, albedo]).astype(np.float64)
        tau = np.concatenate([table.transmission, zero, transmission]).astype(np.float64)
        Le = np.concatenate([table.Le, zero, np.zeros_like(albedo)])
        self.Le = np.ascontiguousarray(Le.T, np.float32)
        self.emissive = Le.max(axis=1) > 0
        w_r, w_t = rho.sum(axis=1), tau.sum(axis=1)
        self.alive = (w_r + w_t) > 0
        p = np.where(self.alive, w_r / np.where(self.alive, w_r + w_t, 1), 0)[:, None]
        self.p_reflect = p[:, 0].astype(np.float32)
        # throughput weights f cos / pdf of the two lobes: rows 2k (reflect) and 2k+1 (transmit)
        w_reflect = np.where(p > 0, rho / np.where(p > 0, p, 1), 0)
        w_transmit = np.where(p < 1, tau / np.where(p < 1, 1 - p, 1), 0)
        self.lobe_weight = np.ascontiguousarray(np.stack([w_reflect, w_transmit], 1).reshape(-1, 3).T,
                                                np.float32)
        # the light's Le times the BSDF f = rho/pi (front) or tau/pi (back), same row layout
        light_f = np.stack([rho, tau], 1).reshape(-1, 3) / np.pi * np.asarray(Le_light)
        self.light_f = np.ascontiguousarray(light_f.T, np.float32)
        self.light_seen = light_f.max(axis=1) > 0


class _Tracer:
    """The stages of a bounce over a batch of paths, with the scene, the light, a ray count and
    the log its queries go through."""

    def __init__(self, geometry: SceneGeometry, settings: TransportSettings, rng: np.random.Generator,
                 queries: QueryLog):
        self.geometry = geometry
        self.rays = geometry.ray_scene(settings.threads)
        self.queries = queries
        self.normals = np.ascontiguousarray(geometry.face_normals.T)
        self.prim_material = geometry.material
        self.eps = np.float32(settings.eps * max(geometry.diagonal, 1e-30))
        self.rng = rng
        light = geometry.light
        self.light = None
        if light is not None and light.area > 0 and max(light.radiance) > 0:
            self.light = tuple(np.asarray(a, np.float32)[:, None]
                               for a in (light.corner, light.u, light.v, light.normal))
            self.light_area = np.float32(light.area)
        self.light_Le = np.asarray(light.radiance if self.light else (0.0, 0.0, 0.0))

    @property
    def rays_traced(self) -> int:
        """Rays sent to Embree so far, both kinds (the log counts them)."""
        return sum(self.queries.rays.values())

    def start(self, points, normals, surface: SurfaceMaterial, chunk: slice, samples: int) -> _Paths:
        """`samples` paths per point, at the points, throughput 1."""
        self.mats = _Materials(self.geometry.materials, surface.albedo[chunk],
                               surface.transmission[chunk], self.light_Le)
        m = len(points) * samples
        rep = lambda a: np.repeat(np.ascontiguousarray(a.T), samples, axis=1)
        mat = self.mats.first_point + np.repeat(np.arange(len(points)), samples)
        zeros = lambda: np.zeros((3, m), np.float32)
        return _Paths(rep(points), rep(normals), mat, np.ones((3, m), np.float32), zeros(),
                      np.arange(m), zeros())

    def sample_light(self, path: _Paths) -> np.ndarray:
        """Radiance (3, m) reflected/transmitted toward wo from one uniform point on the light."""
        m = path.size
        if self.light is None or m == 0:
            return np.zeros((3, m), np.float32)
        corner, lu, lv, ln = self.light
        u = self.rng.random((2, m), dtype=np.float32)
        y = corner + lu * u[0] + lv * u[1]
        wi = y - path.x
        inv_d2 = 1 / _dot(wi, wi)
        wi *= np.sqrt(inv_d2)
        cos_light = -_dot(wi, ln)
        cos_x = _dot(wi, path.n)
        lobe = 2 * path.mat + (cos_x <= 0)
        G = np.abs(cos_x) * cos_light * inv_d2 * self.light_area
        live = np.flatnonzero((cos_light > 0) & self.mats.light_seen.take(lobe))
        visible_G = np.zeros(m, np.float32)
        if len(live):
            # segments from the offset origins to y (t = 1 on the light itself); taking rows of
            # the transposed views gathers and lays them out for Embree in one go
            origin = offset(path.x, path.n, np.where(cos_x > 0, self.eps, -self.eps))
            segment = y - origin
            blocked = self.queries.occluded(self.rays, origin.T.take(live, axis=0),
                                            segment.T.take(live, axis=0), np.full(len(live), _SHADOW_TMAX))
            lit = live[~blocked]
            visible_G[lit] = G.take(lit)
        return self.mats.light_f.take(lobe, axis=1) * visible_G

    def scatter(self, path: _Paths, roulette: bool) -> _Paths:
        """Pick reflection or transmission by their weights and a cosine-weighted wi around it;
        with `roulette`, kill paths with probability 1 - q, q = max throughput capped at 0.95."""
        u = self.rng.random((4, path.size), dtype=np.float32)
        reflect = u[0] < self.mats.p_reflect.take(path.mat)
        path.throughput *= self.mats.lobe_weight.take(2 * path.mat + ~reflect, axis=1)
        keep = self.mats.alive.take(path.mat)
        if roulette:
            q = np.minimum(_max3(path.throughput), np.float32(0.95))
            keep &= u[3] < q
            path.throughput /= np.where(keep, q, 1)
        if not keep.all():
            idx = np.flatnonzero(keep)
            path = path.keep(keep)
            u, reflect = u.take(idx, axis=1), reflect.take(idx)
        side = path.n * np.where(reflect, np.float32(1), np.float32(-1))
        path.wi = _cosine_direction(side, u[1], u[2])
        path.origin = offset(path.x, side, self.eps)
        return path

    def trace(self, path: _Paths) -> _Paths:
        """Move paths to their next hit; those that leave the scene get the black `void` row."""
        hits = self.queries.intersect(self.rays, path.origin.T, path.wi.T)
        found = hits.prim >= 0
        prim = np.where(found, hits.prim, 0)
        path.x = path.origin + np.where(found, hits.t, 0) * path.wi
        ng = self.normals.take(prim, axis=1)
        path.n = ng * np.where(_dot(path.wi, ng) < 0, np.float32(1), np.float32(-1))
        path.mat = np.where(found, self.prim_material.take(prim), self.mats.void)
        path.prim = hits.prim  # -1 on a miss
        path.wi = path.origin = None
        return path

    def add_emission(self, path: _Paths) -> None:
        """Add throughput * Le of the emitters (other than the area light) the paths just hit."""
        hit = np.flatnonzero(self.mats.emissive.take(path.mat))
        if len(hit):
            path.L[:, hit] += path.throughput.take(hit, axis=1) * self.mats.Le.take(path.mat.take(hit), axis=1)


def _cosine_direction(n: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Cosine-weighted unit directions (3, m) around unit normals n (3, m): n + uniform on S^2,
    normalised."""
    z = 1 - 2 * u1
    r = np.sqrt(np.maximum(0, 1 - z * z))
    phi = np.float32(2 * np.pi) * u2
    d = n.copy()
    d[0] += r * np.cos(phi)
    d[1] += r * np.sin(phi)
    d[2] += z
    length = np.sqrt(_dot(d, d))
    bad = length < 1e-6
    if bad.any():
        d[:, bad], length[bad] = n[:, bad], 1
    d /= length
    return d


class _Sums:
    """Per-point sums and sums of squares of the direct and indirect path estimates."""

    def __init__(self, n_points: int, samples: int):
        self.samples = samples
        self.s = np.zeros((2, n_points, 3), np.float64)
        self.s2 = np.zeros((2, n_points, 3), np.float64)

    def add(self, chunk: slice, direct: np.ndarray, indirect: np.ndarray) -> None:
        for k, L in enumerate((direct, indirect)):  # (3, points * samples), sample fastest
            per_point = L.reshape(3, -1, self.samples)
            self.s[k, chunk] = per_point.sum(axis=2, dtype=np.float64).T
            self.s2[k, chunk] = np.square(per_point, dtype=np.float64).sum(axis=2).T

    def estimate(self, emitted: np.ndarray, rays_traced: int, queries: QueryLog) -> RadianceEstimate:
        N = self.samples
        mean = self.s / N
        with np.errstate(invalid="ignore", divide="ignore"):
            var = np.maximum(self.s2 - N * mean * mean, 0) / (N - 1) if N > 1 else np.full_like(mean, np.nan)
        stderr = np.sqrt(var / N)
        f32 = lambda a: np.ascontiguousarray(a, np.float32)
        return RadianceEstimate(direct=f32(mean[0]), indirect=f32(mean[1]), emitted=f32(emitted),
                                direct_stderr=f32(stderr[0]), indirect_stderr=f32(stderr[1]),
                                samples_per_point=N, rays_traced=int(rays_traced), queries=queries)
