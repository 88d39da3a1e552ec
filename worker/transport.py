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

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from worker.rays import offset
from worker.scene import Material, SceneGeometry, SurfaceMaterial

INV_PI = np.float32(1.0 / np.pi)
_SHADOW_TMAX = np.float32(1 - 1e-5)  # fraction of the way to the light sample


class TransportError(ValueError):
    """Inputs the estimator cannot use."""


class TransportSettings(BaseModel):
    """How radiance is estimated."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    samples: int = Field(32, ge=1, le=1 << 16, description="paths per point")
    max_bounces: int = Field(64, ge=1, le=1024, description="hard cap on path length")
    rr_start: int = Field(2, ge=1, description="bounces before Russian roulette starts")
    eps: float = Field(1e-5, gt=0, lt=1e-2,
                       description="ray-origin offset, fraction of the scene's bounding-box diagonal")
    batch_paths: int = Field(1 << 17, ge=1, description="paths advanced together (memory ~ 200 B each)")
    threads: int = Field(1, ge=1, le=64, description="threads per ray query")


@dataclass(frozen=True, eq=False)
class RadianceEstimate:
    """Exitant radiance toward the normal at each point, (n, 3) float32 RGB, W/(sr m^2).

    `direct_stderr`, `indirect_stderr` are standard errors of the means (NaN with one sample).
    """

    direct: np.ndarray
    indirect: np.ndarray
    emitted: np.ndarray
    direct_stderr: np.ndarray
    indirect_stderr: np.ndarray
    samples_per_point: int
    rays_traced: int

    @property
    def total(self) -> np.ndarray:
        return self.emitted + self.direct + self.indirect


def estimate_radiance(geometry: SceneGeometry, points: np.ndarray, normals: np.ndarray,
                      material: Material | SurfaceMaterial, samples: int | None = None,
                      rng: np.random.Generator | None = None,
                      settings: TransportSettings | None = None) -> RadianceEstimate:
    """Estimate emitted, direct and indirect radiance leaving `points` toward `normals`.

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
    tracer = _Tracer(geometry, settings, rng)
    sums = _Sums(len(points), samples)
    for chunk in _point_chunks(len(points), samples, settings.batch_paths):
        path = _Paths.start(points[chunk], normals[chunk], surface.albedo[chunk],
                            surface.transmission[chunk], samples)
        direct = np.zeros((len(path.id), 3), np.float32)
        indirect = np.zeros_like(direct)
        for bounce in range(settings.max_bounces + 1):
            # next-event estimation: the area light reflected at this vertex
            L_light = tracer.sample_light(path)
            (direct if bounce == 0 else indirect)[path.id] += path.throughput * L_light
            if bounce == settings.max_bounces:
                break
            # choose a continuation direction wi (reflect or transmit, cosine-weighted)
            path = tracer.scatter(path)
            if bounce + 1 >= settings.rr_start:
                path = tracer.russian_roulette(path)
            # trace wi to the next vertex; emitters other than the area light are collected here
            path, Le = tracer.trace(path)
            indirect[path.id] += path.throughput * Le
            if len(path.id) == 0:
                break
        sums.add(chunk, direct, indirect)
    emitted = np.broadcast_to(surface.Le, points.shape).astype(np.float32)
    return sums.estimate(emitted, tracer.rays_traced)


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


@dataclass(eq=False)
class _Paths:
    """The live paths of a batch: vertex x, normal n on the side wo came from, the vertex's
    albedo and transmission, throughput, index `id` into the batch, and wi once scattered."""

    x: np.ndarray
    n: np.ndarray
    albedo: np.ndarray
    transmission: np.ndarray
    throughput: np.ndarray
    id: np.ndarray
    wi: np.ndarray | None = None
    origin: np.ndarray | None = None

    @classmethod
    def start(cls, points, normals, albedo, transmission, samples: int) -> "_Paths":
        rep = lambda a: np.repeat(a, samples, axis=0)
        m = len(points) * samples
        return cls(rep(points), rep(normals), rep(albedo), rep(transmission),
                   np.ones((m, 3), np.float32), np.arange(m, dtype=np.int64))

    def keep(self, mask: np.ndarray) -> "_Paths":
        take = lambda a: None if a is None else a[mask]
        return _Paths(*(take(getattr(self, k)) for k in
                        ("x", "n", "albedo", "transmission", "throughput", "id", "wi", "origin")))


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


class _Tracer:
    """The stages of a bounce over a batch of paths, with the scene, the light and a ray count."""

    def __init__(self, geometry: SceneGeometry, settings: TransportSettings, rng: np.random.Generator):
        self.geometry = geometry
        self.rays = geometry.ray_scene(settings.threads)
        self.normals = geometry.face_normals
        self.table = geometry.materials
        self.eps = np.float32(settings.eps * max(geometry.diagonal, 1e-30))
        self.rng = rng
        self.rays_traced = 0
        light = geometry.light
        self.light = None
        if light is not None and light.area > 0 and max(light.radiance) > 0:
            self.light = tuple(np.asarray(a, np.float32) for a in
                               (light.corner, light.u, light.v, light.normal, light.radiance))
            self.light_area = np.float32(light.area)

    def sample_light(self, path: _Paths) -> np.ndarray:
        """Radiance (m, 3) reflected/transmitted toward wo from one uniform point on the light."""
        m = len(path.id)
        L = np.zeros((m, 3), np.float32)
        if self.light is None or m == 0:
            return L
        corner, lu, lv, ln, Le = self.light
        u = self.rng.random((m, 2), dtype=np.float32)
        y = corner + u[:, :1] * lu + u[:, 1:] * lv
        wi = y - path.x
        d2 = _dot(wi, wi)
        dist = np.sqrt(d2)
        wi /= dist[:, None]
        cos_light = -(wi @ ln)
        cos_x = _dot(wi, path.n)
        f = np.where((cos_x > 0)[:, None], path.albedo, path.transmission)
        G = np.abs(cos_x) * cos_light / d2 * self.light_area
        live = np.flatnonzero((cos_light > 0) & (f.max(axis=1) > 0) & (d2 > 0))
        if len(live) == 0:
            return L
        origin = offset(path.x[live], path.n[live], self.eps, wi[live])
        # the segment from the offset origin to y (t = 1 on the light itself)
        blocked = self.rays.occluded(origin, y[live] - origin, np.full(len(live), _SHADOW_TMAX))
        self.rays_traced += len(live)
        lit = live[~blocked]
        L[lit] = (Le * INV_PI) * f[lit] * G[lit, None]
        return L

    def scatter(self, path: _Paths) -> _Paths:
        """Pick reflection or transmission by their weights and a cosine-weighted wi around it."""
        m = len(path.id)
        w_r = path.albedo.sum(axis=1)
        w_t = path.transmission.sum(axis=1)
        alive = (w_r + w_t) > 0
        if not alive.all():
            path = path.keep(alive)
            w_r, w_t, m = w_r[alive], w_t[alive], int(alive.sum())
        u = self.rng.random((m, 3), dtype=np.float32)
        p_reflect = w_r / (w_r + w_t)
        reflect = u[:, 0] < p_reflect
        # throughput *= f cos / pdf = (albedo/pi cos) / (p_reflect cos/pi)
        weight = np.where(reflect[:, None], path.albedo / np.maximum(p_reflect, 1e-30)[:, None],
                          path.transmission / np.maximum(1 - p_reflect, 1e-30)[:, None])
        path.throughput *= weight
        side = np.where(reflect, np.float32(1), np.float32(-1))[:, None] * path.n
        path.wi = _cosine_direction(side, u[:, 1], u[:, 2])
        path.origin = path.x + self.eps * side
        return path

    def russian_roulette(self, path: _Paths) -> _Paths:
        """Kill paths with probability 1 - q, q = max throughput capped at 0.95; reweight survivors."""
        q = np.minimum(path.throughput.max(axis=1), np.float32(0.95))
        survive = self.rng.random(len(q), dtype=np.float32) < q
        path = path.keep(survive)
        path.throughput /= q[survive][:, None]
        return path

    def trace(self, path: _Paths) -> tuple[_Paths, np.ndarray]:
        """Move paths to their next hit (misses leave the scene); return it and its Le (m, 3)."""
        if len(path.id) == 0:
            return path, np.zeros((0, 3), np.float32)
        hits = self.rays.intersect(path.origin, path.wi)
        self.rays_traced += len(path.id)
        found = hits.prim >= 0
        if not found.all():
            path = path.keep(found)
            hits_t, prim = hits.t[found], hits.prim[found]
        else:
            hits_t, prim = hits.t, hits.prim
        path.x = path.origin + hits_t[:, None] * path.wi
        ng = self.normals[prim]
        path.n = np.where((_dot(path.wi, ng) < 0)[:, None], ng, -ng)
        mat = self.geometry.material[prim]
        path.albedo = self.table.albedo[mat]
        path.transmission = self.table.transmission[mat]
        path.wi = path.origin = None
        return path, self.table.Le[mat]


def _cosine_direction(n: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Cosine-weighted unit directions around unit normals n (m, 3): normalize(n + uniform on S^2)."""
    z = 1 - 2 * u1
    r = np.sqrt(np.maximum(0, 1 - z * z))
    phi = np.float32(2 * np.pi) * u2
    d = n.copy()
    d[:, 0] += r * np.cos(phi)
    d[:, 1] += r * np.sin(phi)
    d[:, 2] += z
    length = np.sqrt(_dot(d, d))
    bad = length < 1e-6
    if bad.any():
        d[bad], length[bad] = n[bad], 1
    d /= length[:, None]
    return d


class _Sums:
    """Per-point sums and sums of squares of the direct and indirect path estimates."""

    def __init__(self, n_points: int, samples: int):
        self.samples = samples
        self.s = np.zeros((2, n_points, 3), np.float64)
        self.s2 = np.zeros((2, n_points, 3), np.float64)

    def add(self, chunk: slice, direct: np.ndarray, indirect: np.ndarray) -> None:
        for k, L in enumerate((direct, indirect)):
            per_point = L.reshape(-1, self.samples, 3).astype(np.float64)
            self.s[k, chunk] = per_point.sum(axis=1)
            self.s2[k, chunk] = (per_point * per_point).sum(axis=1)

    def estimate(self, emitted: np.ndarray, rays_traced: int) -> RadianceEstimate:
        N = self.samples
        mean = self.s / N
        with np.errstate(invalid="ignore", divide="ignore"):
            var = np.maximum(self.s2 - N * mean * mean, 0) / (N - 1) if N > 1 else np.full_like(mean, np.nan)
        stderr = np.sqrt(var / N)
        f32 = lambda a: np.ascontiguousarray(a, np.float32)
        return RadianceEstimate(direct=f32(mean[0]), indirect=f32(mean[1]), emitted=f32(emitted),
                                direct_stderr=f32(stderr[0]), indirect_stderr=f32(stderr[1]),
                                samples_per_point=N, rays_traced=int(rays_traced))
