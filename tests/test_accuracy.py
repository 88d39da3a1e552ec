"""The error measure, the references and the viewer-side shading (worker.ruler.accuracy, worker.ruler.shade)."""
from __future__ import annotations

import numpy as np
import pytest

from illumgrid.worker.ruler.accuracy import (AccuracyError, Reference, ambient_occlusion, fit_scale, headlight,
                             luminance, reference_level_set, sample_vertices, shading_error,
                             vertex_areas)
from illumgrid.worker.bake import BakeSettings, write_bake
from illumgrid.worker.driver import bake
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.levelset import extract_level_set
from illumgrid.worker.ruler.shade import ShadeError, shade_level_set
from illumgrid.worker.volume import Volume


def ball(n=20, radius=0.3):
    """f = 1 - r / radius over [-0.5, 0.5]^3 (world units): the unit-radius-0.3 ball is f > 0."""
    x = (np.arange(n) - (n - 1) / 2) / (n - 1)
    z, y, xx = np.meshgrid(x, x, x, indexing="ij")
    r = np.sqrt(xx * xx + y * y + z * z)
    h = 1.0 / (n - 1)
    return Volume((1 - r / radius).astype(np.float32), (h, h, h), (-0.5, -0.5, -0.5))


def fake_reference(Y, stderr, weight=None):
    m = len(Y)
    rgb = np.repeat(np.asarray(Y, np.float64)[:, None], 3, axis=1)
    se = np.repeat(np.asarray(stderr, np.float64)[:, None], 3, axis=1)
    return Reference(isovalue=0.0, vertex_index=np.arange(m),
                     weight=np.ones(m) if weight is None else np.asarray(weight, np.float64),
                     points=np.zeros((m, 3)), normals=np.zeros((m, 3)), radiance=rgb.astype(np.float32),
                     direct=rgb.astype(np.float32), stderr=se.astype(np.float32), samples=1)


def test_luminance_of_white_is_one_and_weights_are_rec709():
    assert luminance(np.ones(3)) == pytest.approx(1.0)
    assert luminance([0.0, 1.0, 0.0]) == pytest.approx(0.7152)


def test_vertex_areas_sum_to_the_mesh_area_a_third_per_face():
    v = np.array([[0, 0, 0], [2, 0, 0], [2, 3, 0], [0, 3, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    a = vertex_areas(v, f)
    assert a.sum() == pytest.approx(6.0)
    assert a == pytest.approx([2.0, 1.0, 2.0, 1.0])  # vertices 0 and 2 touch both faces


def test_error_is_relative_rms_and_bias_of_a_scaled_shading():
    rng = np.random.default_rng(0)
    ref = fake_reference(rng.uniform(0.5, 1.5, 400), np.zeros(400))
    e = shading_error(1.1 * ref.radiance, ref)
    assert e.rms == pytest.approx(0.1, rel=1e-4), f"10 % too bright should err 10 %, got {e.rms}"
    assert e.bias == pytest.approx(0.1, rel=1e-3)
    assert all(c == pytest.approx(0.1, rel=1e-4) for c in e.rms_rgb)
    assert 0 < e.p95 <= e.max


def test_reference_noise_is_subtracted_from_the_error():
    rng = np.random.default_rng(1)
    truth = rng.uniform(0.5, 1.5, 20000)
    sigma = 0.05 * truth
    ref = fake_reference(truth + rng.normal(0, 1, truth.size) * sigma, sigma)
    exact = np.repeat(truth[:, None], 3, axis=1)
    raw = np.sqrt(np.mean((truth - luminance(ref.radiance)) ** 2) / np.mean(luminance(ref.radiance) ** 2))
    e = shading_error(exact, ref)
    assert raw > 0.04, "the test's reference should be noisy"
    assert e.rms < 0.01, f"an exact shading should err ~0 once the reference's noise is removed, got {e.rms}"


def test_error_refuses_mismatched_rows():
    ref = fake_reference(np.ones(4), np.zeros(4))
    with pytest.raises(AccuracyError):
        shading_error(np.ones((5, 3)), ref)


def test_area_weighted_draw_estimates_the_area_weighted_mean():
    rng = np.random.default_rng(2)
    areas = rng.uniform(0.0, 1.0, 5000) ** 4
    values = rng.uniform(0, 1, 5000)
    idx, w = sample_vertices(areas, 20000, rng)
    assert np.sum(w) == 20000
    truth = np.sum(areas * values) / areas.sum()
    assert np.sum(w * values[idx]) / np.sum(w) == pytest.approx(truth, abs=0.01)


def test_fit_scale_recovers_a_known_factor():
    ref = fake_reference(np.linspace(1, 2, 50), np.zeros(50))
    assert fit_scale([luminance(ref.radiance) / 3.0], [ref]) == pytest.approx(3.0)


def test_headlight_is_albedo_over_pi_times_the_cosine_either_side():
    n = np.array([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0]])
    L = headlight(n, [0, 0, -2.0], (0.5, 0.5, 0.5))
    assert L[:, 0] == pytest.approx([0.5 / np.pi, 0.5 / np.pi, 0.0])


def test_convex_ball_is_unoccluded_and_a_cavity_is_closed():
    ls = extract_level_set(ball(), 0.0)
    idx = np.arange(0, len(ls.vertices), 7)
    open_ = ambient_occlusion(ls, idx, 32, np.random.default_rng(0))
    assert open_.min() > 0.95, "rays leaving a convex ball outward should escape"
    # seen from inside (normals flipped) the sphere closes every ray
    inside = type(ls)(ls.isovalue, ls.vertices, ls.faces, -ls.normals, ls.grad_mag)
    assert ambient_occlusion(inside, idx, 32, np.random.default_rng(0)).max() < 0.05


def small_bake(volume, folder, *, samples=16, wall_samples=8, wall_resolution=2, levels=5):
    """Bake the ball on a 12-point grid with `levels` uniform isovalues in [-0.2, 0.6]; the plan
    and the grid file as read back."""
    settings = BakeSettings.model_validate({
        "grid": {"resolution": 12}, "transport": {"samples": samples}, "wall_samples": wall_samples,
        "wall_resolution": wall_resolution, "wall_smoothing": 1.0,  # one cell of these coarse walls
        "isovalues": {"method": "uniform", "count": levels, "range": (-0.2, 0.6)}})
    plan, assembled = bake(volume, settings, processes=1)
    write_bake(folder / "grid.exr", volume, plan, assembled)
    return plan, read_grid(folder / "grid.exr")


@pytest.fixture(scope="module")
def ball_bake(tmp_path_factory):
    volume = ball(20)
    return (volume, *small_bake(volume, tmp_path_factory.mktemp("bake")))


def test_reference_reaches_its_stderr_target_and_is_read_back_from_cache(ball_bake, tmp_path):
    volume, plan, _ = ball_bake
    kw = dict(points=64, target_stderr=0.02, pilot_samples=32, max_samples=4096, cache_dir=tmp_path)
    ref = reference_level_set(volume, plan.scene, 0.1, **kw)
    assert ref.relative_stderr <= 0.02 * 1.15, f"stderr {ref.relative_stderr} above the 2 % target"
    again = reference_level_set(volume, plan.scene, 0.1, **kw)
    assert np.array_equal(again.radiance, ref.radiance) and again.samples == ref.samples
    other = reference_level_set(volume, plan.scene, 0.2, **kw)
    assert len(list(tmp_path.rglob("*.npz"))) == 2, "each isovalue gets its own cache file"
    assert not np.array_equal(other.points[:5], ref.points[:5])


def test_hybrid_direct_light_matches_lamberts_formula_on_a_plane(tmp_path):
    """The hybrid mode's direct light on a flat level set under the light (nothing between them)
    against the closed form ``albedo/pi * Le * E/L`` of the light's rectangle."""
    from illumgrid.worker.ruler.closed_forms import rectangle_irradiance
    n = 17
    z = np.linspace(0.0, 1.0, n)[:, None, None] * np.ones((n, n, n))
    volume = Volume((1.0 - z).astype(np.float32), (1 / (n - 1),) * 3, (0.0, 0.0, 0.0))  # f > c below z = 1 - c
    settings = BakeSettings.model_validate({"grid": {"resolution": 8}, "transport": {"samples": 4},
                                            "wall_samples": 4, "wall_resolution": 2,
                                            "isovalues": {"method": "uniform", "count": 2, "range": (0.2, 0.8)}})
    plan, assembled = bake(volume, settings, processes=1)
    write_bake(tmp_path / "grid.exr", volume, plan, assembled)
    s = shade_level_set(read_grid(tmp_path / "grid.exr"), volume, 0.5, "hybrid", direct_samples=1024,
                        rng=np.random.default_rng(3))
    assert np.allclose(s.normals, [0, 0, 1], atol=1e-3), "the plane's normals face the light"
    light = plan.scene.light
    E = rectangle_irradiance(s.vertices, s.normals, light.corner, light.u, light.v, light.normal)
    expected = np.asarray(plan.scene.object.albedo)[1] / np.pi * light.radiance[1] * E
    got, se = s.radiance_direct[:, 1].astype(np.float64), s.radiance_stderr[:, 1].astype(np.float64)
    bias = got.mean() / expected.mean() - 1
    sigma = np.sqrt(np.sum(se ** 2)) / len(got) / expected.mean()
    rms = np.sqrt(max(np.mean((got - expected) ** 2 - se ** 2), 0) / np.mean(expected ** 2))
    assert abs(bias) < 0.005 + 3 * sigma, f"direct light {bias:+.2%} +- {sigma:.2%} off Lambert's formula"
    assert rms < 0.01, f"direct light per vertex {rms:.2%} off Lambert's formula (noise removed)"
    assert np.allclose(s.radiance, s.radiance_direct + s.radiance_indirect, atol=1e-6)


def test_grid_mode_returns_the_grid_lookup_and_shading_errs_little_on_a_ball(ball_bake):
    volume, plan, gf = ball_bake
    c = float(np.mean(plan.isovalues[1:3]))  # between two baked isovalues
    ref = reference_level_set(volume, plan.scene, c, points=128, target_stderr=0.02, pilot_samples=32,
                              max_samples=4096)
    errors = {}
    for mode, bound in (("grid", 0.2), ("hybrid", 0.07)):  # measured: 13 % and 3 %
        s = shade_level_set(gf, volume, c, mode, direct_samples=256, rng=np.random.default_rng(4),
                            vertex_index=ref.vertex_index)
        errors[mode] = e = shading_error(s.radiance, ref, s.radiance_stderr).rms
        assert e < bound, f"{mode} errs {e:.1%} on a lone ball (bound {bound:.0%})"
    assert errors["hybrid"] < errors["grid"], f"exact direct light should help: {errors}"


def test_shade_rejects_unknown_mode_and_a_foreign_volume(ball_bake):
    volume, _, gf = ball_bake
    with pytest.raises(ShadeError):
        shade_level_set(gf, volume, 0.1, "bogus", rng=np.random.default_rng(0))
    with pytest.raises(ShadeError):
        shade_level_set(gf, ball(16), 0.1, "grid", rng=np.random.default_rng(0))


def test_hybrid_indirect_comes_from_the_level_cubes_when_the_file_has_them(ball_bake):
    import dataclasses

    from illumgrid.worker.levelcubes import sample_level_cubes

    volume, plan, gf = ball_bake
    c = float(np.mean(plan.isovalues[1:3]))
    shade = lambda g, source: shade_level_set(g, volume, c, "hybrid", direct_samples=4,
                                              rng=np.random.default_rng(5), indirect=source)
    auto, levels, grid = shade(gf, "auto"), shade(gf, "levels"), shade(gf, "grid")
    assert np.array_equal(auto.radiance_indirect, levels.radiance_indirect)
    expected = sample_level_cubes(gf.levels, c, levels.vertices, levels.normals)
    np.testing.assert_allclose(levels.radiance_indirect, expected, rtol=1e-6)
    assert not np.allclose(grid.radiance_indirect, levels.radiance_indirect, rtol=1e-3), \
        "the two sources of indirect light should differ"
    plain = dataclasses.replace(gf, levels=None)  # a file baked with level_resolution 0
    np.testing.assert_array_equal(shade(plain, "auto").radiance_indirect, grid.radiance_indirect)
    with pytest.raises(ShadeError, match="no per-level cubes"):
        shade(plain, "levels")
    with pytest.raises(ShadeError, match="unknown indirect source"):
        shade(gf, "bogus")


# ----------------------------------------------------------------------------- the walls


def test_wall_interpolation_is_the_rasterisers_barycentric_mix():
    from illumgrid.worker.scene import SceneSettings, build_scene, wall_points
    from illumgrid.worker.ruler.shade import interpolate_walls, wall_colours_at
    scene = build_scene(SceneSettings(), (0, 0, 0), (1, 1, 1))
    mesh = wall_points(scene, 4)
    linear = np.c_[mesh.vertices @ [1.0, 2.0, -0.5], mesh.vertices @ [0.3, 0.0, 1.0], np.ones(len(mesh.vertices))]
    rng = np.random.default_rng(0)
    wall, st = rng.integers(0, 5, 300), rng.random((300, 2))
    x = np.array([np.add(np.add(scene.walls[k].corner, s * np.asarray(scene.walls[k].u)), t * np.asarray(scene.walls[k].v))
                  for k, (s, t) in zip(wall, st)])
    got = interpolate_walls(linear, wall, st)
    assert np.allclose(got[:, 0], x @ [1.0, 2.0, -0.5], atol=1e-5), "a linear colour must be read back exactly"
    assert np.allclose(got[:, 2], 1.0)
    levels = np.stack([linear, 3 * linear])
    assert np.allclose(wall_colours_at(levels, np.array([0.0, 1.0]), 0.25), 1.5 * linear)
    assert np.allclose(wall_colours_at(levels, np.array([0.0, 1.0]), 7.0), 3 * linear), "clamped past the last level"


def test_wall_error_is_small_for_the_bake_and_sees_walls_that_are_off(tmp_path):
    import dataclasses
    from illumgrid.worker.ruler.accuracy import reference_walls
    from illumgrid.worker.ruler.shade import shade_walls
    volume = ball(20)
    plan, gf = small_bake(volume, tmp_path, samples=8, wall_samples=1024, wall_resolution=6, levels=3)
    c = float(plan.isovalues[1])
    ref = reference_walls(volume, plan.scene, c, points=200, target_stderr=0.02, pilot_samples=256,
                          max_samples=4096, cache_dir=tmp_path)
    assert len(ref.points) >= 150 and np.all(np.isin(ref.meta["wall"], range(5)))
    again = reference_walls(volume, plan.scene, c, points=200, target_stderr=0.02, pilot_samples=256,
                            max_samples=4096, cache_dir=tmp_path)
    assert np.array_equal(again.radiance, ref.radiance), "read back from the cache"
    errors = {}
    for mode in ("grid", "hybrid"):
        L, se = shade_walls(gf, volume, c, ref, mode, direct_samples=256, rng=np.random.default_rng(1))
        errors[mode] = shading_error(L, ref, se).rms
        # grid mode also interpolates the direct light's falloff over 6 cells a wall
        assert errors[mode] < {"grid": 0.1, "hybrid": 0.07}[mode], f"{mode}: walls err {errors[mode]:.1%} at a baked isovalue"
    brighter = dataclasses.replace(gf.walls, indirect=1.5 * gf.walls.indirect)
    L, se = shade_walls(dataclasses.replace(gf, walls=brighter), volume, c, ref, "hybrid", direct_samples=256,
                        rng=np.random.default_rng(1))
    off = shading_error(L, ref, se)
    assert off.rms > errors["hybrid"] + 0.05 and off.bias > 0.05, f"walls 50 % too bright indirectly err only {off.rms:.1%}"


def test_the_bootstrap_interval_of_the_error_covers_the_true_error():
    """Vertices with relative errors drawn N(0, 0.05): the 5-95 % interval of the resampled measure
    holds the population's 0.05 in about 90 % of draws, and narrows as 1 / sqrt(vertices)."""
    from illumgrid.worker.ruler.accuracy import relative_rms_draws

    rng = np.random.default_rng(7)
    covered, widths = 0, {}
    for n in (100, 400):
        ref, w, noise2 = np.ones(n), np.ones(n), np.zeros(n)
        trials = 200 if n == 400 else 40
        for trial in range(trials):
            x = ref + rng.normal(0.0, 0.05, n)
            lo, hi = np.percentile(relative_rms_draws(x, ref, noise2, w, seed=trial), [5, 95])
            widths.setdefault(n, []).append(hi - lo)
            covered += n == 400 and lo <= 0.05 <= hi
    assert 0.8 <= covered / 200 <= 0.97, f"coverage {covered / 200:.2f}"
    ratio = np.mean(widths[100]) / np.mean(widths[400])
    assert 1.6 < ratio < 2.5, f"interval width ratio {ratio:.2f} for 4x the vertices (expected 2)"
