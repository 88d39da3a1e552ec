"""The minimal scene of the paper: a Cornell-style box around the volume, its ceiling light, the
level set's material and an optional emissive sphere (the paper's glowing lesion).

A scene preset is a named set of `SceneSettings` values (`PRESETS`): ``cornell`` the paper's red
and green side walls, ``studio`` neutral grey ones of the same mean albedo under the same light.
`SceneSettings.solid` says which side of the level set is the object (its normals point out of it).

`build_scene` places everything in world xyz from the user-facing `SceneSettings`; `Scene` is a
frozen, JSON-serialisable description that another renderer can rebuild exactly.
`scene_geometry` turns it (plus a level set's mesh) into the triangle soup the tracer needs, and
`wall_points` tessellates the walls whose radiance is baked per level set.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal

import numpy as np
from scipy.ndimage import gaussian_filter
from pydantic import BaseModel, ConfigDict, Field, model_validator
from illumgrid.worker.rays import RayScene

RGB = tuple[float, float, float]
Vec3 = tuple[float, float, float]
UpAxis = Literal["+x", "-x", "+y", "-y", "+z", "-z"]

WHITE: RGB = (0.75, 0.75, 0.75)
RED: RGB = (0.63, 0.065, 0.05)
GREEN: RGB = (0.14, 0.45, 0.09)
# The studio's side walls: the mean over channels and over both of the Cornell box's coloured
# walls, so the box reflects as much light in all (averaged over RGB) with no tint.
GREY: RGB = (round(sum(RED + GREEN) / 6, 4),) * 3

ScenePreset = Literal["cornell", "studio"]
SolidSide = Literal["above", "below"]
PRESETS: dict[str, dict[str, RGB]] = {
    "cornell": {"wall_albedo": WHITE, "left_albedo": RED, "right_albedo": GREEN},
    "studio": {"wall_albedo": WHITE, "left_albedo": GREY, "right_albedo": GREY},
}
"""Each preset's `SceneSettings` values; a value given beside the preset wins over the preset's."""
# Fields added after plans and references were first hashed: left out of the hashes at these
# values, so the scenes that predate them keep their hashes (and their cached results).
_HASH_DEFAULTS = {"preset": "cornell", "solid": "above"}


class SceneError(ValueError):
    """A scene or scene geometry that cannot be built as asked."""


def _check_rgb_unit(v: RGB, name: str) -> RGB:
    if any(not (0.0 <= c <= 1.0) for c in v):
        raise ValueError(f"{name} must lie in [0, 1] per channel, got {v}")
    return v


class EmitterSettings(BaseModel):
    """An emissive sphere inside the volume (the paper's lesion).

    `units="box"`: `center` is given as fractions (0..1) of the volume's bounding box per axis and
    `radius` as a fraction of the box's largest extent; `units="world"`: both in world units.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    center: Vec3 = (0.5, 0.5, 0.5)
    radius: float = Field(0.05, gt=0)
    radiance: RGB = Field((8.0, 0.8, 0.4), description="Le, W/(sr m^2) in scene units")
    units: Literal["box", "world"] = "box"

    @model_validator(mode="after")
    def _radiance_non_negative(self):
        if any(c < 0 for c in self.radiance):
            raise ValueError(f"emitter radiance must be >= 0, got {self.radiance}")
        return self


class SceneSettings(BaseModel):
    """User-facing scene settings; every default reproduces the paper's Cornell box.

    `preset` fills in the walls' albedos of `PRESETS` (those not given); `solid` is the side of
    the level set ``f = c`` that is the object: ``above`` the region ``f > c`` (a bright blob in a
    CT or MRI), ``below`` the region ``f < c`` (a distance field, low inside its shape).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    preset: ScenePreset = Field("cornell", description="named walls: 'cornell' (red left, green right, as "
                                "the paper) or 'studio' (neutral grey sides of the same mean albedo)")
    solid: SolidSide = Field("above", description="which side of the isovalue is the object: 'above' "
                             "(values above it, e.g. bone in CT) or 'below' (e.g. a distance field)")
    margin: float = Field(0.15, ge=0, le=10,
                          description="gap between volume and walls, fraction of the volume's largest extent")
    up: UpAxis = "+z"
    light_size: float = Field(0.3, gt=0, le=0.95,
                              description="light's width and depth as fractions of the ceiling's")
    light_radiance: RGB = Field((16.0, 16.0, 16.0),
                                description="Le of the ceiling light, W/(sr m^2) in scene units")
    wall_albedo: RGB = WHITE
    left_albedo: RGB = RED
    right_albedo: RGB = GREEN
    albedo: RGB = Field((0.75, 0.75, 0.75), description="object's diffuse reflectance")
    transmission: RGB = Field((0.0, 0.0, 0.0), description="object's diffuse transmittance")
    emitter: EmitterSettings | None = None

    @model_validator(mode="before")
    @classmethod
    def _apply_preset(cls, data):
        if isinstance(data, dict) and data.get("preset") in PRESETS:
            data = {**PRESETS[data["preset"]], **data}
        return data

    def hash_exclude(self) -> set[str]:
        """The fields a hash of these settings leaves out: those added later, at their old values."""
        return {k for k, v in _HASH_DEFAULTS.items() if getattr(self, k) == v}

    @model_validator(mode="after")
    def _energy_conserving(self):
        for name in ("wall_albedo", "left_albedo", "right_albedo", "albedo", "transmission"):
            _check_rgb_unit(getattr(self, name), name)
        total = [a + t for a, t in zip(self.albedo, self.transmission)]
        if any(s > 1.0 + 1e-9 for s in total):
            raise ValueError(f"albedo + transmission must be <= 1 per channel, got {total}")
        if any(c < 0 for c in self.light_radiance):
            raise ValueError(f"light_radiance must be >= 0, got {self.light_radiance}")
        return self


class Quad(BaseModel):
    """A parallelogram ``corner + s*u + t*v``, s, t in [0, 1], world xyz.

    `normal` is unit and points into the box (for the light: down, the side that emits).
    """

    model_config = ConfigDict(frozen=True)
    name: str
    corner: Vec3
    u: Vec3
    v: Vec3
    normal: Vec3
    albedo: RGB = (0.0, 0.0, 0.0)

    def corners(self) -> np.ndarray:
        """The 4 corners (4, 3) float64 in order corner, +u, +u+v, +v."""
        c, u, v = (np.asarray(a, np.float64) for a in (self.corner, self.u, self.v))
        return np.stack([c, c + u, c + u + v, c + v])

    def coordinates(self, points: np.ndarray) -> np.ndarray:
        """(s, t) of world points (n, 3) along u and v, shape (n, 2): the quad is [0, 1]^2 (for
        points in its plane; u and v are orthogonal for every quad of the box)."""
        c, u, v = (np.asarray(a, np.float64) for a in (self.corner, self.u, self.v))
        d = np.asarray(points, np.float64).reshape(-1, 3) - c
        return np.stack([d @ u / (u @ u), d @ v / (v @ v)], axis=1)


class AreaLight(Quad):
    """The rectangular ceiling light: emits `radiance` (W/(sr m^2)) on the `normal` side."""

    radiance: RGB = (0.0, 0.0, 0.0)
    area: float = 0.0

    @classmethod
    def rect(cls, corner, u, v, radiance: RGB, name: str = "light") -> "AreaLight":
        """A light emitting on the side of ``cross(u, v)``; world xyz, radiance W/(sr m^2)."""
        c, u, v = (np.asarray(a, np.float64) for a in (corner, u, v))
        n = np.cross(u, v)
        area = float(np.linalg.norm(n))
        if area <= 0:
            raise SceneError("a light's edges u and v must span a rectangle")
        f = lambda a: tuple(map(float, a))
        return cls(name=name, corner=f(c), u=f(u), v=f(v), normal=f(n / area),
                   radiance=tuple(map(float, radiance)), area=area)


class Emitter(BaseModel):
    """An emissive sphere in world units, radiance Le in W/(sr m^2)."""

    model_config = ConfigDict(frozen=True)
    center: Vec3
    radius: float
    radiance: RGB


class Material(BaseModel):
    """A two-sided Lambertian material: reflectance, diffuse transmittance, emitted radiance."""

    model_config = ConfigDict(frozen=True)
    albedo: RGB = (0.0, 0.0, 0.0)
    transmission: RGB = (0.0, 0.0, 0.0)
    Le: RGB = (0.0, 0.0, 0.0)


@dataclass(frozen=True, eq=False)
class SurfaceMaterial:
    """Material of a batch of shading points; each field (3,) or (n, 3) RGB, broadcast to n."""

    albedo: np.ndarray
    transmission: np.ndarray
    Le: np.ndarray

    @classmethod
    def of(cls, material: "Material | SurfaceMaterial") -> "SurfaceMaterial":
        if isinstance(material, SurfaceMaterial):
            return material
        return cls(*(np.asarray(getattr(material, k), np.float32)
                     for k in ("albedo", "transmission", "Le")))


class Scene(BaseModel):
    """The whole scene in world units; `to_json` holds every piece of geometry."""

    model_config = ConfigDict(frozen=True)
    settings: SceneSettings
    box_lo: Vec3
    box_hi: Vec3
    up: Vec3
    right: Vec3
    forward: Vec3
    walls: tuple[Quad, ...]
    light: AreaLight
    object: Material
    emitter: Emitter | None = None

    def to_json(self) -> str:
        return self.model_dump_json()

    @classmethod
    def from_json(cls, text: str) -> "Scene":
        return cls.model_validate_json(text)

    def hash(self) -> str:
        """Stable hex digest of the scene's JSON (less `SceneSettings.hash_exclude`)."""
        text = self.model_dump_json(exclude={"settings": self.settings.hash_exclude()})
        return hashlib.sha256(text.encode()).hexdigest()

    def object_material(self) -> Material:
        return self.object

    def wall(self, name: str) -> Quad:
        for w in self.walls:
            if w.name == name:
                return w
        raise KeyError(name)


def _axis_vector(axis: int, sign: float = 1.0) -> np.ndarray:
    e = np.zeros(3)
    e[axis] = sign
    return e


def _quad(name: str, corner, u, v, inward, albedo=(0.0, 0.0, 0.0)) -> Quad:
    return Quad(name=name, corner=tuple(map(float, corner)), u=tuple(map(float, u)),
                v=tuple(map(float, v)), normal=tuple(map(float, inward)), albedo=albedo)


def build_scene(settings: SceneSettings, bounds_lo, bounds_hi) -> Scene:
    """Place the box, light, object material and emitter around a volume's bounding box.

    Parameters
    ----------
    settings : SceneSettings
    bounds_lo, bounds_hi : array_like, shape (3,)
        The volume's bounding box, world xyz.

    Returns
    -------
    Scene
        Walls `floor`, `ceiling`, `back`, `left`, `right` (open front, towards -forward), light in
        the ceiling centre, all in world xyz.
    """
    lo, hi = np.asarray(bounds_lo, np.float64), np.asarray(bounds_hi, np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(hi < lo):
        raise SceneError(f"bad volume bounds {bounds_lo} .. {bounds_hi}")
    extent = float(np.max(hi - lo)) or 1.0
    box_lo, box_hi = lo - settings.margin * extent, hi + settings.margin * extent
    a = "xyz".index(settings.up[1])
    sign = 1.0 if settings.up[0] == "+" else -1.0
    r_axis, d_axis = (a + 1) % 3, (a + 2) % 3
    up, forward = _axis_vector(a, sign), _axis_vector(d_axis)
    right = np.cross(forward, up)

    def at(up_side, right_side, depth_side):
        # corner of the box on the given sides (0 = min along up/right/forward, 1 = max)
        p = np.empty(3)
        for axis, vec, side in ((a, up, up_side), (r_axis, right, right_side), (d_axis, forward, depth_side)):
            positive = vec[axis] > 0
            p[axis] = (box_hi if positive == bool(side) else box_lo)[axis]
        return p

    c000, ceiling_corner = at(0, 0, 0), at(1, 0, 0)
    span_r, span_d, span_u = at(0, 1, 0) - c000, at(0, 0, 1) - c000, ceiling_corner - c000
    walls = (
        _quad("floor", c000, span_r, span_d, up, settings.wall_albedo),
        _quad("ceiling", ceiling_corner, span_r, span_d, -up, settings.wall_albedo),
        _quad("back", at(0, 0, 1), span_r, span_u, -forward, settings.wall_albedo),
        _quad("left", c000, span_d, span_u, right, settings.left_albedo),
        _quad("right", at(0, 1, 0), span_d, span_u, -right, settings.right_albedo),
    )
    s = settings.light_size
    lu, lv = span_r * s, span_d * s
    lcorner = ceiling_corner + span_r * (1 - s) / 2 + span_d * (1 - s) / 2
    light = AreaLight.rect(lcorner, lv, lu, settings.light_radiance)  # cross(lv, lu) = -up
    emitter = None
    if settings.emitter is not None:
        e = settings.emitter
        if e.units == "box":
            center = lo + np.asarray(e.center) * (hi - lo)
            radius = e.radius * extent
        else:
            center, radius = np.asarray(e.center, np.float64), e.radius
        emitter = Emitter(center=tuple(map(float, center)), radius=float(radius), radiance=e.radiance)
    return Scene(settings=settings, box_lo=tuple(map(float, box_lo)), box_hi=tuple(map(float, box_hi)),
                 up=tuple(map(float, up)), right=tuple(map(float, right)),
                 forward=tuple(map(float, forward)), walls=walls, light=light,
                 object=Material(albedo=settings.albedo, transmission=settings.transmission),
                 emitter=emitter)


# ----------------------------------------------------------------------------- tracer geometry


@dataclass(frozen=True, eq=False)
class MaterialTable:
    """Materials of a `SceneGeometry`, one row per material index, all (K, 3) float32 RGB.

    `Le` is the radiance a path collects when it hits the material; the area light's own emission
    is counted by next-event estimation instead, so its row is 0 (and it reflects nothing).
    """

    names: tuple[str, ...]
    albedo: np.ndarray
    transmission: np.ndarray
    Le: np.ndarray

    @classmethod
    def from_materials(cls, named: dict[str, Material]) -> "MaterialTable":
        rows = list(named.values())
        stack = lambda k: np.asarray([getattr(m, k) for m in rows], np.float32).reshape(-1, 3)
        return cls(tuple(named), stack("albedo"), stack("transmission"), stack("Le"))

    def index(self, name: str) -> int:
        return self.names.index(name)


@dataclass(frozen=True, eq=False)
class SceneGeometry:
    """What the tracer needs: a triangle soup with a material per triangle, and the area light.

    Parameters
    ----------
    triangles : ndarray, float32, shape (m, 3, 3)
        World xyz corners.
    material : ndarray, int32, shape (m,)
        Row of `materials` per triangle.
    materials : MaterialTable
    light : AreaLight or None
        Sampled by next-event estimation; its quad should also be among the triangles (with a
        black, non-emitting material) so it blocks and ends paths.
    """

    triangles: np.ndarray
    material: np.ndarray
    materials: MaterialTable
    light: AreaLight | None = None
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        tri = np.ascontiguousarray(self.triangles, np.float32)
        mat = np.ascontiguousarray(self.material, np.int32).reshape(-1)
        if tri.ndim != 3 or tri.shape[1:] != (3, 3) or len(tri) != len(mat):
            raise SceneError(f"triangles {tri.shape} and material {mat.shape} do not match")
        if len(mat) and (mat.min() < 0 or mat.max() >= len(self.materials.names)):
            raise SceneError("material index out of the material table")
        object.__setattr__(self, "triangles", tri)
        object.__setattr__(self, "material", mat)

    @classmethod
    def from_parts(cls, parts: dict[str, tuple[np.ndarray, Material]],
                   light: AreaLight | None = None) -> "SceneGeometry":
        """Geometry from named (triangles (k, 3, 3) world xyz, Material) parts; the light's quad
        is added as a black, non-emitting part named after it."""
        named = {name: m for name, (_, m) in parts.items()}
        tris = [np.asarray(t, np.float32).reshape(-1, 3, 3) for t, _ in parts.values()]
        if light is not None:
            named[light.name] = Material()
            tris.append(quad_triangles(light.corners()).astype(np.float32))
        table = MaterialTable.from_materials(named)
        material = np.concatenate([np.full(len(t), i, np.int32) for i, t in enumerate(tris)])
        return cls(np.concatenate(tris), material, table, light)

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_cache"] = {}
        state.pop("face_normals", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)

    @cached_property
    def face_normals(self) -> np.ndarray:
        """Unit geometric normals (m, 3) float32 (winding order; the tracer treats faces as two-sided)."""
        t = self.triangles.astype(np.float64)
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(length > 0, n / np.where(length > 0, length, 1), [0.0, 0.0, 1.0])
        return n.astype(np.float32)

    @property
    def diagonal(self) -> float:
        """Length of the soup's bounding-box diagonal, world units."""
        flat = self.triangles.reshape(-1, 3)
        return float(np.linalg.norm(flat.max(0) - flat.min(0)))

    def ray_scene(self, threads: int = 1):
        """The Embree scene over `triangles`, built once per process (never pickled)."""
        key = ("rays", threads)
        if key not in self._cache:
            self._cache[key] = RayScene(self.triangles, threads=threads)
        return self._cache[key]


def quad_triangles(corners: np.ndarray) -> np.ndarray:
    """Two triangles (2, 3, 3) of a quad given by its 4 corners in order (shared diagonal 0-2)."""
    c = np.asarray(corners)
    return np.stack([c[[0, 1, 2]], c[[0, 2, 3]]])


def closed_box_triangles(lo, hi) -> np.ndarray:
    """The 12 triangles (12, 3, 3) float32 of the closed axis-aligned box [lo, hi], world xyz."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    corner = lambda b: np.where(np.asarray(b, bool), hi, lo)  # b: (x, y, z) in {0, 1}
    faces = []
    for axis in range(3):
        r, d = (axis + 1) % 3, (axis + 2) % 3
        for side in (0, 1):
            def c(i, j):
                b = [0, 0, 0]
                b[axis], b[r], b[d] = side, i, j
                return corner(b)
            faces.append(quad_triangles(np.stack([c(0, 0), c(1, 0), c(1, 1), c(0, 1)])))
    return np.concatenate(faces).astype(np.float32)


def _snap(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    # make box corners bit-identical wherever walls share them, so no ray slips between quads
    tol = 1e-9 * float(np.max(hi - lo))
    p = points.copy()
    for bound in (lo, hi):
        near = np.abs(p - bound) <= tol
        p = np.where(near, bound, p)
    return p


def _ring_triangles(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """8 triangles filling a quad `outer` minus the quad `inner` inside it.

    Each outer corner is joined to the inner corner nearest it, so the two quads may list their
    corners in either order (the light's edges run the other way round from the ceiling's);
    joined in mismatched order the triangles would cross each other and cover the hole.
    """
    d = np.linalg.norm(np.asarray(outer)[:, None] - np.asarray(inner)[None], axis=2)
    inner = np.asarray(inner)[np.argmin(d, axis=1)]
    tris = []
    for i in range(4):
        j = (i + 1) % 4
        tris += [np.stack([outer[i], outer[j], inner[j]]), np.stack([outer[i], inner[j], inner[i]])]
    return np.stack(tris)


def icosphere(center, radius: float, subdivisions: int = 3) -> np.ndarray:
    """Triangles (20 * 4**subdivisions, 3, 3) of a sphere, world xyz."""
    phi = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, phi, 0], [1, phi, 0], [-1, -phi, 0], [1, -phi, 0], [0, -1, phi], [0, 1, phi],
                  [0, -1, -phi], [0, 1, -phi], [phi, 0, -1], [phi, 0, 1], [-phi, 0, -1], [-phi, 0, 1]],
                 np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    tri = v[f]
    for _ in range(subdivisions):
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        tri = np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    tri /= np.linalg.norm(tri, axis=2, keepdims=True)
    return (np.asarray(center, np.float64) + radius * tri).astype(np.float32)


def scene_geometry(scene: Scene, object_vertices: np.ndarray | None,
                   object_faces: np.ndarray | None, *, sphere_subdivisions: int = 3) -> SceneGeometry:
    """The triangle soup of the scene: walls, light, object mesh and emitter sphere.

    Parameters
    ----------
    scene : Scene
    object_vertices : ndarray (p, 3) world xyz, or None for no object
    object_faces : ndarray (q, 3) int vertex indices, or None
    sphere_subdivisions : int
        Icosphere refinement of the emitter (3: 1280 triangles).

    Returns
    -------
    SceneGeometry
        Materials named after the walls, plus `light`, `object` and `emitter`.
    """
    lo, hi = np.asarray(scene.box_lo), np.asarray(scene.box_hi)
    named = {w.name: Material(albedo=w.albedo) for w in scene.walls}
    named["light"] = Material()
    named["object"] = scene.object
    if scene.emitter is not None:
        named["emitter"] = Material(Le=scene.emitter.radiance)
    table = MaterialTable.from_materials(named)
    parts, mats = [], []

    def add(tri: np.ndarray, name: str) -> None:
        parts.append(np.asarray(tri, np.float32).reshape(-1, 3, 3))
        mats.append(np.full(len(parts[-1]), table.index(name), np.int32))

    light_corners = _snap(scene.light.corners(), lo, hi)
    for w in scene.walls:
        corners = _snap(w.corners(), lo, hi)
        if w.name == "ceiling":
            add(_ring_triangles(corners, light_corners), w.name)
        else:
            add(quad_triangles(corners), w.name)
    add(quad_triangles(light_corners), "light")
    if object_vertices is not None and object_faces is not None and len(object_faces):
        add(np.asarray(object_vertices, np.float32)[np.asarray(object_faces)], "object")
    if scene.emitter is not None:
        add(icosphere(scene.emitter.center, scene.emitter.radius, sphere_subdivisions), "emitter")
    return SceneGeometry(np.concatenate(parts), np.concatenate(mats), table, scene.light)


# ----------------------------------------------------------------------------- baked walls


@dataclass(frozen=True, eq=False)
class WallMesh:
    """A tessellation of the 5 walls whose radiance is baked per level set (world xyz).

    vertices, normals (into the box), albedo: (n, 3) float32; faces: (m, 3) int32;
    wall: (n,) int32 index into `names`. `points` are where the vertices' radiance is estimated:
    the vertices moved `WALL_INSET` of the wall's edges inside their own wall, so a vertex on an
    edge or a corner takes the limit from inside its wall (not the neighbouring wall's plane,
    which its rays would start on).
    """

    vertices: np.ndarray
    points: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray
    wall: np.ndarray
    names: tuple[str, ...]

    def material(self) -> SurfaceMaterial:
        """The walls' material per vertex, for `estimate_radiance`."""
        zero = np.zeros(3, np.float32)
        return SurfaceMaterial(albedo=self.albedo, transmission=zero, Le=zero)


WALL_INSET = 1e-4  # fraction of a wall's edge; its direct light changes by ~1e-4 over it


def wall_points(scene: Scene, resolution: int = 16) -> WallMesh:
    """Grid of (resolution+1)^2 vertices per wall, 2 * resolution^2 triangles per wall."""
    if resolution < 1:
        raise SceneError(f"wall resolution must be >= 1, got {resolution}")
    s = np.linspace(0.0, 1.0, resolution + 1)
    ss, tt = np.meshgrid(s, s, indexing="ij")
    ss, tt = ss.reshape(-1, 1), tt.reshape(-1, 1)
    r1 = resolution + 1
    i, j = np.meshgrid(np.arange(resolution), np.arange(resolution), indexing="ij")
    a, b, c, d = i * r1 + j, (i + 1) * r1 + j, (i + 1) * r1 + j + 1, i * r1 + j + 1
    cell = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    inside = lambda a: np.clip(a, WALL_INSET, 1 - WALL_INSET)
    verts, points, faces, normals, albedo, wall = [], [], [], [], [], []
    for k, w in enumerate(scene.walls):
        p = np.asarray(w.corner) + ss * np.asarray(w.u) + tt * np.asarray(w.v)
        points.append(np.asarray(w.corner) + inside(ss) * np.asarray(w.u) + inside(tt) * np.asarray(w.v))
        n = np.asarray(w.normal)
        # wind faces counter-clockwise seen from inside the box
        f = cell if np.dot(np.cross(w.u, w.v), n) > 0 else cell[:, ::-1]
        faces.append(f + k * r1 * r1)
        verts.append(p)
        normals.append(np.broadcast_to(n, p.shape))
        albedo.append(np.broadcast_to(np.asarray(w.albedo), p.shape))
        wall.append(np.full(len(p), k))
    cat = lambda x, t: np.ascontiguousarray(np.concatenate(x), dtype=t)
    return WallMesh(cat(verts, np.float32), cat(points, np.float32), cat(faces, np.int32), cat(normals, np.float32),
                    cat(albedo, np.float32), cat(wall, np.int32), tuple(w.name for w in scene.walls))


def smooth_walls(values: np.ndarray, resolution: int, sigma_cells: float) -> np.ndarray:
    """Each wall's vertex values smoothed by a Gaussian of `sigma_cells` cells of its mesh.

    Parameters
    ----------
    values : ndarray, shape (..., 5 * (resolution + 1)^2, C)
        Per-vertex values laid out as `wall_points` lays out the vertices (wall-major, then the
        wall's u index, then v); leading axes (e.g. level sets) are kept apart.
    resolution : int
        Cells per wall edge of the mesh.
    sigma_cells : float
        Gaussian width in cells; 0 returns the values unchanged. At a wall's edges the filter
        repeats the edge vertices (no light from the neighbouring wall's plane).

    Returns
    -------
    ndarray, float64, same shape as `values`
    """
    values = np.asarray(values, np.float64)
    if sigma_cells <= 0:
        return values
    r1 = resolution + 1
    lead, channels = values.shape[:-2], values.shape[-1]
    if values.shape[-2] != 5 * r1 * r1:
        raise SceneError(f"{values.shape[-2]} wall values do not fit five {r1} x {r1} vertex grids")
    grids = values.reshape(lead + (5, r1, r1, channels))
    sigma = (0,) * (len(lead) + 1) + (sigma_cells, sigma_cells, 0)
    return gaussian_filter(grids, sigma, mode="nearest").reshape(values.shape)

