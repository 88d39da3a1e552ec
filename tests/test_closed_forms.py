"""The path tracer against closed forms it shares no code with (`worker.ruler.closed_forms`).

Each check compares a noise-corrected deviation with a tolerance: a bias larger than the
tolerance fails whatever the noise, and the sample counts keep the noise well below it.
"""
from __future__ import annotations

import numpy as np
import pytest

from illumgrid.worker.ruler.closed_forms import (ClosedFormError, EmissiveSphere, LitPlate, SphericalCavity,
                                 gauss_legendre_rectangle, polygon_irradiance, rectangle_irradiance)
from illumgrid.worker.ruler.image import on_light
from illumgrid.worker.ruler.radiosity import RadiosityError, solve_box
from illumgrid.worker.scene import Material, SceneSettings, build_scene, scene_geometry, wall_points
from illumgrid.worker.transport import estimate_radiance


def relative_bias(estimate: np.ndarray, stderr: np.ndarray, expected: np.ndarray) -> tuple[float, float]:
    """Relative deviation of the mean estimate from the mean expected value, and its standard error."""
    n = len(estimate)
    bias = estimate.mean() / expected.mean() - 1
    sigma = np.sqrt(np.sum(np.square(stderr))) / n / expected.mean()
    return float(bias), float(sigma)


def noise_corrected_rms(estimate: np.ndarray, stderr: np.ndarray, expected: np.ndarray) -> float:
    """Per-point relative RMS deviation with the estimate's own noise variance subtracted."""
    excess = np.mean(np.square(estimate - expected) - np.square(stderr))
    return float(np.sqrt(max(excess, 0.0)) / np.sqrt(np.mean(np.square(expected))))


# ----------------------------------------------------------------------------- the closed forms


def test_polygon_formula_matches_brute_force_quadrature():
    corner, u, v = np.array([0.2, -0.3, 1.0]), np.array([0.7, 0.1, 0.0]), np.array([0.0, 0.5, 0.2])
    x = np.array([[0.1, 0.05, 0.0], [0.5, 0.2, -0.3]])
    n = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 0.9]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    nodes, w = gauss_legendre_rectangle(corner, u, v, panels=8, order=16)
    m = np.cross(u, v) / np.linalg.norm(np.cross(u, v))
    for xi, ni in zip(x, n):
        d = nodes - xi
        r = np.linalg.norm(d, axis=1)
        brute = np.sum(w * (d @ ni) * np.abs(d @ m) / r ** 4)
        got = polygon_irradiance(xi[None], ni[None], np.stack([corner, corner + u, corner + u + v, corner + v]))[0]
        assert got == pytest.approx(brute, rel=1e-7), (got, brute)


def test_polygon_formula_refuses_a_polygon_below_the_horizon():
    quad = np.array([[-1, -1, 1], [1, -1, 1], [1, 1, -1], [-1, 1, -1]], float)
    with pytest.raises(ClosedFormError, match="horizon"):
        polygon_irradiance(np.zeros((1, 3)), np.array([[0, 0, 1.0]]), quad)


def test_points_in_the_lights_plane_or_behind_it_get_no_light():
    corner, u, v, down = (0, 0, 1.0), (1.0, 0, 0), (0, 1.0, 0), (0, 0, -1.0)
    x = np.array([[0.5, 0.5, 1.0], [0.5, 0.5, 1.5], [2.0, 0.5, 1.0]])
    assert np.all(rectangle_irradiance(x, np.tile([0, 0, -1.0], (3, 1)), corner, u, v, down) == 0)


# ----------------------------------------------------------------------------- multi-bounce


def test_spherical_cavity_direct_and_every_bounce_match_the_closed_form():
    cavity = SphericalCavity()
    tri, geometry = cavity.triangles(), cavity.geometry()
    rng = np.random.default_rng(7)
    points, normals = cavity.wall_samples(1000, rng)
    est = estimate_radiance(geometry, points, normals, Material(albedo=cavity.albedo), samples=512, rng=rng)
    direct, indirect = cavity.direct(points, normals), cavity.indirect(tri)
    lit = direct[:, 0] > 0
    for c in range(3):
        bias, sigma = relative_bias(est.direct[lit, c], est.direct_stderr[lit, c], direct[lit, c])
        assert abs(bias) <= 0.003 + 3 * sigma and sigma < 0.001, f"channel {c}: direct {bias:+.3%} +- {sigma:.3%}"
        bias, sigma = relative_bias(est.indirect[:, c], est.indirect_stderr[:, c], np.full(len(points), indirect[c]))
        assert abs(bias) <= 0.005 + 3 * sigma and sigma < 0.002, f"channel {c}: indirect {bias:+.3%} +- {sigma:.3%}"
        # uniform at every point, not only on average: bounce directions drawn by the cosine
        spread = noise_corrected_rms(est.indirect[:, c], est.indirect_stderr[:, c], np.full(len(points), indirect[c]))
        assert spread < 0.01, f"channel {c}: indirect varies by {spread:.2%} over the cavity"


def test_one_bounce_off_a_plate_matches_the_quadrature():
    plate = LitPlate()
    points = np.array([[0.0, 0.0, 0.5], [0.3, -0.2, 0.4], [-0.2, 0.1, 0.8], [0.1, 0.2, 0.3]])
    normals = np.array([[0, 0, -1.0], [0.1, 0.1, -1.0], [-0.2, 0.0, -1.0], [0.0, 0.15, -1.0]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    E = plate.one_bounce(points, normals)
    assert np.allclose(E, plate.one_bounce(points, normals, panels=12, order=24), rtol=1e-6), "quadrature converged"
    rho_point = 0.8
    est = estimate_radiance(plate.geometry(), points, normals, Material(albedo=(rho_point,) * 3), samples=40000,
                            rng=np.random.default_rng(3))
    expected = rho_point / np.pi * E
    assert np.all(est.direct == 0), "the points face away from the light"
    z = (est.indirect[:, 1] - expected) / est.indirect_stderr[:, 1]
    rel = est.indirect[:, 1] / expected - 1
    assert np.all(np.abs(z) < 4) and np.all(np.abs(rel) < 0.005 + 4 * est.indirect_stderr[:, 1] / expected), \
        f"one bounce: relative {rel}, z {z}"


def test_translucent_plate_transmits_the_light_by_its_transmittance():
    slab = LitPlate(albedo=(0.5, 0.4, 0.3), transmission=(0.3, 0.2, 0.1), light_side=0.6, light_height=1.0,
                    light_radiance=10.0)
    points = np.c_[np.random.default_rng(0).uniform(-0.9, 0.9, (200, 2)), np.zeros(200)]
    up = np.tile([0.0, 0.0, 1.0], (200, 1))
    for normals, facing in ((up, True), (-up, False)):
        est = estimate_radiance(slab.geometry(), points, normals, slab.material(), samples=256,
                                rng=np.random.default_rng(1))
        assert np.all(est.indirect == 0), "a lone plane sees nothing but the light"
        expected = slab.direct(points, facing_light=facing)
        for c in range(3):
            bias, sigma = relative_bias(est.direct[:, c], est.direct_stderr[:, c], expected[:, c])
            assert abs(bias) <= 0.003 + 3 * sigma, f"channel {c}, facing the light {facing}: {bias:+.3%} +- {sigma:.3%}"


def test_emissive_sphere_lights_points_as_its_polyhedron_does():
    sphere = EmissiveSphere()
    rng = np.random.default_rng(5)
    points, normals = sphere.viewers(60, rng)
    rho = 0.7
    est = estimate_radiance(sphere.geometry(), points, normals, Material(albedo=(rho,) * 3), samples=2048, rng=rng)
    expected = rho / np.pi * sphere.irradiance(points, normals)
    for c in range(3):
        bias, sigma = relative_bias(est.indirect[:, c], est.indirect_stderr[:, c], expected[:, c])
        assert abs(bias) <= 0.005 + 3 * sigma, f"channel {c}: {bias:+.3%} +- {sigma:.3%}"


# ----------------------------------------------------------------------------- the empty box


def test_every_wall_vertex_of_the_empty_box_gets_the_lights_direct_light():
    scene = build_scene(SceneSettings(), (0, 0, 0), (1, 1, 1))
    walls = wall_points(scene, 8)
    est = estimate_radiance(scene_geometry(scene, None, None), walls.points, walls.normals, walls.material(),
                            samples=2048, rng=np.random.default_rng(11))
    light = scene.light
    E = light.radiance[1] * rectangle_irradiance(walls.vertices, walls.normals, light.corner, light.u, light.v,
                                                 light.normal)
    expected = walls.albedo[:, 1] / np.pi * E
    got, sigma = est.direct[:, 1], est.direct_stderr[:, 1]
    lit = expected > 1e-3 * expected.max()
    z = (got[lit] - expected[lit]) / sigma[lit]
    assert np.abs(z).max() < 5, f"a wall vertex is {np.abs(z).max():.1f} standard errors off its direct light"
    assert np.all(got[~lit] <= 2e-3 * expected.max()), "a vertex the light cannot see is lit"
    s = np.linspace(0, 1, 9)
    on_edge = np.tile(np.add.outer(np.isin(s, (0, 1)), np.isin(s, (0, 1))).ravel(), 5)
    for name, group in (("edge and corner", lit & on_edge), ("inner", lit & ~on_edge)):
        bias, err = relative_bias(got[group], sigma[group], expected[group])
        assert abs(bias) <= 0.01 + 3 * err, f"{name} vertices: direct light {bias:+.2%} +- {err:.2%}"


def test_ceiling_leaves_the_lights_hole_open():
    scene = build_scene(SceneSettings(), (0, 0, 0), (2, 1, 1.5))
    geometry = scene_geometry(scene, None, None)
    t = geometry.triangles[geometry.material == geometry.materials.index("ceiling")].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum()
    ceiling = scene.wall("ceiling")
    expected = np.linalg.norm(np.cross(ceiling.u, ceiling.v)) - scene.light.area
    assert area == pytest.approx(expected, rel=1e-6), "the ceiling's triangles overlap or leave gaps"


def test_empty_box_indirect_light_matches_radiosity():
    """A coarse radiosity solution (10 patches per wall) against the tracer on every wall, every
    channel (the red and green walls' bleed included): the discretisation leaves ~0.5 %; a ceiling
    that covered the light was 3-4 % bright. Measured: within 0.5 % +- 0.5 % but the right wall's
    +1.0 to +1.6 % (its 3 sigma 1.5-1.8 %)."""
    scene = build_scene(SceneSettings(light_size=0.2), (0, 0, 0), (1, 1, 1))
    walls = wall_points(scene, 4)
    s = np.linspace(0, 1, 5)
    inner = np.tile(np.outer((s > 0) & (s < 1), (s > 0) & (s < 1)).ravel(), 5)
    keep = inner & ~on_light(scene, walls.points)
    solution = solve_box(scene, patches=10)
    _, indirect = solution.radiance(walls.points[keep], walls.wall[keep])
    material = walls.material()
    est = estimate_radiance(scene_geometry(scene, None, None), walls.points[keep], walls.normals[keep],
                            type(material)(material.albedo[keep], material.transmission, material.Le),
                            samples=8192, rng=np.random.default_rng(2))
    wall = walls.wall[keep]
    assert sorted(set(wall)) == list(range(5)), "every wall should be compared"
    for k, name in enumerate(walls.names):
        for c, channel in enumerate("RGB"):
            on = wall == k
            bias, sigma = relative_bias(est.indirect[on, c], est.indirect_stderr[on, c], indirect[on, c])
            assert abs(bias) <= 0.005 + 3 * sigma, f"{name} {channel}: indirect light {bias:+.2%} +- {sigma:.2%} of radiosity"


def test_radiosity_refuses_patches_that_cut_the_light():
    with pytest.raises(RadiosityError, match="light"):
        solve_box(build_scene(SceneSettings(), (0, 0, 0), (1, 1, 1)), patches=10)
