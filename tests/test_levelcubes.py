"""Per-level ambient cubes of indirect light: weights, splat, bracketing, lookup, file part."""
import json

import numpy as np
import OpenEXR
import pytest

from illumgrid.worker.grid import GridError, GridSpec, grid_spec_for, sample_grid, splat_to_grid
from illumgrid.worker.gridfile import GridFileError, read_grid, write_grid
from illumgrid.worker.levelcubes import (AXES, BIN_NAMES, LevelCubes, bracket_levels, cube_weights, sample_level_cubes,
                               splat_level_cubes)
from illumgrid.worker.levelset import extract_level_set, representative_points
from illumgrid.worker.volume import Volume

from tests.kit.support import sample_bake


def unit_normals(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_cube_weights_sum_to_one_and_pick_the_facing_bins():
    rng = np.random.default_rng(0)
    u = cube_weights(unit_normals(rng, 1000))
    assert u.shape == (1000, 6) and np.all(u >= 0)
    assert np.allclose(u.sum(axis=1), 1.0)
    assert np.allclose(cube_weights(AXES), np.eye(6))  # an axis normal is its own bin alone
    diag = cube_weights(np.array([[1.0, -1.0, 0.0]]) / np.sqrt(2))[0]
    assert np.allclose(diag, [0.5, 0, 0, 0.5, 0, 0])
    assert np.array_equal(cube_weights(np.zeros((1, 3))), np.zeros((1, 6)))


def sheet_samples(rng, n=4000):
    """Both faces of a horizontal sheet at z = 0.5: lit from below (up-facing 2.0) and dark above
    (down-facing 0.2); the two populations share positions."""
    p = np.column_stack([rng.uniform(0, 1, n), rng.uniform(0, 1, n), np.full(n, 0.5)])
    up = np.tile([0.0, 0.0, 1.0], (n, 1))
    points = np.concatenate([p, p])
    normals = np.concatenate([up, -up])
    values = np.concatenate([np.full((n, 3), 2.0), np.full((n, 3), 0.2)])
    return points, normals, values


def test_opposite_faces_in_one_cell_keep_their_own_light():
    rng = np.random.default_rng(1)
    points, normals, values = sheet_samples(rng)
    spec = GridSpec((9, 9, 9), (0.0, 0.0, 0.0), (0.125, 0.125, 0.125))
    cubes = splat_level_cubes(points, normals, values, spec, prior=0.05)
    q = np.array([[0.3, 0.6, 0.5], [0.7, 0.2, 0.5]])
    flat = cubes.reshape(spec.shape + (18,))
    up = np.einsum("nb,nbc->nc", cube_weights(np.tile([0, 0, 1.0], (2, 1))), sample_grid(flat, spec, q).reshape(2, 6, 3))
    down = np.einsum("nb,nbc->nc", cube_weights(np.tile([0, 0, -1.0], (2, 1))), sample_grid(flat, spec, q).reshape(2, 6, 3))
    # The plain mean would give 1.1 to both; the bins keep each face's light, up to the prior's share
    # of the mean (0.05 / 1.05 of the way to it).
    assert np.allclose(up, 2.0 - 0.9 * 0.05 / 0.55, atol=0.02), up
    assert np.allclose(down, 0.2 + 0.9 * 0.05 / 0.55, atol=0.02), down
    # A bin no sample faces (sideways) falls back to the mean.
    side = np.einsum("nb,nbc->nc", cube_weights(np.tile([1.0, 0, 0], (2, 1))), sample_grid(flat, spec, q).reshape(2, 6, 3))
    assert np.allclose(side, 1.1, atol=0.02), side


def test_the_fit_recovers_a_cube_from_samples_facing_every_way():
    """Samples whose light is an ambient cube's own evaluation, at random normals: the bins are
    fitted to what the lookup will blend, so the cube comes back (a per-bin weighted average
    smears oblique samples over the bins they face: measured 1.7 off at the centre)."""
    rng = np.random.default_rng(3)
    n = 4000
    p = rng.uniform(0, 1, (n, 3))
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    truth = np.array([3.0, 1.0, 2.0, 0.5, 4.0, 0.2])
    values = np.repeat((cube_weights(normals) @ truth)[:, None], 3, axis=1)
    spec = GridSpec((5, 5, 5), (0.0, 0.0, 0.0), (0.25, 0.25, 0.25))
    cubes = splat_level_cubes(p, normals, values, spec, prior=1e-4)
    assert np.abs(cubes[2, 2, 2, :, 0] - truth).max() < 0.02, cubes[2, 2, 2, :, 0]
    # the default ridge pulls the bins toward the mean a little: lookups stay within 25 %
    lc = LevelCubes(values=splat_level_cubes(p, normals, values, spec)[None], spec=spec,
                    isovalues=[0.0], samples=[n])
    q = rng.uniform(0.1, 0.9, (500, 3))
    qn = rng.normal(size=(500, 3))
    qn /= np.linalg.norm(qn, axis=1, keepdims=True)
    want = cube_weights(qn) @ truth
    got = sample_level_cubes(lc, 0.0, q, qn)[:, 0]
    assert np.abs(got - want).max() < 0.25 * want.mean()


def ball(n=24):
    k, j, i = np.mgrid[:n, :n, :n].astype(np.float64)
    c = (n - 1) / 2
    return Volume(1.0 - np.sqrt((i - c) ** 2 + (j - c) ** 2 + (k - c) ** 2) / 10.0)


def test_a_smooth_normal_independent_field_comes_back_at_the_vertices():
    vol = ball()
    spec = grid_spec_for(vol, 12)
    ls = extract_level_set(vol, 0.3)
    keep = representative_points(ls, grid_spec_for(vol, 24))
    field = lambda p: np.column_stack([1 + 0.02 * p[:, 0], 1 + 0.01 * p[:, 1], np.full(len(p), 0.5)])
    cubes = splat_level_cubes(ls.vertices[keep], ls.normals[keep], field(ls.vertices[keep]), spec)
    lc = LevelCubes(values=cubes[None], spec=spec, isovalues=[0.3], samples=[len(keep)])
    got = sample_level_cubes(lc, 0.3, ls.vertices, ls.normals)
    err = np.abs(got - field(ls.vertices)) / field(ls.vertices)
    assert err.max() < 0.02, f"worst relative error {err.max():.3%}"


def test_bracketing_skips_empty_levels_and_clamps_at_the_ends():
    iso = np.array([1.0, 2.0, 3.0, 4.0])
    samples = np.array([10, 0, 5, 7])
    assert bracket_levels(iso, samples, 0.5) == (0, 0, 0.0)
    assert bracket_levels(iso, samples, 9.0) == (3, 3, 0.0)
    lo, hi, t = bracket_levels(iso, samples, 2.5)  # level 1 is empty: bracket 1.0 .. 3.0
    assert (lo, hi) == (0, 2) and t == pytest.approx(0.75)
    assert bracket_levels(iso, samples, 3.0)[:2] == (0, 2) and bracket_levels(iso, samples, 3.0)[2] == pytest.approx(1.0)
    with pytest.raises(GridError, match="no baked level set"):
        bracket_levels(iso, np.zeros(4), 2.0)


def test_lookup_blends_the_two_bracketing_levels_linearly_in_value():
    spec = GridSpec((3, 3, 3), (0.0, 0.0, 0.0), (0.5, 0.5, 0.5))
    values = np.zeros((3,) + spec.shape + (6, 3), np.float32)
    values[0], values[1], values[2] = 1.0, 9.0, 3.0
    lc = LevelCubes(values=values, spec=spec, isovalues=[0.0, 1.0, 2.0], samples=[4, 0, 4])
    p = np.array([[0.4, 0.7, 0.1]])
    n = np.array([[0.0, 0.6, 0.8]])
    assert np.allclose(sample_level_cubes(lc, 0.5, p, n), 1.5)  # level 1 has no samples
    assert np.allclose(sample_level_cubes(lc, 2.0, p, n), 3.0)
    # a forced blend weighs the upper bracketing level by it; at an end level there is nothing to blend
    assert np.allclose(sample_level_cubes(lc, 0.5, p, n, blend=0.9), 0.1 * 1.0 + 0.9 * 3.0)
    assert np.allclose(sample_level_cubes(lc, 0.5, p, n, blend=0.0), 1.0)
    assert np.allclose(sample_level_cubes(lc, 2.5, p, n, blend=0.0), 3.0)
    with pytest.raises(GridError):
        LevelCubes(values=values[:2], spec=spec, isovalues=[0.0, 1.0, 2.0], samples=[1, 1, 1])


def test_level_sets_a_fifth_of_a_cell_apart_do_not_mix_their_light():
    # Two level sets far apart in value (0.2 and 0.8) but 1/5 of a grid cell apart in space: the
    # single grid blends texels belonging to both; the per-level cubes hold each apart.
    n = 32
    k, j, i = np.mgrid[:n, :n, :n].astype(np.float64)
    z = k / (n - 1)
    f = np.clip((z - 0.5) / 0.0125, 0, 1)  # 0 -> 1 over 0.0125 along z: one fifth of a cell below
    vol = Volume(f + 0.001 * i / n, spacing=(1 / (n - 1),) * 3)
    spec = grid_spec_for(vol, 17)  # cell 0.0625
    levels = [0.2, 0.8]
    pts, nrm, lvl, val = [], [], [], []
    for l, c in enumerate(levels):
        ls = extract_level_set(vol, c)
        keep = representative_points(ls, spec)
        pts.append(ls.vertices[keep]); nrm.append(ls.normals[keep])
        lvl.append(np.full(len(keep), l)); val.append(np.full((len(keep), 3), 1.0 if l == 0 else 0.0))
    P, V, Lv = np.concatenate(pts), np.concatenate(val), np.concatenate(lvl)
    grid, _ = splat_to_grid(P, V, Lv, np.array(levels), vol, spec, "bracket", k=16, smoothing=spec.cell)
    cubes = np.stack([splat_level_cubes(p, q, v, spec) for p, q, v in zip(pts, nrm, val)])
    lc = LevelCubes(values=cubes, spec=spec, isovalues=levels, samples=[len(p) for p in pts])
    ls = extract_level_set(vol, 0.2)
    from_grid = sample_grid(grid, spec, ls.vertices)
    from_levels = sample_level_cubes(lc, 0.2, ls.vertices, ls.normals)
    leak_grid = 1.0 - from_grid.mean()
    leak_levels = 1.0 - from_levels.mean()
    # measured: the grid loses ~40 % to the dark level set; the cubes lose nothing
    assert leak_grid > 0.1, f"the grid was expected to mix the level sets: leak {leak_grid:.1%}"
    assert abs(leak_levels) < 0.01, f"per-level cubes leaked {leak_levels:.1%}"


def test_the_levels_part_round_trips_and_is_laid_out_as_documented(tmp_path):
    rng = np.random.default_rng(4)
    grid, walls, meta = sample_bake(rng)
    spec = GridSpec((4, 3, 2), (-1.0, 2.0, 0.5), (0.7, 0.5, 2.0))
    values = rng.uniform(0, 9, (3,) + spec.shape + (6, 3)).astype(np.float32)
    lc = LevelCubes(values=values, spec=spec, isovalues=meta["isovalues"], samples=[5, 0, 9])
    path = write_grid(tmp_path / "g.exr", grid, walls, meta | {"bake": json.dumps(meta["bake"])}, levels=lc)
    back = read_grid(path).levels
    assert back is not None and back.spec == GridSpec((4, 3, 2), tuple(np.float32(spec.origin)), tuple(np.float32(spec.spacing)))
    assert np.allclose(back.values, values, rtol=2**-10) and list(back.samples) == [5, 0, 9]
    part = {p.name(): p for p in OpenEXR.File(str(path), separate_channels=True).parts}["levels"]
    w, h, d = spec.dims_xyz
    assert (part.width(), part.height()) == (w, 3 * d * h)
    assert set(part.channels) == {f"{b}.{c}" for b in BIN_NAMES for c in "RGB"}
    px = part.channels["ny.G"].pixels
    assert px.dtype == np.float16
    # row (l * d + k) * h + j, column i: level l, grid point (k, j, i); bin ny = 3, G = 1
    assert np.allclose(px.reshape(3, d, h, w), values[..., 3, 1], rtol=2**-10)
    assert np.array_equal(part.header["levelDims"], [w, h, d]) and part.header["levelSamples"] == [5.0, 0.0, 9.0]
    assert read_grid(write_grid(tmp_path / "plain.exr", grid, walls, meta)).levels is None


def test_level_cubes_for_other_isovalues_are_refused(tmp_path):
    grid, walls, meta = sample_bake(np.random.default_rng(5))
    spec = GridSpec((2, 2, 2), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    lc = LevelCubes(values=np.zeros((2,) + spec.shape + (6, 3)), spec=spec, isovalues=[0.1, 0.2], samples=[1, 1])
    with pytest.raises(GridFileError, match="level cubes are for 2 isovalues"):
        write_grid(tmp_path / "g.exr", grid, walls, meta, levels=lc)
    assert not (tmp_path / "g.exr").exists()
