"""The estimator against closed forms: furnace, point-to-rectangle form factor, translucency."""
import numpy as np
import pytest

from illumgrid.worker.scene import (AreaLight, Material, SceneGeometry, SceneSettings, build_scene,
                          closed_box_triangles, icosphere, quad_triangles, scene_geometry)
from illumgrid.worker.transport import TransportError, TransportSettings, estimate_radiance


def furnace(rho: float, Le: float) -> SceneGeometry:
    grey = Material(albedo=(rho,) * 3, Le=(Le,) * 3)
    return SceneGeometry.from_parts({"walls": (closed_box_triangles([0, 0, 0], [1, 2, 1]), grey)})


def random_points_in_box(rng, n):
    return rng.random((n, 3)) * [1, 2, 1], rng.normal(size=(n, 3))


def corner_form_factor(a, b, c):
    """Form factor from a differential area to a parallel a x b rectangle whose corner lies
    straight above it at height c (Howell's catalogue, B-3)."""
    A, B = a / c, b / c
    sa, sb = np.sqrt(1 + A * A), np.sqrt(1 + B * B)
    return (A / sa * np.arctan(B / sa) + B / sb * np.arctan(A / sb)) / (2 * np.pi)


def rectangle_form_factor(x, y, x0, x1, y0, y1, h):
    """Form factor from points (x, y) of a plane to the rectangle [x0,x1] x [y0,y1] at height h
    above it, facing it: the signed sum of the four corner rectangles."""
    def signed(dx, dy):
        return np.sign(dx) * np.sign(dy) * corner_form_factor(np.abs(dx), np.abs(dy), h)
    return (signed(x1 - x, y1 - y) - signed(x0 - x, y1 - y)
            - signed(x1 - x, y0 - y) + signed(x0 - x, y0 - y))


LIGHT = AreaLight.rect([-0.5, -0.25, 1.0], [0, 0.5, 0], [1.0, 0, 0], (10.0, 5.0, 2.0))


def test_light_helper_points_down():
    assert np.allclose(LIGHT.normal, [0, 0, -1]) and LIGHT.area == pytest.approx(0.5)


@pytest.mark.parametrize("rho", [0.5, 0.8])
def test_furnace_radiance_matches_closed_form(rho):
    Le = 1.0
    rng = np.random.default_rng(7)
    points, normals = random_points_in_box(rng, 2000)
    est = estimate_radiance(furnace(rho, Le), points, normals, Material(albedo=(rho,) * 3, Le=(Le,) * 3),
                            samples=128, rng=rng)
    expected = Le / (1 - rho)
    pooled = est.total.mean()
    pooled_se = np.sqrt((est.indirect_stderr ** 2).mean() / est.indirect.size)
    assert abs(pooled / expected - 1) < 0.01, f"furnace mean {pooled}, expected {expected}"
    assert abs(pooled - expected) < 4 * pooled_se * np.sqrt(3), (pooled, expected, pooled_se)
    z = (est.total - expected) / est.indirect_stderr
    # path sums are skewed (Russian roulette makes path lengths geometric): a point whose few
    # long paths all died has a low mean *and* a low error, so the low tail is longer than Gaussian
    assert np.mean(np.abs(z) > 4) < 0.02, f"{np.mean(np.abs(z) > 4):.1%} of points lie > 4 standard errors off"
    assert np.all(est.direct == 0), "there is no area light, so no direct light"
    assert np.allclose(est.emitted, Le)


def test_furnace_without_roulette_is_exact_at_every_point():
    rho, Le = 0.5, 2.0
    rng = np.random.default_rng(3)
    points, normals = random_points_in_box(rng, 200)
    settings = TransportSettings(rr_start=1000, max_bounces=40)
    est = estimate_radiance(furnace(rho, Le), points, normals, Material(albedo=(rho,) * 3, Le=(Le,) * 3),
                            samples=4, rng=rng, settings=settings)
    expected = Le / (1 - rho)
    assert np.allclose(est.total, expected, rtol=0.01), f"expected {expected}, got {est.total.min()}..{est.total.max()}"


def test_direct_light_matches_rectangle_form_factor():
    rng = np.random.default_rng(11)
    geometry = SceneGeometry.from_parts({}, light=LIGHT)
    xy = np.stack(np.meshgrid(np.linspace(-0.9, 0.9, 4), np.linspace(-0.6, 0.6, 3)), -1).reshape(-1, 2)
    points = np.column_stack([xy, np.zeros(len(xy))])
    normals = np.tile([0.0, 0.0, 1.0], (len(xy), 1))
    albedo = np.array([0.7, 0.5, 0.3])
    est = estimate_radiance(geometry, points, normals, Material(albedo=tuple(albedo)), samples=1 << 15, rng=rng)
    F = rectangle_form_factor(xy[:, 0], xy[:, 1], -0.5, 0.5, -0.25, 0.25, 1.0)
    expected = albedo * np.asarray(LIGHT.radiance) * F[:, None]  # albedo/pi * Le * (pi F)
    rel = np.abs(est.direct / expected - 1)
    assert rel.max() < 0.01, f"direct radiance off the form factor by {rel.max():.3%}"
    assert np.all(np.abs(est.direct - expected) < 4 * est.direct_stderr + 1e-7)
    assert np.all(est.indirect == 0), "nothing but the black light to bounce off"


def test_reported_standard_error_matches_spread_over_independent_runs():
    scene = build_scene(SceneSettings(), [0, 0, 0], [1, 1, 1])
    sphere = icosphere([0.5, 0.5, 0.5], 0.3, 2)
    vertices, faces = sphere.reshape(-1, 3), np.arange(len(sphere) * 3).reshape(-1, 3)
    geometry = scene_geometry(scene, vertices, faces)
    rng = np.random.default_rng(5)
    base = rng.normal(size=(30, 3)) + [0, 0, 1.5]  # upper half: every point sees the light
    base /= np.linalg.norm(base, axis=1, keepdims=True)
    points, normals = 0.5 + 0.3 * base, base
    copies = 40
    est = estimate_radiance(geometry, np.repeat(points, copies, 0), np.repeat(normals, copies, 0),
                            scene.object_material(), samples=32, rng=rng)
    for name in ("direct", "indirect"):
        L = getattr(est, name).reshape(30, copies, 3)
        se = getattr(est, f"{name}_stderr").reshape(30, copies, 3)
        # the spread of independent estimates against the errors they report, pooled over points
        ratio = np.sqrt(L.var(axis=1, ddof=1).mean() / (se ** 2).mean())
        assert abs(ratio - 1) < 0.2, f"{name}: spread / reported error = {ratio:.2f}, expected ~1"
    # direct light is light-tailed, so its z-scores are near-Gaussian too
    L, se = est.direct.reshape(30, copies, 3), est.direct_stderr.reshape(30, copies, 3)
    # ... where the light is well in view (grazing points collect a few tiny samples: heavy tails)
    seen = (se > 0).all(axis=1) & (L.mean(axis=1) > 0.1 * L.mean(axis=1).max())
    z = ((L - L.mean(1, keepdims=True)) / np.where(se > 0, se, 1)).transpose(0, 2, 1)[seen]
    z = z * np.sqrt(copies / (copies - 1))
    assert abs(z.std() - 1) < 0.2, f"direct: z-scores have std {z.std():.2f}, expected ~1"


def slab_scene(transmission: float) -> SceneGeometry:
    slab = quad_triangles(np.array([[-3, -3, 0.5], [3, -3, 0.5], [3, 3, 0.5], [-3, 3, 0.5]]))
    material = Material(albedo=(0.2,) * 3, transmission=(transmission,) * 3)
    return SceneGeometry.from_parts({"slab": (slab, material)}, light=LIGHT), material


@pytest.mark.parametrize("transmission", [0.0, 0.6])
def test_slab_transmits_light_to_its_back_side(transmission):
    geometry, material = slab_scene(transmission)
    rng = np.random.default_rng(2)
    under = np.array([[0.0, 0.0, 0.5], [0.4, 0.1, 0.5]])
    down = np.tile([0.0, 0.0, -1.0], (2, 1))
    est = estimate_radiance(geometry, under, down, material, samples=1 << 16, rng=rng)
    F = rectangle_form_factor(under[:, 0], under[:, 1], -0.5, 0.5, -0.25, 0.25, 0.5)
    expected = transmission * np.asarray(LIGHT.radiance) * F[:, None]  # transmission/pi * E
    if transmission == 0:
        assert np.all(est.direct == 0) and np.all(est.indirect == 0)
    else:
        assert np.allclose(est.direct, expected, rtol=0.01), (est.direct, expected)


@pytest.mark.parametrize("transmission", [0.0, 0.6])
def test_point_below_slab_is_lit_only_through_translucency(transmission):
    geometry, _ = slab_scene(transmission)
    rng = np.random.default_rng(4)
    floor = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.0]])
    up = np.tile([0.0, 0.0, 1.0], (2, 1))
    est = estimate_radiance(geometry, floor, up, Material(albedo=(0.5,) * 3), samples=512, rng=rng)
    assert np.all(est.direct == 0), "the slab shadows the light"
    if transmission == 0:
        assert np.all(est.indirect == 0), "an opaque slab lets nothing through"
    else:
        assert np.all(est.indirect > 5 * est.indirect_stderr), est.indirect


def test_mismatched_points_and_normals_raise():
    with pytest.raises(TransportError):
        estimate_radiance(furnace(0.5, 1.0), np.zeros((3, 3)), np.ones((2, 3)), Material(),
                          rng=np.random.default_rng(0))


def test_same_seed_gives_same_estimate():
    rng = np.random.default_rng(0)
    points, normals = random_points_in_box(rng, 50)
    run = lambda: estimate_radiance(furnace(0.5, 1.0), points, normals, Material(albedo=(0.5,) * 3),
                                    samples=8, rng=np.random.default_rng(9)).total
    assert np.array_equal(run(), run())
