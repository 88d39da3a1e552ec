"""Closed forms of light transport that judge the tracer without sharing any of its code.

Every answer here comes from geometry alone (no rays, no random numbers):

- `polygon_irradiance`: Lambert's formula for the irradiance a uniformly emitting planar polygon
  gives a point, exact for any polygon wholly above the point's horizon;
- `SphericalCavity`: inside a closed diffuse sphere every point sees every other with form factor
  dA / (4 pi R^2), so once light has bounced off the wall it is uniform and every further bounce is
  a geometric series (a small light keeps its occlusion below 1e-4);
- `one_bounce_quadrature`: light reflected once off a flat diffuse plate lit by a rectangle,
  integrated by Gauss-Legendre quadrature over the plate (converged to 1e-6);
- `emitter_irradiance`: the irradiance of an emissive polyhedron (our sphere emitter), summed
  facet by facet with Lambert's formula.

Units: radiance in W/(sr m^2) (scene units), irradiance in W/m^2, world xyz throughout. The
scene classes of `worker.scene` describe the cavity to the tracer; nothing here traces a ray.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from illumgrid.worker.scene import AreaLight, Material, SceneGeometry, icosphere


class ClosedFormError(ValueError):
    """A configuration the closed form does not cover (a polygon below the horizon)."""


def polygon_irradiance(points: np.ndarray, normals: np.ndarray, polygon: np.ndarray,
                       *, horizon_tol: float = 1e-6) -> np.ndarray:
    """Irradiance per unit radiance, E / L (sr), from a Lambertian polygon at each point.

    Lambert's formula ``E / L = 1/2 |sum_i theta_i n . g_i|``, with ``theta_i`` the angle the edge
    (v_i, v_i+1) subtends at the point and ``g_i`` the unit normal of the plane through the point
    and that edge. The polygon emits toward every point here (one-sidedness is the caller's).

    Parameters
    ----------
    points, normals : ndarray, shape (n, 3)
        Receiving points (world xyz) and their unit normals.
    polygon : ndarray, shape (k, 3) or (n, k, 3)
        Vertices in order around the polygon, world xyz; one polygon for all points or one each.
    horizon_tol : float
        How far a vertex may lie below a point's tangent plane, as a fraction of its distance
        (rounding of float32 inputs).

    Returns
    -------
    ndarray, float64, shape (n,)
        ``pi`` times the point-to-polygon form factor.

    Raises
    ------
    ClosedFormError
        If a vertex lies below a point's horizon (the formula would need clipping there).
    """
    x = np.asarray(points, np.float64).reshape(-1, 1, 3)
    n = np.asarray(normals, np.float64).reshape(-1, 3)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    v = np.asarray(polygon, np.float64)
    r = (v if v.ndim == 3 else v[None]) - x                      # (n, k, 3)
    height = np.einsum("nkc,nc->nk", r, n)
    if np.any(height < -horizon_tol * np.linalg.norm(r, axis=2)):
        raise ClosedFormError("a polygon vertex lies below a receiving point's horizon")
    r_next = np.roll(r, -1, axis=1)
    cross = np.cross(r, r_next)
    norm = np.linalg.norm(cross, axis=2)
    cos_theta = np.einsum("nkc,nkc->nk", r, r_next) / (np.linalg.norm(r, axis=2) * np.linalg.norm(r_next, axis=2))
    theta = np.arccos(np.clip(cos_theta, -1.0, 1.0))
    g = cross / np.where(norm > 0, norm, 1.0)[..., None]
    return 0.5 * np.abs(np.einsum("nkc,nc,nk->n", g, n, theta))


def rectangle_irradiance(points: np.ndarray, normals: np.ndarray, corner, u, v,
                         emit_normal) -> np.ndarray:
    """E / L (sr) of a one-sided rectangle ``corner + s u + t v`` emitting toward `emit_normal`.

    Points behind the emitting side or in its plane get 0. Shapes as `polygon_irradiance`.
    """
    c, u, v = (np.asarray(a, np.float64) for a in (corner, u, v))
    quad = np.stack([c, c + u, c + u + v, c + v])
    x = np.asarray(points, np.float64).reshape(-1, 3)
    d = x - (c + (u + v) / 2)
    # points in the rectangle's own plane (rounding aside) see it edge-on: no light
    size = np.linalg.norm(u) + np.linalg.norm(v)
    front = d @ np.asarray(emit_normal, np.float64) > 1e-6 * (np.linalg.norm(d, axis=1) + size)
    out = np.zeros(len(x))
    if front.any():
        out[front] = polygon_irradiance(x[front], np.asarray(normals).reshape(-1, 3)[front], quad)
    return out


def emitter_irradiance(points: np.ndarray, normals: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """E / L (sr) of a closed convex emissive polyhedron seen from outside.

    Each triangle facing a point adds Lambert's formula; the facing ones tile the silhouette
    without overlap. Every vertex of a facing triangle must lie above the point's horizon.

    Parameters
    ----------
    points, normals : ndarray, shape (n, 3)
    triangles : ndarray, shape (m, 3, 3)
        The polyhedron's triangles, world xyz (any winding).
    """
    tri = np.asarray(triangles, np.float64)
    x = np.asarray(points, np.float64).reshape(-1, 3)
    nrm = np.asarray(normals, np.float64).reshape(-1, 3)
    centre = tri.reshape(-1, 3).mean(axis=0)
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centroid = tri.mean(axis=1)
    face_n *= np.sign(np.einsum("mc,mc->m", face_n, centroid - centre))[:, None]   # outward
    out = np.zeros(len(x))
    for i in range(len(x)):
        facing = np.einsum("mc,mc->m", face_n, x[i] - centroid) > 0
        k = int(facing.sum())
        out[i] = polygon_irradiance(np.repeat(x[i:i + 1], k, 0), np.repeat(nrm[i:i + 1], k, 0),
                                    tri[facing]).sum()
    return out


# ----------------------------------------------------------------------------- one bounce


def gauss_legendre_rectangle(corner, u, v, panels: int, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes (N, 3) world xyz and weights (N,) (world units^2) of a tensor Gauss-Legendre rule
    over ``corner + s u + t v``, s, t in [0, 1], split into panels x panels squares."""
    g, w = np.polynomial.legendre.leggauss(order)
    edges = np.arange(panels) / panels
    s = (edges[:, None] + (g[None, :] + 1) / (2 * panels)).ravel()
    ws = np.tile(w / (2 * panels), panels)
    ss, tt = np.meshgrid(s, s, indexing="ij")
    weight = np.outer(ws, ws).ravel()
    c, u, v = (np.asarray(a, np.float64) for a in (corner, u, v))
    nodes = c + ss.reshape(-1, 1) * u + tt.reshape(-1, 1) * v
    return nodes, weight * np.linalg.norm(np.cross(u, v))


def one_bounce_quadrature(points: np.ndarray, normals: np.ndarray, *, plate_corner, plate_u, plate_v,
                          plate_albedo: float, light_corner, light_u, light_v, light_normal,
                          light_radiance: float, panels: int = 8, order: int = 16) -> np.ndarray:
    """Irradiance (n,) W/m^2 the points receive after exactly one bounce off a diffuse plate
    (their indirect radiance is albedo / pi times it): ``int L_plate(y) cos_x cos_y / r^2 dA_y``.

    ``L_plate(y) = plate_albedo / pi * light_radiance * E/L(y)``, the plate's normal facing the
    light. The points must see the whole plate above their horizon and nothing may lie between
    (the caller's scene: the plate, the light, and points in free space).
    """
    pc, pu, pv = (np.asarray(a, np.float64) for a in (plate_corner, plate_u, plate_v))
    pn = np.cross(pu, pv)
    pn /= np.linalg.norm(pn)
    lc = np.asarray(light_corner, np.float64)
    if (lc - pc) @ pn < 0:
        pn = -pn
    nodes, weights = gauss_legendre_rectangle(pc, pu, pv, panels, order)
    E = rectangle_irradiance(nodes, np.broadcast_to(pn, nodes.shape), lc, light_u, light_v, light_normal)
    L_plate = plate_albedo / np.pi * light_radiance * E
    x = np.asarray(points, np.float64).reshape(-1, 3)
    nx = np.asarray(normals, np.float64).reshape(-1, 3)
    out = np.empty(len(x))
    for i in range(len(x)):
        d = nodes - x[i]
        r2 = np.einsum("nc,nc->n", d, d)
        cos_x = d @ nx[i] / np.sqrt(r2)
        cos_y = -(d @ pn) / np.sqrt(r2)
        if np.any(cos_x < -1e-12) or np.any(cos_y < -1e-12):
            raise ClosedFormError("the plate must lie wholly above the point's horizon, facing it")
        out[i] = np.sum(weights * L_plate * cos_x * cos_y / r2)
    return out


# ----------------------------------------------------------------------------- spherical cavity


@dataclass(frozen=True)
class SphericalCavity:
    """A closed diffuse sphere (radius `radius`, centre 0, world xyz) lit by a small square light
    of side `light_side` at height `light_height` (the centre: far from every wall point, so its
    quad hides under 1e-4 of any point's view), emitting downward with radiance `light_radiance`.

    The wall is tessellated as an icosphere of the given subdivisions (vertices on the sphere); the
    light's quad is black on both sides and occludes.
    """

    radius: float = 1.0
    albedo: tuple[float, float, float] = (0.8, 0.5, 0.25)
    light_side: float = 0.02
    light_height: float = 0.0
    light_radiance: float = 1000.0
    subdivisions: int = 5

    def light(self):
        """The light's corner, edges u and v, and emitting normal (down, -z)."""
        h, s = self.light_height, self.light_side
        corner = np.array([-s / 2, -s / 2, h])
        return corner, np.array([0.0, s, 0.0]), np.array([s, 0.0, 0.0]), np.array([0.0, 0.0, -1.0])

    def triangles(self) -> np.ndarray:
        """The tessellated wall (m, 3, 3) float32, world xyz."""
        return icosphere((0.0, 0.0, 0.0), self.radius, self.subdivisions)

    def geometry(self) -> SceneGeometry:
        """The cavity as the tracer's triangle soup: the wall, and the light's black quad."""
        corner, u, v, _ = self.light()
        light = AreaLight.rect(corner, u, v, (self.light_radiance,) * 3)
        return SceneGeometry.from_parts({"wall": (self.triangles(), Material(albedo=self.albedo))}, light=light)

    def wall_samples(self, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Centroids (count, 3) of distinct random facets and their inward unit normals."""
        tri = self.triangles()
        t = tri[rng.choice(len(tri), count, replace=False)].astype(np.float64)
        x = t.mean(axis=1)
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        n *= np.sign(np.einsum("ij,ij->i", n, -x))[:, None]
        return x, n / np.linalg.norm(n, axis=1, keepdims=True)

    def wall_area(self, triangles: np.ndarray) -> float:
        t = np.asarray(triangles, np.float64)
        return float(0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum())

    def direct(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Direct radiance (n, 3) leaving wall points toward their inward normals."""
        corner, u, v, ln = self.light()
        E = self.light_radiance * rectangle_irradiance(points, normals, corner, u, v, ln)
        return np.asarray(self.albedo)[None] / np.pi * E[:, None]

    def indirect(self, triangles: np.ndarray) -> np.ndarray:
        """Indirect radiance (3,) leaving every wall point: ``rho/pi * rho Phi / A / (1 - rho)``,
        with Phi the light's flux (pi L A_light) and A the tessellated wall's area."""
        rho = np.asarray(self.albedo, np.float64)
        flux = np.pi * self.light_radiance * self.light_side ** 2
        return rho / np.pi * rho * flux / self.wall_area(triangles) / (1 - rho)


# ----------------------------------------------------------------------------- plate and emitter


@dataclass(frozen=True)
class LitPlate:
    """A square plate [-1, 1]^2 at z = 0 (world xyz) of a two-sided Lambertian material, under a
    square light of side `light_side` centred at height `light_height`, emitting down."""

    albedo: tuple[float, float, float] = (0.6, 0.6, 0.6)
    transmission: tuple[float, float, float] = (0.0, 0.0, 0.0)
    light_side: float = 0.5
    light_height: float = 1.5
    light_radiance: float = 20.0

    def light(self) -> AreaLight:
        s = self.light_side
        return AreaLight.rect((-s / 2, -s / 2, self.light_height), (0.0, s, 0.0), (s, 0.0, 0.0),
                              (self.light_radiance,) * 3)

    def material(self) -> Material:
        return Material(albedo=self.albedo, transmission=self.transmission)

    def geometry(self) -> SceneGeometry:
        """The plate's two triangles and the light's black quad."""
        c = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float32)
        return SceneGeometry.from_parts({"plate": (c[[[0, 1, 2], [0, 2, 3]]], self.material())}, light=self.light())

    def direct(self, points: np.ndarray, facing_light: bool) -> np.ndarray:
        """Direct radiance (n, 3) leaving plate points on the light's side (reflected) or the far
        side (transmitted)."""
        light = self.light()
        up = np.broadcast_to([0.0, 0.0, 1.0], np.shape(points))
        E = self.light_radiance * rectangle_irradiance(points, up, light.corner, light.u, light.v, light.normal)
        k = np.asarray(self.albedo if facing_light else self.transmission)
        return k[None] / np.pi * E[:, None]

    def one_bounce(self, points: np.ndarray, normals: np.ndarray, **quadrature) -> np.ndarray:
        """Irradiance (n,) W/m^2 at points in free space from the light reflected once by the
        plate (grey albedo: its first channel); `one_bounce_quadrature`'s rule options."""
        light = self.light()
        return one_bounce_quadrature(points, normals, plate_corner=(-1.0, -1.0, 0.0), plate_u=(2.0, 0.0, 0.0),
                                     plate_v=(0.0, 2.0, 0.0), plate_albedo=self.albedo[0],
                                     light_corner=light.corner, light_u=light.u, light_v=light.v,
                                     light_normal=light.normal, light_radiance=self.light_radiance,
                                     **quadrature)


@dataclass(frozen=True)
class EmissiveSphere:
    """An emissive icosphere (radius 0.5 at the origin, world xyz, radiance `Le`) alone in space."""

    Le: tuple[float, float, float] = (8.0, 0.8, 0.4)
    subdivisions: int = 3

    def triangles(self) -> np.ndarray:
        return icosphere((0.0, 0.0, 0.0), 0.5, self.subdivisions)

    def geometry(self) -> SceneGeometry:
        return SceneGeometry.from_parts({"emitter": (self.triangles(), Material(Le=self.Le))})

    def viewers(self, count: int, rng: np.random.Generator, tilt: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
        """Points (count, 3) 1.2-3 units from the centre, normals facing it tilted by about `tilt`
        rad (the whole sphere stays above their horizon)."""
        d = rng.normal(size=(count, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        x = d * rng.uniform(1.2, 3.0, (count, 1))
        t = rng.normal(size=(count, 3)) * tilt
        n = -d + t - np.einsum("ij,ij->i", t, d)[:, None] * d
        return x, n / np.linalg.norm(n, axis=1, keepdims=True)

    def irradiance(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Irradiance (n, 3) W/m^2 from the polyhedron (`emitter_irradiance` times Le)."""
        return emitter_irradiance(points, normals, self.triangles())[:, None] * np.asarray(self.Le)[None]
