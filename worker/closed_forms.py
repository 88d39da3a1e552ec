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

Units: radiance in W/(sr m^2) (scene units), irradiance in W/m^2, world xyz throughout.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
