"""Where the grid's methods fail, each measured against a traced reference and bounded.

Figures measured when these bounds were set are in the comments and in docs/accuracy.md.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from illumgrid.worker.accuracy import luminance, reference_level_set, shading_error
from illumgrid.worker.bake import BakeSettings, bake, write_bake
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.sampling import IsovalueSettings, choose_isovalues
from illumgrid.worker.scene import Material, SceneSettings, build_scene, scene_geometry
from illumgrid.worker.shade import shade_level_set
from illumgrid.worker.transport import estimate_radiance
from illumgrid.worker.volume import Volume


def unit_box_volume(f: np.ndarray) -> Volume:
    n = f.shape[0]
    h = 1.0 / (n - 1)
    return Volume(f.astype(np.float32), (h, h, h), (-0.5, -0.5, -0.5))


def coords(n: int):
    x = (np.arange(n) - (n - 1) / 2) / (n - 1)
    return np.meshgrid(x, x, x, indexing="ij")  # z, y, x in world units


def sheet_and_roof(n: int = 32) -> Volume:
    """A floor sheet (f from 1 below to 0 above z = -0.2, its level sets 0.02 apart per 0.4 of
    value) under a square roof of value 0.5: level sets below 0.5 have the roof and its shadow."""
    z, y, x = coords(n)
    sheet = np.clip((-0.2 - z) / 0.05, 0, 1)
    roof = np.where((np.abs(x) < 0.3) & (np.abs(y) < 0.3) & (z > 0.05) & (z < 0.15), 0.5, 0.0)
    return unit_box_volume(ndimage.gaussian_filter(np.maximum(sheet, roof), 0.6))


def baked(volume: Volume, isovalues, resolution: int, method: str = "bracket", samples: int = 16, tmp=None):
    settings = BakeSettings.model_validate({
        "grid": {"resolution": resolution, "method": method}, "transport": {"samples": samples},
        "wall_samples": 4, "wall_resolution": 2,
        "isovalues": {"method": "explicit", "values": [float(c) for c in isovalues]}})
    plan, assembled = bake(volume, settings, processes=1)
    path = tmp / f"grid_{resolution}_{method}.exr"
    write_bake(path, volume, plan, assembled)
    return plan, read_grid(path)


def errors_at(volume, plan, gf, c, modes=("grid", "hybrid"), cache=None):
    ref = reference_level_set(volume, plan.scene, c, points=128, target_stderr=0.01, pilot_samples=64,
                              max_samples=8192, cache_dir=cache)
    out = {}
    for mode in modes:
        s = shade_level_set(gf, volume, c, mode, direct_samples=256, rng=np.random.default_rng(1),
                            vertex_index=ref.vertex_index)
        out[mode] = (shading_error(s.radiance, ref, s.radiance_stderr), s, ref)
    return out


@pytest.fixture(scope="module")
def roof_bakes(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("roof")
    volume = sheet_and_roof()
    bakes = {(res, m): baked(volume, [0.3, 0.7], res, m, tmp=tmp)
             for res in (8, 16) for m in ("bracket", "shepard")}
    return volume, bakes, tmp


def test_sharp_shadow_edge_grid_error_stays_high_hybrid_falls_with_resolution(roof_bakes):
    volume, bakes, tmp = roof_bakes
    e = {res: errors_at(volume, *bakes[(res, "bracket")], 0.3, cache=tmp) for res in (8, 16)}
    grid = {r: e[r]["grid"][0].rms for r in e}
    hybrid = {r: e[r]["hybrid"][0].rms for r in e}
    # measured: grid 53 % / 47 %, hybrid 7 % / 3.5 % at 8 / 16 grid points
    assert all(grid[r] > 0.3 for r in e), f"a roof's shadow is finer than the grid: grid errs {grid}"
    assert hybrid[16] < 0.06 and hybrid[16] < hybrid[8], f"exact direct light should bound it: {hybrid}"
    assert all(hybrid[r] < grid[r] / 4 for r in e), f"hybrid {hybrid} vs grid {grid}"


def test_nearly_touching_level_sets_leak_through_the_lookup_and_hybrid_bounds_it(roof_bakes):
    # Level sets 0.3 (shadowed under the roof) and 0.7 (no roof: lit) lie 0.02 apart, a fifth of
    # a 16-point grid cell: the trilinear lookup blends grid points on both sides of the sheet.
    volume, bakes, tmp = roof_bakes
    leak = {}
    for m in ("bracket", "shepard"):
        e = errors_at(volume, *bakes[(16, m)], 0.3, cache=tmp)
        err, s, ref = e["grid"]
        shade = (np.abs(ref.points[:, 0]) < 0.2) & (np.abs(ref.points[:, 1]) < 0.2) & (ref.points[:, 2] < 0)
        Y, Yref = luminance(s.radiance), luminance(ref.radiance)
        leak[m] = float(np.mean(Y[shade] - Yref[shade]) / np.mean(Yref))
        leak[m + " hybrid"] = float(np.mean(luminance(e["hybrid"][1].radiance)[shade] - Yref[shade])
                                    / np.mean(Yref))
    # measured: grid +~50 % of the mean radiance leaks under the roof with either splat; hybrid ~0
    assert leak["bracket"] > 0.2 and leak["shepard"] > 0.2, f"expected the grid to leak: {leak}"
    assert leak["bracket"] <= leak["shepard"] + 0.05, f"bracket should leak no more than shepard: {leak}"
    assert abs(leak["bracket hybrid"]) < 0.08, f"hybrid should bound the leak: {leak}"


def test_surface_between_baked_isovalues_has_no_holes_or_black_patches(roof_bakes):
    # The roof exists at 0.3 and at 0.45 but not at the baked 0.7.
    volume, bakes, tmp = roof_bakes
    e = errors_at(volume, *bakes[(16, "bracket")], 0.45, cache=tmp)
    for mode, (err, s, ref) in e.items():
        Y = luminance(s.radiance)
        roof = ref.points[:, 2] > 0
        assert roof.sum() > 5, "the roof should be part of level set 0.45"
        assert np.isfinite(Y).all() and Y[roof].min() > 0.1 * luminance(ref.radiance).mean(), \
            f"{mode}: black patch on the roof, min Y {Y[roof].min():.3g}"
    # measured: grid 54 %, hybrid 2.4 %
    assert e["hybrid"][0].rms < 0.06, f"hybrid errs {e['hybrid'][0].rms:.1%}"


def test_plateaus_and_noise_end_adaptive_sampling_with_a_bounded_count_and_error(tmp_path):
    n = 24
    z, y, x = coords(n)
    r = np.sqrt(x * x + y * y + z * z)
    f = np.clip(1 - r / 0.3, -1, 0.5)  # a flat plateau (zero gradient) over the ball's core
    f = f + np.random.default_rng(0).normal(0, 0.03, f.shape)  # and noise everywhere
    volume = unit_box_volume(f)
    settings = IsovalueSettings(method="adaptive", range=(-0.4, 0.45), max_count=24)
    choice = choose_isovalues(volume, settings, default_delta=1 / 11)
    assert settings.min_count <= len(choice.isovalues) <= 24, choice.report
    plan, gf = baked(volume, choice.isovalues, 12, tmp=tmp_path)
    c = float(np.median(choice.isovalues))
    c = c + 0.5 * np.min(np.abs(np.diff(choice.isovalues)))  # between baked values
    e = errors_at(volume, plan, gf, c, cache=tmp_path)
    # measured: 9 isovalues; grid 20 %, hybrid 2.5 % on this noisy surface
    assert e["hybrid"][0].rms < 0.06, f"noisy plateau: hybrid errs {e['hybrid'][0].rms:.1%}"


def test_level_set_touching_the_light_has_bounded_outliers(tmp_path):
    # A ball whose top nearly touches the ceiling light: 1/d^2 next-event estimates blow up there.
    n = 24
    z, y, x = coords(n)
    f = 1 - np.sqrt(x * x + y * y + (z - 0.1) ** 2) / 0.38
    volume = unit_box_volume(f)
    plan, gf = baked(volume, [-0.1, 0.0, 0.1], 12, samples=8, tmp=tmp_path)
    Le, albedo = max(plan.scene.light.radiance), max(plan.scene.object.albedo)
    # A Lambertian surface reflects at most albedo * Le (its whole hemisphere is the light).
    assert gf.grid.total[..., :3].max() <= albedo * Le, f"grid max {gf.grid.total.max()} > {albedo * Le}"
    e = errors_at(volume, plan, gf, 0.05, cache=tmp_path)
    # measured: grid max 6.4 (bound 12); errors grid 31 % (worst vertex 4.4x the mean), hybrid 2.4 %
    assert e["hybrid"][0].rms < 0.06, f"near the light hybrid errs {e['hybrid'][0].rms:.1%}"


def point_to_light_irradiance(scene, point, normal, n: int = 600) -> float:
    """Irradiance at `point` from the unoccluded rectangle light, by midpoint quadrature."""
    L = scene.light
    s = (np.arange(n) + 0.5) / n
    uu, vv = np.meshgrid(s, s, indexing="ij")
    y = np.asarray(L.corner) + uu[..., None] * np.asarray(L.u) + vv[..., None] * np.asarray(L.v)
    d = y - point
    r2 = np.sum(d * d, axis=-1)
    cos_x = d @ normal / np.sqrt(r2)
    cos_l = -(d @ np.asarray(L.normal)) / np.sqrt(r2)
    area = np.linalg.norm(np.cross(L.u, L.v))
    return float(np.sum(np.clip(cos_x, 0, None) * np.clip(cos_l, 0, None) / r2) * area / n / n * L.radiance[0])


def test_reported_standard_errors_are_honest_at_low_sample_counts():
    scene = build_scene(SceneSettings(), np.zeros(3), np.ones(3))
    geometry = scene_geometry(scene, None, None)
    lo, hi = np.asarray(scene.box_lo), np.asarray(scene.box_hi)
    m = 400
    p = np.tile([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] + 1e-4], (m, 1))
    nrm = np.tile([0.0, 0.0, 1.0], (m, 1))
    exact = scene.wall("floor").albedo[0] / np.pi * point_to_light_irradiance(scene, p[0], nrm[0])
    floor = Material(albedo=scene.wall("floor").albedo)
    rms = {}
    for N in (4, 64):
        a = estimate_radiance(geometry, p, nrm, floor, samples=N, rng=np.random.default_rng(N))
        b = estimate_radiance(geometry, p, nrm, floor, samples=N, rng=np.random.default_rng(N + 1))
        d = a.direct[:, 0]
        # with N samples the stderr is itself estimated: z follows Student's t, N - 1 dof
        t95 = {4: 3.182, 64: 1.998}[N]
        z = (d - exact) / a.direct_stderr[:, 0]  # form factor: against the closed form
        cover = np.mean(np.abs(z) < t95)
        assert 0.88 < cover < 0.995, f"N={N}: {cover:.1%} of direct estimates within their 95 % interval"
        zi = (a.indirect[:, 0] - b.indirect[:, 0]) / np.hypot(a.indirect_stderr[:, 0], b.indirect_stderr[:, 0])
        cover_i = np.mean(np.abs(zi) < t95)
        assert 0.85 < cover_i < 0.995, f"N={N}: {cover_i:.1%} of indirect differences within 95 % intervals"
        assert abs(d.mean() - exact) < 4 * d.std() / np.sqrt(m), f"N={N}: direct biased {d.mean()} vs {exact}"
        rms[N] = np.sqrt(np.mean((d - exact) ** 2))
    ratio = rms[4] / rms[64]
    assert 2.8 < ratio < 5.6, f"error should fall as 1/sqrt(N): 4 -> 64 paths gave x{ratio:.2f} (expect 4)"
