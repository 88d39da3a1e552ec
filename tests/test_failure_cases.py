"""Where the grid's methods fail, each measured against a traced reference and bounded.

Figures measured when these bounds were set are in the comments and in docs/accuracy.md.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from illumgrid.worker.ruler.accuracy import luminance, reference_level_set, shading_error
from illumgrid.worker.bake import BakeSettings, write_bake
from illumgrid.worker.driver import bake
from illumgrid.worker.grid import GridSpec, sample_grid, splat_to_grid
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.levelcubes import LevelCubes, sample_level_cubes, splat_level_cubes
from illumgrid.worker.levelset import LevelSet, extract_level_set, representative_points
from illumgrid.worker.sampling import IsovalueSettings, choose_isovalues
from illumgrid.worker.scene import Material, SceneSettings, build_scene, scene_geometry
from illumgrid.worker.ruler.shade import shade_level_set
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
    # measured: grid max 5.5 (bound 12); grid errs 28 %, its worst vertex 4.0x the mean luminance
    # off, at the ball's top; hybrid below the reference's noise, its worst vertex 0.64x (p95 0.20)
    assert e["hybrid"][0].rms < 0.06, f"near the light hybrid errs {e['hybrid'][0].rms:.1%}"
    grid, shaded, ref = e["grid"]
    off = np.abs(luminance(shaded.radiance) - luminance(ref.radiance)) / np.mean(luminance(ref.radiance))
    worst = ref.points[np.argsort(off)[-5:], 2]
    top = ref.points[:, 2].max()
    assert np.all(worst >= top - 0.05), f"grid mode's outliers should be at the ball's top ({top:.3f}), are at z {worst}"
    assert 2.0 <= grid.max <= 6.0, f"grid mode's worst vertex is {grid.max:.1f}x the mean luminance off (measured 4.0)"
    hybrid = e["hybrid"][0]
    assert hybrid.max <= 1.0 and hybrid.p95 <= 0.3, \
        f"hybrid's outliers should stay bounded: worst {hybrid.max:.2f}x, p95 {hybrid.p95:.2f}x the mean luminance"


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


# ---------------------------------------------------------------------------------------------
# The indirect-light lookup itself, on synthetic samples: the per-level ambient cubes
# (worker.levelcubes) and the single grid's splat (worker.grid), at the bake's sampling density.
# ---------------------------------------------------------------------------------------------
CUBE = GridSpec((17,) * 3, (-0.5,) * 3, (1 / 16,) * 3)  # the cubes at half the grid's resolution,
GRID = GridSpec((33,) * 3, (-0.5,) * 3, (1 / 32,) * 3)  # as the bake's 32 of 64 points
H = CUBE.cell


def sheet(rng, z: float, normal, light: float, n: int = 20000):
    """Dense samples (points, normals, RGB values) on the plane through (0, 0, z) with ``normal``."""
    normal = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    p = np.column_stack([rng.uniform(-0.45, 0.45, n), rng.uniform(-0.45, 0.45, n), np.zeros(n)])
    p[:, 2] = z - p[:, :2] @ normal[:2] / normal[2]
    return p, np.tile(normal, (n, 1)), np.full((n, 3), float(light))


def join(*sheets):
    return tuple(np.concatenate(a) for a in zip(*sheets))


def bake_like(samples):
    """What the bake traces of a level set: one vertex per occupied texel of the grid."""
    p, n, v = samples
    ls = LevelSet(0.0, p.astype(np.float32), np.zeros((0, 3), np.int32), n.astype(np.float32),
                  np.ones(len(p), np.float32))
    keep = representative_points(ls, GRID)
    return p[keep], n[keep], v[keep]


def cubes_of(levels, isovalues) -> LevelCubes:
    """The bake's per-level cubes (smoothing one cube cell) of each level's (points, normals, values)."""
    values = np.stack([splat_level_cubes(p, n, v, CUBE, smoothing=H) for p, n, v in levels])
    return LevelCubes(values=values, spec=CUBE, isovalues=np.asarray(isovalues, np.float64),
                      samples=[len(p) for p, _, _ in levels])


def grid_of(samples, level_index, isovalues, volume, method="bracket"):
    """The single grid as the bake splats it (16 neighbours, smoothing one grid cell)."""
    g, _ = splat_to_grid(samples[0], samples[2], level_index, np.asarray(isovalues, np.float64), volume, GRID,
                         method, k=16, smoothing=GRID.cell)
    return g


def inner(points):
    return np.all(np.abs(points) < 0.3, axis=1)  # away from the sheets' edges


def flat_volume() -> Volume:
    return Volume(np.zeros((8, 8, 8), np.float32), (1 / 7,) * 3, (-0.5,) * 3)


def test_opposite_faces_closer_than_a_cell_keep_their_light_in_the_cubes_not_in_the_grid():
    """A tilted slab 0.4 cube cells thick, its faces lit 2.0 and 0.2 (a sulcus's banks, a thin
    sheet): the cubes bin samples by normal, so each face keeps its light; the single grid,
    blind to normals, gives both the mean.

    Bound: cubes <= 3 % RMS on the bright face and <= 15 % on the dark one (measured 1.0 % and
    9.7 %: the dark face's bins share the ridge toward the cell's mean); the grid >= 25 % and
    >= 250 % (measured 36 % and 355 %).
    """
    rng = np.random.default_rng(0)
    n = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    half = 0.2 * H / n[2]
    bright, dark = sheet(rng, 0.02 + half, n, 2.0), sheet(rng, 0.02 - half, -n, 0.2)
    samples = bake_like(join(bright, dark))
    cubes = cubes_of([samples], [0.5])
    grid = grid_of(samples, np.zeros(len(samples[0]), int), [0.5], flat_volume())
    err = {}
    for name, (p, nrm, v) in (("bright", bright), ("dark", dark)):
        i = inner(p)
        err[name] = np.sqrt(np.mean((sample_level_cubes(cubes, 0.5, p[i], nrm[i])[:, 0] / v[i, 0] - 1) ** 2))
        err["grid " + name] = np.sqrt(np.mean((sample_grid(grid, GRID, p[i])[:, 0] / v[i, 0] - 1) ** 2))
    assert err["bright"] < 0.03 and err["dark"] < 0.15, f"the cubes should keep the faces apart: {err}"
    assert err["grid bright"] > 0.25 and err["grid dark"] > 2.5, f"the grid should mix the faces: {err}"


def test_same_facing_sheets_a_fraction_of_a_cell_apart_bleed_into_each_other():
    """Two up-facing sheets 0.3 cube cells apart, lit 2.0 (P) and 0.2 (Q), the volume rising
    from 0.3 on P to 0.7 on Q. On different baked levels the cubes keep them apart (each level's
    cubes hold its own sheet only), but the single grid's splat blends its grid points' levels
    by the value there and bleeds Q's light into P; and where both sheets lie on one level set
    (a fold laid over itself), the cubes cannot tell them apart either: same bin, same cell.

    Bleed = (lookup on P - P's light) / (Q's light - P's light). Bound: cubes, each on its own
    level, < 1 % (measured 0); the grid's bracket splat 20-45 % (measured 32 %), Shepard's
    30-60 % (measured 45 %); the cubes with both on one level 30-60 % (measured 45 %).
    """
    rng = np.random.default_rng(1)
    z_p, dz = 0.01, 0.3 * H
    P, Q = sheet(rng, z_p, [0, 0, 1], 2.0), sheet(rng, z_p + dz, [0, 0, 1], 0.2)
    n = 65
    z = np.linspace(-0.5, 0.5, n)[:, None, None] * np.ones((n, n, n))
    volume = Volume(np.clip(0.3 + 0.4 * (z - z_p) / dz, 0.0, 1.0).astype(np.float32), (1 / (n - 1),) * 3, (-0.5,) * 3)
    sp, sq = bake_like(P), bake_like(Q)
    both = join(sp, sq)
    level = np.r_[np.zeros(len(sp[0]), int), np.ones(len(sq[0]), int)]
    i = inner(P[0])
    on_p = lambda L: float(np.mean((L - 2.0) / (0.2 - 2.0)))  # noqa: E731
    bleed = {m: on_p(sample_grid(grid_of(both, level, [0.3, 0.7], volume, m), GRID, P[0][i])[:, 0])
             for m in ("bracket", "shepard")}
    bleed["cubes, own levels"] = on_p(sample_level_cubes(cubes_of([sp, sq], [0.3, 0.7]), 0.3, P[0][i], P[1][i])[:, 0])
    bleed["cubes, one level"] = on_p(sample_level_cubes(cubes_of([bake_like(join(P, Q))], [0.5]), 0.5,
                                                        P[0][i], P[1][i])[:, 0])
    assert abs(bleed["cubes, own levels"]) < 0.01, bleed
    assert 0.2 < bleed["bracket"] < 0.45 and 0.3 < bleed["shepard"] < 0.6, bleed
    assert 0.3 < bleed["cubes, one level"] < 0.6, bleed


def test_level_set_that_splits_between_baked_levels_takes_the_far_level_s_light():
    """Two balls joined by a tube whose value peaks at 0.6: baked at 0.3 (balls and tube) and 0.7
    (two balls, 6 cube cells apart), the held-out 0.5 still has the tube, 2-4 cube cells from
    any sample of the 0.7 level. The indirect light is dark along the tube (0.3) and bright by
    the balls (1.5). The lookup blends the 0.7 level's cubes in with t = 0.5, and there they hold
    the balls' light (reached from the balls' faces or filled from the nearest reached point).

    Bound: on the tube the error is at most t x the contrast, (1.5 - 0.3) / 0.3 / 2 = 200 %,
    and it reaches it: mean 180-210 % (measured +202 %). It is flagged by distance: the
    vertices more than one cube cell from every sample of a bracketing level (9 % here, the
    whole tube among them) err > 100 % RMS (measured 179 %), the rest < 6 % (measured 3.6 %);
    the lower level alone would give 5.5 % on the tube.
    """
    m = 65
    axis = np.linspace(-0.5, 0.5, m)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    balls = np.maximum(*(np.exp(-((x - s) ** 2 + y**2 + z**2) / (2 * 0.11**2)) for s in (-0.32, 0.32)))
    tube = 0.6 * np.exp(-(y**2 + z**2) / (2 * 0.05**2)) * (np.abs(x) < 0.3)
    volume = Volume(np.maximum(balls, tube).astype(np.float32), (1 / (m - 1),) * 3, (-0.5,) * 3)

    def light(p):
        t = np.clip((np.abs(p[:, 0]) - 0.12) / 0.08, 0, 1)
        return 0.3 + 1.2 * t * t * (3 - 2 * t)

    levels = []
    for c in (0.3, 0.7):
        ls = extract_level_set(volume, c)
        p = ls.vertices[representative_points(ls, GRID)].astype(np.float64)
        n = ls.normals[representative_points(ls, GRID)].astype(np.float64)
        levels.append((p, n, np.repeat(light(p)[:, None], 3, axis=1)))
    held = extract_level_set(volume, 0.5)
    p, n = held.vertices.astype(np.float64), held.normals.astype(np.float64)
    rel = sample_level_cubes(cubes_of(levels, [0.3, 0.7]), 0.5, p, n)[:, 0] / light(p) - 1
    tube = np.abs(p[:, 0]) < 0.1
    far = np.max([cKDTree(q).query(p)[0] for q, _, _ in levels], axis=0) > H
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    assert 1.8 < rel[tube].mean() < 2.1, f"tube: {rel[tube].mean():+.0%} (bound t x contrast = 200 %)"
    assert far[tube].all() and 0.03 < far.mean() < 0.2, f"flagged {far.mean():.1%}, tube {far[tube].mean():.0%}"
    assert rms(rel[far]) > 1.0 and rms(rel[~far]) < 0.06, f"flagged {rms(rel[far]):.0%}, rest {rms(rel[~far]):.1%}"


def test_a_step_of_indirect_light_blurs_over_two_cube_cells():
    """An up-facing plane lit 2.0 left of x0 and 0.2 right of it (a shadow's edge in the indirect
    light, or a sheet's lit side meeting its shaded side): the cubes' fit (one cell of
    smoothing) and the trilinear lookup spread the step.

    Bound: the 10-90 % transition spans 1.5-3 cube cells (measured 2.2); the single grid, twice
    as fine, 2-4 of its own cells (measured 2.9, i.e. 1.5 cube cells). No overshoot (the
    lookup stays within the two lights).
    """
    rng = np.random.default_rng(3)
    x0 = 0.013  # off the grid points
    p, n, _ = sheet(rng, 0.01, [0, 0, 1], 1.0)
    samples = bake_like((p, n, np.where(p[:, :1] < x0, 2.0, 0.2) * np.ones((1, 3))))
    xs = np.linspace(-0.3, 0.3, 601)
    q = np.column_stack([xs, np.full_like(xs, 0.03), np.full_like(xs, 0.01)])
    up = np.tile([0.0, 0.0, 1.0], (len(xs), 1))

    def width(L):
        dark = (2.0 - L) / 1.8  # 0 on the lit side, 1 on the dark one
        assert dark.min() > -0.01 and dark.max() < 1.01, f"overshoot: {dark.min():.3f}..{dark.max():.3f}"
        return float(xs[np.argmax(dark > 0.9)] - xs[np.argmax(dark > 0.1)])

    cubes = width(sample_level_cubes(cubes_of([samples], [0.5]), 0.5, q, up)[:, 0]) / H
    grid = width(sample_grid(grid_of(samples, np.zeros(len(samples[0]), int), [0.5], flat_volume()), GRID, q)[:, 0])
    assert 1.5 < cubes < 3.0, f"cubes: 10-90 % over {cubes:.2f} cells"
    assert 2.0 < grid / GRID.cell < 4.0, f"grid: 10-90 % over {grid / GRID.cell:.2f} of its cells"
