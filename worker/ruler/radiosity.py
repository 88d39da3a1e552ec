"""An independent estimator of the empty box: radiosity on the five walls, no rays.

The box is convex and empty, so every wall patch sees every other unoccluded and the light
transport is the radiosity equation ``B_i = rho_i (E_i + sum_j F_ij B_j)`` (B radiosity, W/m^2;
E the light's direct irradiance). Each wall is cut into `patches` x `patches` squares of constant
radiosity; the form factors from a point to a patch are exact (Lambert's polygon formula,
`worker.ruler.closed_forms`), averaged over Gauss points of the receiving patch; the light's quad is
black, as in the tracer's scene. At a query point the light is gathered exactly from the solved
patches:

    L_direct(x) = rho/pi * L_e * E/L(x, light)        L_indirect(x) = rho/pi * sum_j B_j F(x, j)

The discretisation error falls as the patches shrink; `benchmarks/ruler.py` extrapolates two sizes.
This module shares no code with the path tracer (`worker.transport`, `worker.rays`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from illumgrid.worker.ruler.closed_forms import gauss_legendre_rectangle, polygon_irradiance, rectangle_irradiance
from illumgrid.worker.scene import Scene


class RadiosityError(ValueError):
    """A scene this solver does not model (patches that do not meet the light's edges)."""


@dataclass(frozen=True)
class BoxRadiosity:
    """Solved radiosity of the empty box: patch corners (M, 4, 3) world xyz, wall index (M,),
    albedo (M, 3), radiosity B (M, 3) W/m^2; the light's direct irradiance E (M, 3) W/m^2 and the
    form factors F (M, M), both averaged over each receiving patch's Gauss points, so that
    ``B = albedo * (E + F @ B)``."""

    scene: Scene
    corners: np.ndarray
    wall: np.ndarray
    albedo: np.ndarray
    B: np.ndarray
    E: np.ndarray
    F: np.ndarray

    def radiance(self, points: np.ndarray, wall: np.ndarray, chunk: int = 256
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Direct and indirect radiance (n, 3) leaving wall points toward the box's inside.

        Parameters
        ----------
        points : ndarray, shape (n, 3)
            World xyz points on the walls, off the walls' edges.
        wall : ndarray of int, shape (n,)
            Index into ``scene.walls`` of each point's wall.
        """
        x = np.asarray(points, np.float64).reshape(-1, 3)
        walls = self.scene.walls
        n = np.asarray([walls[k].normal for k in wall], np.float64)
        rho = np.asarray([walls[k].albedo for k in wall], np.float64)
        E_light = _light_irradiance(self.scene, x, n)
        E_ind = np.zeros((len(x), 3))
        for k in range(len(walls)):
            at = np.flatnonzero(wall == k)
            others = np.flatnonzero((self.wall != k) & (self.B.max(axis=1) > 0))
            for s in range(0, len(at), chunk):
                i = at[s:s + chunk]
                E_ind[i] = _gather(x[i], n[i], self.corners[others], self.B[others])
        return rho / np.pi * E_light, rho / np.pi * E_ind


def _light_irradiance(scene: Scene, x: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The light's irradiance (len(x), 3) W/m^2 at points x with normals n."""
    light = scene.light
    unit = rectangle_irradiance(x, n, light.corner, light.u, light.v, light.normal)
    return unit[:, None] * np.asarray(light.radiance, np.float64)


def _gather(x: np.ndarray, n: np.ndarray, corners: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Irradiance (len(x), 3) at points x with normals n from patches of radiosity B."""
    m = len(corners)
    xs = np.repeat(x, m, axis=0)
    ns = np.repeat(n, m, axis=0)
    F = polygon_irradiance(xs, ns, np.tile(corners, (len(x), 1, 1))).reshape(len(x), m) / np.pi
    return F @ B


def _patches(scene: Scene, patches: int):
    light = scene.light
    corners, wall, albedo = [], [], []
    t = np.arange(patches + 1) / patches
    for k, w in enumerate(scene.walls):
        c, u, v = (np.asarray(a, np.float64) for a in (w.corner, w.u, w.v))
        du, dv = u / patches, v / patches
        for i in range(patches):
            for j in range(patches):
                p0 = c + t[i] * u + t[j] * v
                quad = np.stack([p0, p0 + du, p0 + du + dv, p0 + dv])
                rho = np.asarray(w.albedo, np.float64)
                if w.name == "ceiling":
                    inside = _inside_light(quad.mean(0), light)
                    corner_in = [_inside_light(q, light, strict=True) for q in quad]
                    if inside != all(_inside_light(q, light) for q in quad) or (not inside and any(corner_in)):
                        raise RadiosityError(f"{patches} patches per wall do not meet the light's edges")
                    if inside:
                        rho = np.zeros(3)   # the light's quad: black, as the tracer's scene has it
                corners.append(quad)
                wall.append(k)
                albedo.append(rho)
    return np.asarray(corners), np.asarray(wall), np.asarray(albedo)


def _inside_light(p, light, strict: bool = False) -> bool:
    s, t = light.coordinates(p)[0]
    tol = 1e-9
    if strict:
        return tol < s < 1 - tol and tol < t < 1 - tol
    return -tol <= s <= 1 + tol and -tol <= t <= 1 + tol


def solve_box(scene: Scene, patches: int = 20, order: int = 2, tol: float = 1e-12,
              chunk: int = 64) -> BoxRadiosity:
    """Solve the radiosity of the empty box of `scene`.

    Parameters
    ----------
    scene : Scene
        Its walls, light and albedos; the object is ignored.
    patches : int
        Squares per wall side; the light's edges must fall on patch edges.
    order : int
        Gauss points per side of a receiving patch for its form factors and direct light.
    tol : float
        Stop when the largest change of B falls below ``tol`` times the largest B.
    """
    corners, wall, albedo = _patches(scene, patches)
    M = len(corners)
    n = np.asarray([scene.walls[k].normal for k in wall], np.float64)
    E = np.zeros((M, 3))
    F = np.zeros((M, M))
    g = order * order
    # The receiving patch's mean over its Gauss points, by their weights (equal only up to order 2).
    _, weight = gauss_legendre_rectangle(np.zeros(3), np.eye(3)[0], np.eye(3)[1], 1, order)
    weight = weight / weight.sum()
    for s in range(0, M, chunk):
        i = np.arange(s, min(M, s + chunk))
        nodes = np.concatenate([gauss_legendre_rectangle(corners[a, 0], corners[a, 1] - corners[a, 0],
                                                         corners[a, 3] - corners[a, 0], 1, order)[0]
                                for a in i])                                   # (len(i) * g, 3)
        normals = np.repeat(n[i], g, axis=0)
        E[i] = np.einsum("pgc,g->pc", _light_irradiance(scene, nodes, normals).reshape(len(i), g, 3), weight)
        for k in range(len(scene.walls)):
            j = np.flatnonzero(wall != k)
            rows = np.flatnonzero(wall[i] == k)
            if len(rows) == 0:
                continue
            sub = (rows[:, None] * g + np.arange(g)).ravel()
            F_nodes = _gather(nodes[sub], normals[sub], corners[j], np.eye(len(j)))  # (rows*g, len(j))
            F[np.ix_(i[rows], j)] = np.einsum("pgj,g->pj", F_nodes.reshape(len(rows), g, len(j)), weight)
    B = albedo * E
    source = B.copy()
    for _ in range(10000):
        new = source + albedo * (F @ B)
        done = np.max(np.abs(new - B)) <= tol * np.max(np.abs(new))
        B = new
        if done:
            break
    return BoxRadiosity(scene=scene, corners=corners, wall=wall, albedo=albedo, B=B, E=E, F=F)
