"""The illumination grid: placement, interpolation of a known field, no leaks across values, lookups."""
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from illumgrid.worker.grid import GridError, GridSpec, IlluminationGrid, grid_spec_for, sample_grid, splat_to_grid
from illumgrid.worker.levelset import extract_level_set, representative_points
from illumgrid.worker.sampling import IsovalueSettings, choose_isovalues
from illumgrid.worker.volume import Volume


def ball(n=32, spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0)):
    k, j, i = np.mgrid[:n, :n, :n].astype(np.float64)
    c = (n - 1) / 2
    r = np.sqrt((i - c) ** 2 + (j - c) ** 2 + (k - c) ** 2)
    return Volume(1.0 - (r / 14.0) ** 2, spacing=spacing, origin=origin)


def field(xyz):
    """A smooth radiance field, RGB, varying over the volume by about 0.3."""
    x, y, z = xyz.T
    return np.stack([0.5 + 0.15 * np.sin(x / 6.0), 0.4 + 0.1 * np.cos(y / 7.0), 0.3 + 0.002 * x * z], axis=1)


def bake_field(volume, spec):
    """Representative points of adaptively chosen level sets, with the field as their radiance."""
    iso = choose_isovalues(volume, IsovalueSettings(range=(0.0, 0.97)), default_delta=spec.cell).isovalues
    pts, lvl = [], []
    for l, c in enumerate(iso):
        ls = extract_level_set(volume, c)
        pts.append(ls.vertices[representative_points(ls, spec)])
        lvl.append(np.full(len(pts[-1]), l))
    pts = np.concatenate(pts).astype(np.float64)
    return pts, np.concatenate(lvl), iso


def test_grid_spec_corners_lie_on_the_bounding_box():
    vol = Volume(np.zeros((10, 20, 40)), spacing=(0.5, 1.0, 2.0), origin=(1.0, 2.0, 3.0))
    spec = grid_spec_for(vol, 16)
    lo, hi = vol.bounds()
    assert max(spec.dims_xyz) == 16
    assert np.allclose(spec.origin, lo)
    far = np.asarray(spec.origin) + (np.asarray(spec.dims_xyz) - 1) * spec.spacing
    assert np.allclose(far, hi), f"far corner {far}, bounding box {hi}"
    assert max(spec.spacing) <= (hi - lo).max() / 15 + 1e-12
    assert GridSpec.from_dict(spec.to_dict()) == spec


# The field's steepest slope (channel B, about 0.085 per world unit here) times one grid cell
# (1.35) is 0.115: the grid must do better than a third of that at every confident grid point.
@pytest.mark.parametrize("method,tol", [("bracket", 0.035), ("shepard", 0.035)])
def test_grid_reproduces_a_smooth_field(method, tol):
    vol = ball(origin=(-4.0, 1.0, 2.0))
    spec = grid_spec_for(vol, 24)
    pts, lvl, iso = bake_field(vol, spec)
    out, conf = splat_to_grid(pts, field(pts), lvl, iso, vol, spec, method)
    gp = spec.points()
    f = vol.sample_trilinear(gp)
    covered = (conf.ravel() > 0.9) & (f >= iso[0]) & (f <= iso[-1])
    err = np.abs(out.reshape(-1, 3) - field(gp))[covered]
    assert covered.sum() > 0.2 * spec.size
    assert err.max() < tol, f"{method}: max error {err.max():.4f} over {covered.sum()} grid points, tolerance {tol}"


def test_bracket_does_not_blend_nearly_touching_level_sets_of_distant_value():
    n = 32
    k, j, i = np.mgrid[:n, :n, :n].astype(np.float64)
    vol = Volume(np.tanh((i - 16.5) / 0.5))  # f = -0.5 and +0.5 lie 0.66 voxel apart near x = 16.5
    spec = grid_spec_for(vol, n)  # one grid cell per voxel
    iso = np.array([-0.5, 0.5])
    pts, lvl = [], []
    for l, c in enumerate(iso):
        ls = extract_level_set(vol, c)
        pts.append(ls.vertices[representative_points(ls, spec)])
        lvl.append(np.full(len(pts[-1]), l))
    pts, lvl = np.concatenate(pts), np.concatenate(lvl)
    radiance = np.where(lvl[:, None] == 0, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])  # red below, green above
    red_side = np.isin(spec.points()[:, 0], [15.0, 16.0])  # f <= -0.76 there: below both, the red side
    bracket, _ = splat_to_grid(pts, radiance, lvl, iso, vol, spec, "bracket")
    shepard, _ = splat_to_grid(pts, radiance, lvl, iso, vol, spec, "shepard")
    green_bracket = bracket.reshape(-1, 3)[red_side, 1]
    green_shepard = shepard.reshape(-1, 3)[red_side, 1]
    assert green_bracket.max() < 1e-6, f"bracket leaked green {green_bracket.max():.3f} onto the red side"
    assert green_shepard.mean() > 0.03, f"shepard was expected to blend, green {green_shepard.mean():.3f}"


def test_bracket_blends_linearly_in_value_between_levels():
    k, j, i = np.mgrid[:16, :16, :16].astype(np.float64)
    vol = Volume(i)  # f = x: level sets are planes x = c
    spec = grid_spec_for(vol, 16)
    yz = np.stack(np.meshgrid(np.arange(16.0), np.arange(16.0)), -1).reshape(-1, 2)
    pts = np.concatenate([np.c_[np.full(len(yz), 4.0), yz], np.c_[np.full(len(yz), 8.0), yz]])
    lvl = np.repeat([0, 1], len(yz))
    values = np.repeat([[0.0], [1.0]], len(yz), axis=0)
    out, conf = splat_to_grid(pts, values, lvl, np.array([4.0, 8.0]), vol, spec, "bracket")
    line = out[0, 0, :, 0]
    assert np.allclose(line[4:9], [0, 0.25, 0.5, 0.75, 1.0], atol=1e-6), line
    assert np.allclose(line[:4], 0.0) and np.allclose(line[9:], 1.0), "outside the baked range: nearest level"
    # Full on the sampled planes, half two cells from both (smoothstep midpoint), none 7 cells out.
    assert np.allclose(conf[0, 0, [4, 6, 8, 15]], [1.0, 0.5, 1.0, 0.0], atol=1e-6), conf[0, 0]


def test_unreached_grid_points_get_nearest_reached_value_and_zero_confidence():
    vol = ball(32)
    spec = grid_spec_for(vol, 32)
    ls = extract_level_set(vol, 0.9)  # a small sphere, radius about 4.4, in the middle
    pts = ls.vertices[representative_points(ls, spec)].astype(np.float64)
    values = {"total": field(pts), "indirect": 0.5 * field(pts)}
    gp = spec.points()
    for method in ("bracket", "shepard"):
        out, conf = splat_to_grid(pts, values, np.zeros(len(pts), int), np.array([0.9]), vol, spec, method)
        assert set(out) == {"total", "indirect"} and out["total"].shape == spec.shape + (3,)
        assert conf[0, 0, 0] == 0.0 and conf.max() == 1.0 and conf.min() >= 0.0
        reached = np.flatnonzero(conf.ravel() > 0)
        d = np.linalg.norm(gp[reached], axis=1)  # distance to the corner grid point (0, 0, 0)
        candidates = out["total"].reshape(-1, 3)[reached[np.isclose(d, d.min())]]
        assert np.any(np.all(np.isclose(candidates, out["total"][0, 0, 0], atol=1e-6), axis=1)), \
            f"{method}: the far corner should copy the nearest grid point that a sample reaches"
        assert np.allclose(out["indirect"], 0.5 * out["total"], atol=1e-6)


def test_no_samples_give_zero_confidence():
    spec = GridSpec((4, 4, 4), (0, 0, 0), (1, 1, 1))
    out, conf = splat_to_grid(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, int), np.array([0.5]), ball(4), spec)
    assert out.shape == (4, 4, 4, 3) and not conf.any()


def test_bad_inputs_raise_grid_error():
    spec = GridSpec((4, 4, 4), (0, 0, 0), (1, 1, 1))
    with pytest.raises(GridError):
        splat_to_grid(np.zeros((3, 3)), np.zeros((2, 3)), np.zeros(3, int), np.array([0.5]), ball(4), spec)
    with pytest.raises(GridError):
        splat_to_grid(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3, int), np.array([0.5]), ball(4), spec, "splines")
    with pytest.raises(GridError):
        IlluminationGrid(np.zeros((4, 4, 4, 3)), np.zeros((4, 4, 4, 4)), spec)


def test_sample_grid_linear_matches_clamped_trilinear_texture():
    rng = np.random.default_rng(0)
    spec = GridSpec((5, 6, 7), (1.0, -2.0, 0.5), (0.5, 1.0, 2.0))
    grid = rng.random(spec.shape + (3,)).astype(np.float32)
    at_points = sample_grid(grid, spec, spec.points())
    assert np.allclose(at_points, grid.reshape(-1, 3)), "texel centres sit on grid points"
    pts = spec.origin + rng.uniform(-0.3, 1.3, (500, 3)) * (np.asarray(spec.dims_xyz) - 1) * spec.spacing
    kji = ((pts - spec.origin) / spec.spacing)[:, ::-1].T
    expected = np.stack([map_coordinates(grid[..., ch], kji, order=1, mode="nearest") for ch in range(3)], axis=1)
    assert np.allclose(sample_grid(grid, spec, pts), expected, atol=1e-6)
    mid = np.asarray(spec.origin) + [0.25, 0.0, 0.0]  # halfway between texels i = 0 and 1
    assert np.allclose(sample_grid(grid[..., 0], spec, mid[None]), 0.5 * (grid[0, 0, 0, 0] + grid[0, 0, 1, 0]))


def test_sample_grid_nearest_picks_the_closest_texel_and_clamps():
    spec = GridSpec((4, 1, 1), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    grid = np.arange(4.0).reshape(1, 1, 4)
    x = np.array([-5.0, 0.49, 0.51, 2.5, 9.0])
    pts = np.c_[x, np.zeros(5), np.zeros(5)]
    assert np.array_equal(sample_grid(grid, spec, pts, "nearest"), [0, 0, 1, 3, 3])
    assert np.allclose(sample_grid(grid, spec, pts), [0, 0.49, 0.51, 2.5, 3])


@pytest.mark.parametrize("method", ["bracket", "shepard"])
def test_smoothing_averages_the_noise_of_neighbouring_samples(method):
    """Monte Carlo noise at the samples: a one-cell smoothing distance averages the k nearest,
    where plain Shepard hands each grid point its nearest sample's noise."""
    volume = ball()
    spec = grid_spec_for(volume, 24)
    pts, lvl, iso = bake_field(volume, spec)
    truth = field(pts)
    noisy = truth * (1 + 0.5 * np.random.default_rng(4).standard_normal(truth.shape))
    err = {}
    for h in (0.0, 1.0):
        grid, conf = splat_to_grid(pts, noisy, lvl, iso, volume, spec, method, k=16, smoothing=h * spec.cell)
        reached = conf.reshape(-1) > 0.99
        expected = field(spec.points())[reached]
        err[h] = np.sqrt(np.mean((grid.reshape(-1, 3)[reached] - expected) ** 2))
    assert err[1.0] < 0.7 * err[0.0], f"smoothing should average the noise: rms {err[0.0]:.4f} -> {err[1.0]:.4f}"
