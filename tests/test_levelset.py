"""Level sets: geometry, normal orientation, winding, representative points."""
import numpy as np
import pytest

from illumgrid.worker.grid import GridSpec, grid_spec_for
from illumgrid.worker.levelset import LevelSet, extract_level_set, face_normals, representative_points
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
