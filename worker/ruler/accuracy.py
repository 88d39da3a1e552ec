"""How far what the viewer shows lies from the truth: references, the error measure, baselines.

The reference of a level set ``f = c`` is its radiance traced directly at its own vertices
(no grid), with enough paths that its standard error is small (<= 0.5 % by default, relative to
the RMS luminance). Tracing every vertex that well costs hours, so the reference holds a random
subset of vertices drawn with probability proportional to vertex area (a third of the area of the
faces around it): averages over the subset, with the draw counts as weights, are unbiased
estimates of area-weighted averages over the whole level set.

The error of a shading ``Y`` against the reference ``Yref`` (Rec. 709 luminance, weights ``w``):

    e = sqrt(max(0, sum w (Y - Yref)^2 - sum w (s_ref^2 + s^2)) / sum w Yref^2)

where ``s_ref`` and ``s`` are the standard errors of the reference and of the shading's own
traced part: the noise of either is not the grid's error, so its expected share is subtracted.

Baselines on the same measure: `headlight` (local lighting, no global illumination) and
`ambient_occlusion` (vicinity shading under a uniform sky, Stewart 2003), each with one scale
fitted by least squares (`fit_scale`).
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from illumgrid.worker.levelset import LevelSet, extract_level_set
from illumgrid.worker.measure import REC709, luminance, luminance_stderr, relative_rms  # noqa: F401  (this module's measure)
from illumgrid.worker.rays import RayScene, offset
from illumgrid.worker.scene import WALL_INSET, Scene, SurfaceMaterial, scene_geometry
from illumgrid.worker.transport import TransportSettings, _cosine_direction, estimate_radiance
from illumgrid.worker.files import write_atomic
from illumgrid.worker.volume import Volume

REFERENCE_VERSION = 2  # 2: the light transport fixes of LIGHT_VERSION 2


class AccuracyError(ValueError):
    """Inputs the error measure cannot compare (mismatched rows, an empty reference)."""


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area per vertex, a third of the areas of its faces (world units squared), shape (n,)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    return np.bincount(f.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(v))


def sample_vertices(areas: np.ndarray, count: int, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Draw `count` vertices with probability proportional to area, with replacement.

    Returns
    -------
    index : ndarray of int, shape (m,), m <= count
        The distinct vertices drawn, ascending.
    weight : ndarray, float64, shape (m,)
        How often each was drawn (the weights of unbiased area-weighted averages).
    """
    areas = np.asarray(areas, np.float64)
    if areas.sum() <= 0:
        raise AccuracyError("the level set has no area to sample")
    drawn = rng.choice(len(areas), size=count, p=areas / areas.sum())
    index, weight = np.unique(drawn, return_counts=True)
    return index, weight.astype(np.float64)


@dataclass(frozen=True, eq=False)
class Reference:
    """Traced radiance at an area-weighted subset of a level set's vertices.

    Attributes
    ----------
    isovalue : float
    vertex_index : ndarray of int, (m,)
        Rows of the level set's vertices (as `extract_level_set` returns them).
    weight : ndarray, (m,)
        Draw counts: the weights of area-weighted averages.
    points, normals : ndarray, (m, 3)
        World xyz.
    radiance, direct, stderr : ndarray, (m, 3)
        Total and direct radiance (W/(sr m^2), scene units) and the total's standard error.
    samples : int
        Paths per vertex.
    seconds : float
        Time the tracing took (when it was computed, not read from cache).
    """

    isovalue: float
    vertex_index: np.ndarray
    weight: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    radiance: np.ndarray
    direct: np.ndarray
    stderr: np.ndarray
    samples: int
    seconds: float = 0.0
    meta: dict = field(default_factory=dict)

    @property
    def relative_stderr(self) -> float:
        """RMS standard error of Y over RMS Y, area-weighted."""
        Y, s = luminance(self.radiance), luminance_stderr(self.stderr)
        return float(np.sqrt(np.sum(self.weight * s * s) / max(np.sum(self.weight * Y * Y), 1e-300)))

    _ARRAYS = ("vertex_index", "weight", "points", "normals", "radiance", "direct", "stderr")

    def save(self, path: Path) -> None:
        write_atomic(path, lambda tmp: np.savez(
            tmp, isovalue=self.isovalue, samples=self.samples, seconds=self.seconds,
            meta=json.dumps(self.meta), **{k: getattr(self, k) for k in self._ARRAYS}))

    @classmethod
    def load(cls, path: Path) -> "Reference":
        with np.load(path) as z:
            return cls(isovalue=float(z["isovalue"]), samples=int(z["samples"]),
                       seconds=float(z["seconds"]), meta=json.loads(str(z["meta"])),
                       **{k: z[k] for k in cls._ARRAYS})


def reference_key(volume: Volume, scene: Scene, isovalue: float, *, points: int,
                  target_stderr: float, max_samples: int, seed: int,
                  transport: TransportSettings) -> str:
    """Cache file name of a reference: volume hash / scene / isovalue / sampling."""
    h = hashlib.sha256(json.dumps([REFERENCE_VERSION, scene.hash(),
                                   transport.model_dump(mode="json"), seed]).encode()).hexdigest()[:12]
    return (f"{volume.content_hash()[:16]}/{h}/"
            f"c{isovalue:.9g}_n{points}_t{target_stderr:g}_max{max_samples}.npz")


def reference_level_set(volume: Volume, scene: Scene, isovalue: float, *, points: int = 512,
                        target_stderr: float = 0.005, pilot_samples: int = 256,
                        max_samples: int = 1 << 15, seed: int = 0,
                        transport: TransportSettings | None = None,
                        cache_dir: str | os.PathLike | None = None) -> Reference | None:
    """The traced reference of the level set ``f = isovalue`` at `points` area-drawn vertices.

    A pilot of `pilot_samples` paths per vertex measures the noise; a second pass brings the
    paths per vertex to what the 1/sqrt(N) law says reaches `target_stderr` (relative RMS
    standard error of luminance), at most `max_samples`. The two passes are merged.

    Parameters
    ----------
    volume : Volume
    scene : Scene
        The bake's scene (world xyz), e.g. ``plan.scene``.
    isovalue : float
        Value units.
    points : int
        Vertex draws (area-weighted, with replacement).
    target_stderr : float
        Goal for `Reference.relative_stderr`.
    pilot_samples, max_samples : int
        Paths per vertex of the pilot, and the cap on the total.
    seed : int
        Seeds the vertex draw and the paths.
    transport : TransportSettings, optional
    cache_dir : path, optional
        Where references are kept, keyed by volume hash, scene, isovalue and sampling.

    Returns
    -------
    Reference or None
        None when the level set is empty.
    """
    transport = transport or TransportSettings()
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / reference_key(volume, scene, isovalue, points=points,
                                               target_stderr=target_stderr,
                                               max_samples=max_samples, seed=seed,
                                               transport=transport)
        if path.exists():
            return Reference.load(path)
    level_set = extract_level_set(volume, isovalue, solid=scene.settings.solid)
    if level_set is None:
        return None
    t0 = time.perf_counter()
    rng = _reference_rng(seed, isovalue)
    index, weight = sample_vertices(vertex_areas(level_set.vertices, level_set.faces), points, rng)
    geometry = scene_geometry(scene, level_set.vertices, level_set.faces)
    p, n = level_set.vertices[index], level_set.normals[index]
    ref = _converged_reference(geometry, isovalue, p, n, scene.object_material(), index, weight,
                               target_stderr=target_stderr, pilot_samples=pilot_samples,
                               max_samples=max_samples, rng=rng, transport=transport, t0=t0,
                               meta={"vertices": int(len(level_set.vertices)),
                                     "area": float(vertex_areas(level_set.vertices, level_set.faces).sum())})
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        ref.save(path)
    return ref


def _reference_rng(seed: int, isovalue: float) -> np.random.Generator:
    return np.random.default_rng([seed, int(np.float64(isovalue).view(np.int64) & 0x7FFFFFFF)])


def _converged_reference(geometry, isovalue, p, n, material, index, weight, *, target_stderr,
                         pilot_samples, max_samples, rng, transport, t0, meta) -> Reference:
    """Trace points `p` (normals `n`) in two passes: a pilot measures the noise, the second
    brings the relative RMS standard error of luminance to `target_stderr` (capped)."""

    def trace(samples: int):
        est = estimate_radiance(geometry, p, n, material, samples=samples, rng=rng, settings=transport)
        se = np.sqrt(est.direct_stderr.astype(np.float64) ** 2 + est.indirect_stderr ** 2)
        return samples, est.total.astype(np.float64), est.direct.astype(np.float64), se

    passes = [trace(pilot_samples)]
    _, L, _, se = passes[0]
    Y, s = luminance(L), luminance_stderr(se)
    rel = np.sqrt(np.sum(weight * s * s) / max(np.sum(weight * Y * Y), 1e-300))
    wanted = int(np.ceil(pilot_samples * (rel / target_stderr) ** 2))
    extra = min(max_samples, wanted) - pilot_samples
    if extra > 0:
        passes.append(trace(extra))
    N = sum(k for k, *_ in passes)
    radiance = sum(k * L for k, L, _, _ in passes) / N
    direct = sum(k * D for k, _, D, _ in passes) / N
    stderr = np.sqrt(sum((k * se) ** 2 for k, _, _, se in passes)) / N
    return Reference(isovalue=float(isovalue), vertex_index=index, weight=weight,
                     points=p, normals=n, radiance=radiance.astype(np.float32),
                     direct=direct.astype(np.float32), stderr=stderr.astype(np.float32),
                     samples=int(N), seconds=time.perf_counter() - t0, meta=meta)


def wall_sample_points(scene: Scene, count: int, rng: np.random.Generator) -> WallPoints:
    """About `count` points spread uniformly by area over the five walls (stratified per wall),
    off the light's quad and off the walls' edges.

    Returns
    -------
    WallPoints
        World xyz points, inward normals, albedo, wall index and the (s, t) wall coordinates.
    """
    areas = np.array([np.linalg.norm(np.cross(w.u, w.v)) for w in scene.walls])
    light = scene.light
    out = []
    for k, w in enumerate(scene.walls):
        side = max(1, int(round(np.sqrt(count * areas[k] / areas.sum()))))
        i, j = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
        st = (np.stack([i.ravel(), j.ravel()], 1) + rng.random((side * side, 2))) / side
        st = np.clip(st, WALL_INSET, 1 - WALL_INSET)
        x = np.asarray(w.corner) + st[:, :1] * np.asarray(w.u) + st[:, 1:] * np.asarray(w.v)
        if w.name == "ceiling":
            a, b = light.coordinates(x).T
            off_light = ~((a > 0) & (a < 1) & (b > 0) & (b < 1))
            x, st = x[off_light], st[off_light]
        out.append((x, st, np.full(len(x), k)))
    x = np.concatenate([o[0] for o in out])
    wall = np.concatenate([o[2] for o in out]).astype(np.int32)
    normals = np.asarray([scene.walls[k].normal for k in wall], np.float64)
    albedo = np.asarray([scene.walls[k].albedo for k in wall], np.float64)
    return WallPoints(points=x, normals=normals, albedo=albedo, wall=wall,
                      st=np.concatenate([o[1] for o in out]))


@dataclass(frozen=True, eq=False)
class WallPoints:
    """Points on the walls: world xyz `points`, inward `normals`, `albedo` (n, 3); `wall` (n,)
    index into ``scene.walls``; `st` (n, 2) coordinates along the wall's u and v, in [0, 1]."""

    points: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray
    wall: np.ndarray
    st: np.ndarray


def reference_walls(volume: Volume, scene: Scene, isovalue: float, *, points: int = 1024,
                    target_stderr: float = 0.005, pilot_samples: int = 256,
                    max_samples: int = 1 << 14, seed: int = 0,
                    transport: TransportSettings | None = None,
                    cache_dir: str | os.PathLike | None = None) -> Reference:
    """The traced reference of the five walls with the level set ``f = isovalue`` in the box.

    Points spread uniformly by area over the walls (`wall_sample_points`), so equal weights give
    area-weighted averages; traced as `reference_level_set` traces vertices, cached alike. The
    returned `Reference` has ``vertex_index`` 0..m-1 and ``meta["wall"]``, ``meta["st"]`` (lists).
    """
    transport = transport or TransportSettings()
    path = None
    if cache_dir is not None:
        key = reference_key(volume, scene, isovalue, points=points, target_stderr=target_stderr,
                            max_samples=max_samples, seed=seed, transport=transport)
        path = Path(cache_dir) / key.replace("/c", "/walls_c")
        if path.exists():
            return Reference.load(path)
    t0 = time.perf_counter()
    rng = _reference_rng(seed, isovalue)
    wp = wall_sample_points(scene, points, rng)
    level_set = extract_level_set(volume, isovalue)
    geometry = (scene_geometry(scene, None, None) if level_set is None
                else scene_geometry(scene, level_set.vertices, level_set.faces))
    zero = np.zeros(3, np.float32)
    material = SurfaceMaterial(albedo=wp.albedo.astype(np.float32), transmission=zero, Le=zero)
    ref = _converged_reference(geometry, isovalue, wp.points, wp.normals, material, np.arange(len(wp.points)),
                               np.ones(len(wp.points)), target_stderr=target_stderr,
                               pilot_samples=pilot_samples, max_samples=max_samples, rng=rng,
                               transport=transport, t0=t0,
                               meta={"wall": wp.wall.tolist(), "st": wp.st.tolist()})
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        ref.save(path)
    return ref


@dataclass(frozen=True)
class ShadingError:
    """Error of one shading of one level set against its reference.

    ``rms`` the noise-corrected relative RMS error of luminance (the measure of the module
    docstring), ``rms_rgb`` the same per channel, ``p95`` and ``max`` the 95th percentile and
    maximum of ``|Y - Yref| / mean Yref`` (area-weighted), ``reference_stderr`` the reference's
    relative standard error, ``bias`` the area-weighted mean of ``(Y - Yref) / mean Yref``;
    ``rms_draws`` the ``rms`` of bootstrap resamples of the reference's vertices (its spread from
    which vertices were drawn, `relative_rms_draws`).
    """

    rms: float
    rms_rgb: tuple[float, float, float]
    p95: float
    max: float
    bias: float
    reference_stderr: float
    rms_draws: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False, compare=False)

    def to_dict(self) -> dict:
        return {"rms": self.rms, "rms_rgb": list(self.rms_rgb), "p95": self.p95, "max": self.max,
                "bias": self.bias, "reference_stderr": self.reference_stderr}


def relative_rms_draws(x, ref, noise2, w, draws: int = 256, seed: int = 0) -> np.ndarray:
    """`relative_rms` of `draws` bootstrap resamples of the n rows (drawn uniformly with
    replacement, each keeping its weight): the spread of the measure over which vertices a
    reference happened to draw. (draws,) float64."""
    n = len(x)
    if n == 0:
        return np.zeros(0)
    rng = np.random.default_rng(seed)
    sq, noise, norm = w * (x - ref) ** 2, w * noise2, w * ref * ref
    block = max(1, (1 << 22) // n)  # resamples per pass: bounds the (block, n) index array
    out = []
    for start in range(0, draws, block):
        idx = rng.integers(0, n, (min(block, draws - start), n))
        num = sq[idx].sum(axis=1) - noise[idx].sum(axis=1)
        out.append(np.sqrt(np.maximum(0.0, num) / np.maximum(norm[idx].sum(axis=1), 1e-300)))
    return np.concatenate(out)


def combined_rms(errors) -> tuple[float, float, float]:
    """The RMS over level sets of their ``rms``, with its 5-95 % bootstrap interval (the level
    sets' resamples drawn independently), as (rms, low, high)."""
    rms = float(np.sqrt(np.mean([e.rms ** 2 for e in errors])))
    if not errors or any(e.rms_draws.size == 0 for e in errors):
        return rms, float("nan"), float("nan")
    k = min(e.rms_draws.size for e in errors)
    combined = np.sqrt(np.mean([e.rms_draws[:k] ** 2 for e in errors], axis=0))
    return rms, float(np.percentile(combined, 5)), float(np.percentile(combined, 95))


def shading_error(radiance: np.ndarray, reference: Reference,
                  stderr: np.ndarray | None = None) -> ShadingError:
    """The error of `radiance` (m, 3), at the reference's vertices, against the reference.

    Parameters
    ----------
    radiance : ndarray, (m, 3)
        W/(sr m^2), rows as ``reference.vertex_index``.
    reference : Reference
    stderr : ndarray, (m, 3), optional
        Standard error of `radiance`'s own traced part (hybrid direct light), subtracted as noise.

    Returns
    -------
    ShadingError

    Raises
    ------
    AccuracyError
        When the rows do not match the reference's.
    """
    radiance = np.asarray(radiance, np.float64)
    if radiance.shape != reference.radiance.shape:
        raise AccuracyError(f"shading has shape {radiance.shape}, the reference {reference.radiance.shape}")
    se = np.zeros_like(radiance) if stderr is None else np.nan_to_num(np.asarray(stderr, np.float64))
    ref, ref_se, w = reference.radiance.astype(np.float64), reference.stderr.astype(np.float64), reference.weight
    Y, Yref = luminance(radiance), luminance(ref)
    noise2 = luminance_stderr(ref_se) ** 2 + luminance_stderr(se) ** 2
    rms = relative_rms(Y, Yref, noise2, w)
    rgb = tuple(relative_rms(radiance[:, c], ref[:, c], ref_se[:, c] ** 2 + se[:, c] ** 2, w)
                for c in range(3))
    mean = max(float(np.sum(w * Yref) / np.sum(w)), 1e-300)
    rel = np.abs(Y - Yref) / mean
    order = np.argsort(rel)
    cdf = np.cumsum(w[order]) / np.sum(w)
    p95 = float(rel[order][min(np.searchsorted(cdf, 0.95), len(rel) - 1)])
    return ShadingError(rms=rms, rms_rgb=rgb, p95=p95, max=float(rel.max()),
                        bias=float(np.sum(w * (Y - Yref)) / np.sum(w) / mean),
                        reference_stderr=reference.relative_stderr,
                        rms_draws=relative_rms_draws(Y, Yref, noise2, w))


def held_out_isovalues(lo: float, hi: float,
                       fractions: tuple[float, ...] = (0.04, 0.35, 0.6, 0.96)) -> np.ndarray:
    """Isovalues at fixed fractions of the value range [lo, hi]: near both ends and inside.

    Fixed fractions rather than midpoints of one bake's isovalues, so one set of references
    serves every configuration; each configuration's baked isovalues fall where they fall
    around them (the benchmark reports the distance to the nearest baked one).
    """
    return lo + (hi - lo) * np.asarray(fractions, np.float64)


# ----------------------------------------------------------------------------- baselines


def headlight(normals: np.ndarray, view_direction: np.ndarray, albedo) -> np.ndarray:
    """Local lighting: ``albedo / pi * |cos(n, -view)|`` per vertex, RGB (m, 3), unit irradiance.

    A light at the eye (the viewer's ``local`` mode, without its ambient floor), for a camera
    looking along `view_direction` (world xyz); two-sided. Scale it with `fit_scale`.
    """
    d = np.asarray(view_direction, np.float64)
    c = np.abs(np.asarray(normals, np.float64) @ (d / np.linalg.norm(d)))
    return c[:, None] * np.asarray(albedo, np.float64)[None, :] / np.pi


def ambient_occlusion(level_set: LevelSet, vertex_index: np.ndarray, rays: int,
                      rng: np.random.Generator, eps: float = 1e-5) -> np.ndarray:
    """Unoccluded fraction of the cosine-weighted hemisphere above each vertex (vicinity shading).

    Rays leave the vertex along its normal's hemisphere and count as open when they hit
    nothing of the level set itself (the walls are not part of the vicinity): Stewart's uniform
    sky seen through the surface's own folds.

    Parameters
    ----------
    level_set : LevelSet
    vertex_index : ndarray of int, (m,)
    rays : int
        Rays per vertex.
    rng : numpy.random.Generator
    eps : float
        Origin offset, fraction of the level set's bounding-box diagonal.

    Returns
    -------
    ndarray, float64, (m,)
        In [0, 1].
    """
    tri = level_set.vertices[level_set.faces]
    scene = RayScene(tri)
    lo, hi = level_set.vertices.min(0), level_set.vertices.max(0)
    e = float(eps * np.linalg.norm(hi - lo))
    p = np.repeat(level_set.vertices[vertex_index], rays, axis=0)
    n = np.repeat(level_set.normals[vertex_index], rays, axis=0)
    u = rng.random((2, len(p)), dtype=np.float32)
    d = np.ascontiguousarray(_cosine_direction(np.ascontiguousarray(n.T), u[0], u[1]).T)
    o = offset(p, n, e)
    blocked = scene.occluded(o, d, np.full(len(p), np.float32(1e30)))
    return 1.0 - blocked.reshape(-1, rays).mean(axis=1)


def fit_scale(prediction_Y: list[np.ndarray], references: list[Reference]) -> float:
    """One scale ``a`` minimising ``sum w (a P - Yref)^2`` over all the given level sets."""
    num = sum(np.sum(r.weight * p * luminance(r.radiance)) for p, r in zip(prediction_Y, references))
    den = sum(np.sum(r.weight * p * p) for p, r in zip(prediction_Y, references))
    return float(num / den) if den > 0 else 0.0
