"""A path-traced image of the scene through the viewer's camera, and the viewer's tone curve.

Each pixel is the mean over sample points of the pixel (`worker.ruler.camera.frame_offsets`, as the
page's running mean of jittered frames) of the radiance (W/(sr m^2), linear RGB) leaving the
first surface the page draws toward the eye, 0 where a point sees nothing. The page draws the
level set from both sides, the walls and the light only from inside the box (a wall seen from
outside lets the view through), and no emitter sphere; the light quad shows its Le. A visible
point's radiance is traced by `worker.transport.estimate_radiance` toward the side seen, with the
level set's interpolated per-vertex gradient normal as the page shades it (the walls' inward
normal on the walls), one call per material.

`luminance_error` is `worker.ruler.accuracy`'s measure over pixels (each weighted 1): the relative RMS
of Rec. 709 luminance, less the reference's noise, leaving out the pixels that show the light
quad (its Le is no part of the lighting the grid predicts, and a few such pixels would outweigh
all the others). `display` is the page's tone curve
(web/draw/render.js PRESENT_FS), for pictures and image metrics.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from illumgrid.worker.ruler.accuracy import luminance, luminance_stderr, relative_rms
from illumgrid.worker.ruler.camera import PinholeCamera
from illumgrid.worker.levelset import LevelSet
from illumgrid.worker.scene import Scene, SceneGeometry, SurfaceMaterial, scene_geometry
from illumgrid.worker.transport import TransportSettings, estimate_radiance

BACKGROUND = np.array([0.06, 0.06, 0.07])  # the page's background, display values
_MAX_PASSES = 8  # walls seen from outside a ray may pass through on its way to what it shows


class ImageError(ValueError):
    """An image that cannot be rendered as asked."""


@dataclass(frozen=True, eq=False)
class RenderedImage:
    """A linear image, rows top to bottom.

    Attributes
    ----------
    radiance : ndarray, float32, shape (H, W, 3)
        Mean radiance over each pixel's sample points, W/(sr m^2), 0 for points that see nothing
        (so: radiance times coverage, as the page's accumulation target holds it).
    stderr : ndarray, float32, shape (H, W, 3)
        Standard error of `radiance` from the traced paths (NaN with one path per point).
    coverage : ndarray, float32, shape (H, W)
        Fraction of each pixel's sample points that see a drawn surface.
    light : ndarray, float32, shape (H, W)
        Fraction of each pixel's sample points that see the light quad itself.
    """

    radiance: np.ndarray
    stderr: np.ndarray
    coverage: np.ndarray
    light: np.ndarray


def render_image(scene: Scene, level_set: LevelSet | None, camera: PinholeCamera, width: int,
                 height: int, samples: int, rng: np.random.Generator, *,
                 offsets: np.ndarray | None = None, walls: bool = True,
                 settings: TransportSettings | None = None,
                 progress: Callable[[int, int], None] | None = None) -> RenderedImage:
    """Path-trace what the page shows of `scene` and `level_set` through `camera`.

    Parameters
    ----------
    scene : Scene
    level_set : LevelSet or None
        The isosurface drawn (world xyz), or None for the box alone.
    camera : PinholeCamera
    width, height : int
        Image size, pixels.
    samples : int
        Paths per visible sample point.
    rng : numpy.random.Generator
        Source of every random number.
    offsets : ndarray, shape (k, 2), optional
        Sample points of a pixel (see `PinholeCamera.rays`); default its centre.
    walls : bool
        Whether the walls and the light are drawn (the page's walls option).
    settings : TransportSettings, optional
    progress : callable, optional
        Called as ``progress(done, total)`` after each sample point of the pixels is traced.

    Returns
    -------
    RenderedImage
    """
    if samples < 1:
        raise ImageError(f"samples must be >= 1, got {samples}")
    vertices, faces = (None, None) if level_set is None else (level_set.vertices, level_set.faces)
    geometry = scene_geometry(scene, vertices, faces)
    settings = settings or TransportSettings()
    offsets = np.full((1, 2), 0.5) if offsets is None else np.asarray(offsets, np.float64).reshape(-1, 2)
    k = len(offsets)
    L = np.zeros((height, width, 3), np.float64)
    var, coverage, light = np.zeros_like(L), np.zeros((height, width)), np.zeros((height, width))
    for i, offset in enumerate(offsets):  # one sample point of every pixel at a time: bounded memory
        Li, vi, ci, li = _trace_pixels(geometry, scene, level_set, camera, width, height, offset[None],
                                       samples, rng, walls, settings)
        L, var, coverage, light = L + Li, var + vi, coverage + ci, light + li
        if progress:
            progress(i + 1, k)
    f32 = lambda a: np.ascontiguousarray(a, np.float32)
    return RenderedImage(radiance=f32(L / k), stderr=f32(np.sqrt(var) / k), coverage=f32(coverage / k),
                         light=f32(light / k))


def _trace_pixels(geometry: SceneGeometry, scene: Scene, level_set: LevelSet | None, camera: PinholeCamera,
                  width: int, height: int, offset: np.ndarray, samples: int, rng: np.random.Generator,
                  walls: bool, settings: TransportSettings):
    """One sample point per pixel: radiance (H, W, 3), its variance, whether it sees a drawn
    surface and whether it sees the light quad (H, W), as float64."""
    origins, directions = camera.rays(width, height, offset)
    o, d = origins.reshape(-1, 3), directions.reshape(-1, 3)
    prim, x = first_drawn_hit(geometry, scene, o, d, walls=walls, threads=settings.threads)
    L = np.zeros((len(o), 3), np.float64)
    var = np.zeros((len(o), 3), np.float64)
    material = np.where(prim >= 0, geometry.material.take(np.maximum(prim, 0)), -1)
    table = geometry.materials
    light = table.index("light")
    material[(material == table.index("ceiling")) & on_light(scene, x)] = light
    L[material == light] = scene.light.radiance
    normals = _shading_normals(geometry, scene, level_set, prim, x, d)
    for m in np.unique(material[(material >= 0) & (material != light)]):
        sel = np.flatnonzero(material == m)
        surface = SurfaceMaterial(albedo=table.albedo[m], transmission=table.transmission[m], Le=table.Le[m])
        est = estimate_radiance(geometry, x[sel], normals[sel], surface, samples=samples, rng=rng,
                                settings=settings)
        L[sel] = est.total
        var[sel] = est.direct_stderr.astype(np.float64) ** 2 + est.indirect_stderr.astype(np.float64) ** 2
    shape = (height, width)
    return (L.reshape(*shape, 3), var.reshape(*shape, 3), (material >= 0).reshape(shape).astype(np.float64),
            (material == light).reshape(shape).astype(np.float64))


def first_drawn_hit(geometry: SceneGeometry, scene: Scene, origins: np.ndarray,
                    directions: np.ndarray, *, walls: bool = True, threads: int = 1
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The first triangle along each ray that the page draws, and where the ray meets it.

    Walls and the light count only when seen from inside the box (and `walls` holds), the
    emitter sphere never; past others the ray goes on.

    Returns
    -------
    prim : ndarray, int32, shape (n,)
        Triangle of `geometry`, -1 where the ray sees nothing drawn.
    points : ndarray, float32, shape (n, 3)
        World xyz of the hits (undefined where prim is -1).
    """
    table = geometry.materials
    inward = np.zeros((len(table.names), 3), np.float32)  # 0: drawn from both sides
    drawn = np.ones(len(table.names), bool)
    for w in scene.walls:
        inward[table.index(w.name)] = w.normal
    inward[table.index("light")] = scene.light.normal
    box = [table.index(w.name) for w in scene.walls] + [table.index("light")]
    drawn[box] = walls
    if "emitter" in table.names:
        drawn[table.index("emitter")] = False
    rays = geometry.ray_scene(threads)
    eps = np.float32(1e-6 * geometry.diagonal)
    o = np.array(origins, np.float32)
    prim = np.full(len(o), -1, np.int32)
    points = np.zeros_like(o)
    todo = np.arange(len(o))
    for _ in range(_MAX_PASSES):
        hits = rays.intersect(o[todo], directions[todo])
        found = hits.prim >= 0
        todo, p, t = todo[found], hits.prim[found], hits.t[found]
        if len(todo) == 0:
            break
        x = o[todo] + t[:, None] * directions[todo]
        m = geometry.material.take(p)
        facing = np.einsum("ij,ij->i", inward.take(m, axis=0), directions[todo]) <= 0
        keep = drawn.take(m) & facing
        prim[todo[keep]] = p[keep]
        points[todo[keep]] = x[keep]
        todo = todo[~keep]
        o[todo] = x[~keep] + eps * directions[todo]
    return prim, points


def on_light(scene: Scene, points: np.ndarray) -> np.ndarray:
    """Whether points (n, 3) of the light's plane lie on the light quad, world xyz.

    The page draws the quad in the ceiling's plane, in front of it in depth, so wherever the
    ceiling is seen inside the light's rectangle the light is what shows, whichever coplanar
    triangle the tracer reports first.
    """
    s, t = scene.light.coordinates(points).T
    return (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)


def _shading_normals(geometry: SceneGeometry, scene: Scene, level_set: LevelSet | None,
                     prim: np.ndarray, points: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Unit normals (n, 3) on the side each ray sees: the level set's vertex normals blended by
    the hit's barycentric coordinates and turned by `seen_side`, the walls' inward normals; 0
    where nothing is hit."""
    table = geometry.materials
    material = np.where(prim >= 0, geometry.material.take(np.maximum(prim, 0)), -1)
    n = np.zeros((len(prim), 3), np.float64)
    for w in scene.walls:
        n[material == table.index(w.name)] = w.normal
    obj = np.flatnonzero(material == table.index("object"))
    if level_set is not None and len(obj):
        first = int(np.argmax(geometry.material == table.index("object")))
        face = level_set.faces[prim[obj] - first]
        b = barycentric(level_set.vertices[face].astype(np.float64), points[obj].astype(np.float64))
        v = np.einsum("ij,ijk->ik", b, level_set.normals[face].astype(np.float64))
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-30)
        n[obj] = seen_side(v, geometry.face_normals[prim[obj]], directions[obj])
    return n.astype(np.float32)


def seen_side(normals: np.ndarray, face_normals: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Shading normals (n, 3) turned to the side of their triangles that rays along `directions`
    (n, 3) see, as the page shades a two-sided surface (web/light/passes.glsl.js SCENE_FS).

    The triangle's own normal (`face_normals`, any length and winding) decides the side: the
    shading normal keeps its sign where it lies on the eye's side of the triangle's plane and is
    negated where it does not. On a surface seen at a grazing angle the shading normal may point a
    little away from the eye while the triangle faces it; turning the shading normal itself to
    the eye would then light the surface from inside its solid (the top of the folded demo's brain,
    lit from the ceiling: traced 3x too dark, against the page).
    """
    toward_eye = np.einsum("ij,ij->i", np.asarray(face_normals, np.float64), directions) < 0
    agree = np.einsum("ij,ij->i", normals, face_normals) > 0
    return normals * np.where(toward_eye == agree, 1.0, -1.0)[:, None]


def barycentric(triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (n, 3) of points (n, 3) in the planes of triangles (n, 3, 3)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e1, e2, q = b - a, c - a, points - a
    d11, d12, d22 = (np.einsum("ij,ij->i", u, v) for u, v in ((e1, e1), (e1, e2), (e2, e2)))
    q1, q2 = np.einsum("ij,ij->i", q, e1), np.einsum("ij,ij->i", q, e2)
    det = d11 * d22 - d12 * d12
    det = np.where(np.abs(det) > 0, det, 1)
    v = (d22 * q1 - d12 * q2) / det
    w = (d11 * q2 - d12 * q1) / det
    return np.stack([1 - v - w, v, w], axis=1)


def display(radiance: np.ndarray, exposure: float, coverage: np.ndarray | None = None) -> np.ndarray:
    """The page's picture of a linear image: ACES (Narkowicz's fit) of radiance times
    `exposure`, a 1/2.2 gamma, over the page's background by `coverage`.

    Parameters
    ----------
    radiance : ndarray, shape (..., 3)
        Linear RGB, W/(sr m^2), times coverage (as `RenderedImage.radiance` and the page's
        `readFrame` give it).
    exposure : float
        The page's exposure factor (`readFrame().exposure`), per W/(sr m^2).
    coverage : ndarray, shape (...), optional
        Default 1 everywhere.

    Returns
    -------
    ndarray, float64, shape (..., 3)
        Display values in [0, 1].
    """
    L = np.asarray(radiance, np.float64)
    a = np.ones(L.shape[:-1]) if coverage is None else np.asarray(coverage, np.float64)
    c = np.where(a[..., None] > 0, L / np.where(a > 0, a, 1)[..., None], 0) * exposure
    aces = np.clip((c * (2.51 * c + 0.03)) / (c * (2.43 * c + 0.59) + 0.14), 0, 1)
    shown = aces ** (1 / 2.2)
    a = np.clip(a, 0, 1)[..., None]
    return BACKGROUND + (shown - BACKGROUND) * a


def page_exposure(walls_total: np.ndarray) -> float:
    """The page's default exposure factor for a bake (web/page/controller.js exposureBase): the walls'
    mean luminance near the middle of the tone curve, ``0.6 / mean Y`` of the baked total
    radiance (n, 3) at the wall vertices (W/(sr m^2)); 1 without walls or light.
    """
    total = np.asarray(walls_total, np.float64).reshape(-1, 3)
    mean = float(luminance(total).mean()) if len(total) else 0.0
    return 0.6 / mean if mean > 0 else 1.0


def luminance_error(radiance: np.ndarray, reference: RenderedImage, *, stderr: np.ndarray | None = None,
                    light: np.ndarray | None = None) -> float:
    """Noise-corrected relative RMS error of luminance of an image against a traced reference.

    Parameters
    ----------
    radiance : ndarray, shape (H, W, 3)
        Linear RGB, W/(sr m^2), times coverage (as the page's `readFrame`).
    reference : RenderedImage
        Same size; its standard error is the noise subtracted.
    stderr : ndarray, shape (H, W, 3), optional
        The image's own standard error (another traced image), subtracted too; NaN counts as 0.
    light : ndarray, shape (H, W), optional
        The image's own fraction of points on the light quad: those pixels are left out too.

    Returns
    -------
    float
        ``sqrt(max(0, sum (Y - Yref)^2 - sum (s_ref^2 + s^2)) / sum Yref^2)`` over the pixels
        where neither image sees any part of the light quad.
    """
    radiance = np.asarray(radiance, np.float64)
    if radiance.shape != reference.radiance.shape:
        raise ImageError(f"image is {radiance.shape}, its reference {reference.radiance.shape}")
    Y, Yref = luminance(radiance).ravel(), luminance(reference.radiance).ravel()
    noise2 = luminance_stderr(np.nan_to_num(reference.stderr)).ravel() ** 2
    if stderr is not None:
        noise2 = noise2 + luminance_stderr(np.nan_to_num(stderr)).ravel() ** 2
    seen = reference.light.ravel() == 0
    if light is not None:
        seen &= np.asarray(light).ravel() == 0
    return relative_rms(Y, Yref, noise2, seen.astype(np.float64))


def flip_error(reference: np.ndarray, test: np.ndarray) -> tuple[float, np.ndarray]:
    """Mean LDR FLIP (NVIDIA's perceptual difference, `flip_evaluator`) of two display images.

    Parameters
    ----------
    reference, test : ndarray, shape (H, W, 3)
        Display values in [0, 1] (sRGB-like, as `display` gives them).

    Returns
    -------
    (mean, map)
        The mean FLIP error and its per-pixel map (H, W), both in [0, 1].
    """
    try:
        import flip_evaluator
    except ImportError:
        raise ImageError("FLIP needs the flip-evaluator package: pip install flip-evaluator") from None
    error_map, mean, _ = flip_evaluator.evaluate(np.ascontiguousarray(reference, np.float32),
                                                 np.ascontiguousarray(test, np.float32), "LDR",
                                                 applyMagma=False)
    return float(mean), np.asarray(error_map).reshape(reference.shape[:2])
