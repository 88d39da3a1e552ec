"""Level sets: geometry, normal orientation, winding, representative points."""
import numpy as np
import pytest

from illumgrid.worker.grid import GridSpec, grid_spec_for
from illumgrid.worker.levelset import (ExtractionVolume, LevelSet, block_mean, brick_ranges, extract_level_set,
                                       extraction_step, face_normals, representative_points)
from illumgrid.worker.volume import Volume


def ball_volume(n=32, spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0), radius=10.0):
    """f = radius - |x - centre|: positive inside a ball, so -grad f points out of it."""
    sx, sy, sz = spacing
    k, j, i = np.mgrid[:n, :n, :n].astype(np.float64)
    centre = (n - 1) / 2
    r = np.sqrt(((i - centre) * sx) ** 2 + ((j - centre) * sy) ** 2 + ((k - centre) * sz) ** 2)
    centre_world = np.asarray(origin) + centre * np.asarray(spacing)
    return Volume(radius - r, spacing=spacing, origin=origin), centre_world


@pytest.mark.parametrize("spacing", [(1.0, 1.0, 1.0), (0.8, 1.0, 1.3)])
def test_ball_level_set_is_sphere_of_right_radius(spacing):
    origin = (5.0, -3.0, 2.0)
    vol, centre = ball_volume(spacing=spacing, origin=origin, radius=20.0)
    ls = extract_level_set(vol, 10.0)  # sphere of radius 10 world units
    r = np.linalg.norm(ls.vertices - centre, axis=1)
    half_voxel = 0.5 * max(spacing)
    assert np.abs(r - 10.0).max() < half_voxel, f"radius range {r.min():.3f}..{r.max():.3f}, expected 10 +- {half_voxel}"
    assert ls.vertices.dtype == np.float32 and ls.faces.dtype == np.int32
    assert ls.normals.shape == ls.vertices.shape and ls.grad_mag.shape == (len(ls.vertices),)


def test_ball_normals_point_out_and_have_unit_length():
    vol, centre = ball_volume()
    ls = extract_level_set(vol, 3.0)
    radial = (ls.vertices - centre) / np.linalg.norm(ls.vertices - centre, axis=1, keepdims=True)
    cos = np.sum(ls.normals * radial, axis=1)
    assert cos.min() > 0.95, f"normals should point radially out of f > c, worst cos {cos.min():.3f}"
    assert np.allclose(np.linalg.norm(ls.normals, axis=1), 1.0, atol=1e-5)


def test_grad_mag_is_world_slope():
    # f = 10 - r has |grad f| = 1 per world unit whatever the spacing (voxel units would differ).
    vol, _ = ball_volume(spacing=(0.5, 0.5, 0.5), radius=6.0)
    ls = extract_level_set(vol, 2.0)
    assert np.abs(ls.grad_mag - 1.0).max() < 0.05, f"|grad f| {ls.grad_mag.min():.3f}..{ls.grad_mag.max():.3f}, expected 1"


def test_winding_agrees_with_normals_and_encloses_positive_volume():
    vol, centre = ball_volume()
    ls = extract_level_set(vol, 3.0)
    fn = face_normals(ls.vertices, ls.faces)
    vertex_normal_sum = ls.normals[ls.faces].sum(axis=1)
    agree = np.einsum("ij,ij->i", fn, vertex_normal_sum) > 0
    assert agree.all(), f"{(~agree).sum()} of {len(agree)} faces wind against their normals"
    v = ls.vertices.astype(np.float64) - centre
    signed_volume = np.einsum("ij,ij->i", v[ls.faces[:, 0]], np.cross(v[ls.faces[:, 1]], v[ls.faces[:, 2]])).sum() / 6
    expected = 4 / 3 * np.pi * 7.0**3
    assert signed_volume > 0, "counter-clockwise seen from outside must enclose positive volume"
    assert abs(signed_volume - expected) / expected < 0.05, f"enclosed volume {signed_volume:.1f}, sphere {expected:.1f}"


def test_normals_follow_minus_gradient_for_a_hollow():
    # f = r: the region f > c is outside the sphere, so -grad f points to the centre.
    vol, centre = ball_volume()
    hollow = Volume(-vol.values, vol.spacing, vol.origin)
    ls = extract_level_set(hollow, -3.0)
    radial = ls.vertices - centre
    assert np.all(np.sum(ls.normals * radial, axis=1) < 0), "normals must point into the hollow ball"
    fn = face_normals(ls.vertices, ls.faces)
    assert np.all(np.einsum("ij,ij->i", fn, ls.normals[ls.faces].sum(axis=1)) > 0)


@pytest.mark.parametrize("c", [-100.0, 100.0, 10.0])
def test_empty_level_set_is_none(c):
    vol, _ = ball_volume(radius=10.0)  # values from 10 - 26.8 up to about 9.1
    assert extract_level_set(vol, c) is None


def test_constant_volume_has_no_level_set():
    assert extract_level_set(Volume(np.ones((8, 8, 8))), 1.0) is None


def test_representative_points_one_per_occupied_cell_nearest_its_grid_point():
    vol, _ = ball_volume()
    ls = extract_level_set(vol, 2.0)
    spec = grid_spec_for(vol, 12)
    idx = representative_points(ls, spec)
    s = (ls.vertices.astype(np.float64) - spec.origin) / np.asarray(spec.spacing)
    cell = np.rint(s).astype(int)
    cell_id = np.ravel_multi_index(cell[:, ::-1].T, spec.shape)
    occupied = np.unique(cell_id)
    assert len(idx) == len(occupied) == len(np.unique(cell_id[idx])), "exactly one vertex per occupied cell"
    assert len(idx) < len(ls.vertices) / 4, "representatives should be far fewer than vertices here"
    d = np.linalg.norm((s - cell) * spec.spacing, axis=1)
    best = np.full(cell_id.max() + 1, np.inf)
    np.minimum.at(best, cell_id, d)
    assert np.allclose(d[idx], best[cell_id[idx]]), "each representative is its cell's nearest vertex"


def test_representative_points_of_empty_level_set():
    empty = LevelSet(1.0, np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32), np.zeros(0, np.float32))
    spec = GridSpec((4, 4, 4), (0, 0, 0), (1, 1, 1))
    assert representative_points(empty, spec).shape == (0,)


# --- extraction at the grid's resolution: bricks and block means --------------------------------

def noisy_ramp(shape=(40, 37, 45), seed=0):
    """Noise on a ramp along x: many small level-set pieces, some bricks uncrossed at either end."""
    rng = np.random.default_rng(seed)
    return (rng.normal(size=shape) + np.linspace(-3, 3, shape[2])[None, None, :]).astype(np.float32)


def test_brick_ranges_bound_each_brick_with_its_far_corners_and_pass_over_nan():
    values = noisy_ramp()
    values[3, 4, 5] = np.nan
    b = brick_ranges(values, 8)
    assert b.lo.shape == (5, 5, 6)  # 39, 36, 44 cells in bricks of 8
    for a, j, i in np.ndindex(b.lo.shape):
        block = values[a * 8: a * 8 + 9, j * 8: j * 8 + 9, i * 8: i * 8 + 9]
        assert (np.nanmin(block), np.nanmax(block)) == (b.lo[a, j, i], b.hi[a, j, i]), (a, j, i)


@pytest.mark.parametrize("c", [-2.5, 0.0, 2.9, 4.5])
def test_bricked_extraction_makes_the_whole_volume_mesh(c):
    vol = Volume(noisy_ramp(), spacing=(0.7, 0.9, 1.1), origin=(3.0, -2.0, 5.0))
    whole = extract_level_set(vol, c)
    bricked = extract_level_set(vol, c, bricks=brick_ranges(vol.values, 8))
    if whole is None:
        assert bricked is None, f"isovalue {c}: no level set in the whole volume, one from the bricks"
        return
    assert np.array_equal(whole.faces, bricked.faces), f"isovalue {c}: the faces differ"
    np.testing.assert_allclose(bricked.vertices, whole.vertices, atol=1e-5 * 40, rtol=0)  # float32 rounding
    np.testing.assert_allclose(bricked.normals, whole.normals, atol=1e-4)


def test_a_level_set_that_crosses_no_brick_is_none():
    values = noisy_ramp()
    values[values > 2.0] = 2.0
    assert extract_level_set(Volume(values), 2.5, bricks=brick_ranges(values, 8)) is None


def test_block_mean_keeps_a_linear_field_at_the_block_centres():
    k, j, i = np.mgrid[:13, :10, :17].astype(np.float64)
    vol = Volume(2.0 * i * 0.5 - 3.0 * j * 0.7 + 0.5 * k * 1.2, spacing=(0.5, 0.7, 1.2), origin=(1.0, 2.0, 3.0))
    coarse = block_mean(vol, (3, 2, 4))
    assert coarse.values.shape == (3, 5, 5) and coarse.spacing == pytest.approx((1.5, 1.4, 4.8))
    kc, jc, ic = np.mgrid[:3, :5, :5]
    world = np.stack([ic, jc, kc], -1).reshape(-1, 3) * coarse.spacing + coarse.origin
    f = 2.0 * (world[:, 0] - 1.0) - 3.0 * (world[:, 1] - 2.0) + 0.5 * (world[:, 2] - 3.0)
    np.testing.assert_allclose(coarse.values.ravel(), f, atol=1e-5)
    assert block_mean(vol, (1, 1, 1)) is vol


@pytest.mark.parametrize("spacing, cell, step", [
    ((2.0, 2.0, 2.0), (3.16, 3.16, 3.16), (1, 1, 1)),  # the head demo at 100^3, 64^3 grid: unchanged
    ((1.5625,) * 3, (3.15,) * 3, (1, 1, 1)),  # 128^3: 1.56 mm is still about half a 3.15 mm cell
    ((0.78125,) * 3, (3.15,) * 3, (2, 2, 2)),  # 256^3
    ((0.7, 0.7, 0.8), (7.45, 7.45, 7.61), (5, 5, 4)),  # the CT on a 64-point grid
])
def test_extraction_step_keeps_samples_within_half_a_grid_cell(spacing, cell, step):
    assert extraction_step(spacing, cell) == step
    for s, h, c in zip(step, spacing, cell):  # the largest whole step within half a cell, or none
        assert (s == 1 or s * h <= 0.5 * c) and (s + 1) * h > 0.5 * c


def test_coarse_ball_stays_within_the_downsampling_bound_of_the_full_resolution_one():
    from scipy.spatial import cKDTree

    vol, centre = ball_volume(n=72, spacing=(0.5, 0.5, 0.5), radius=20.0)  # level 10: radius 10
    step = (3, 3, 3)
    fine = extract_level_set(vol, 10.0)
    coarse = ExtractionVolume.prepare(vol, step).extract(10.0)
    h = 1.5  # the coarse spacing, at most half a grid cell by the rule
    r = np.linalg.norm(coarse.vertices - centre, axis=1)
    assert np.abs(r - 10.0).max() < 0.1 * h, f"coarse radius {r.min():.3f}..{r.max():.3f}, expected 10"
    # against the full-resolution mesh (vertex to nearest vertex: includes each mesh's vertex gaps)
    to_fine = cKDTree(fine.vertices).query(coarse.vertices)[0]
    to_coarse = cKDTree(coarse.vertices).query(fine.vertices)[0]
    assert to_fine.max() <= 0.5 * h and to_fine.mean() <= 0.25 * h, f"coarse to fine {to_fine.max():.3f} max"
    assert to_coarse.max() <= h, f"Hausdorff distance {to_coarse.max():.3f}, bound one coarse sample {h}"
    cos = np.sum(coarse.normals * (coarse.vertices - centre) / r[:, None], axis=1)
    assert cos.min() > 0.99, "coarse normals should still point out of the ball"
    assert len(coarse.vertices) < len(fine.vertices) / 6
