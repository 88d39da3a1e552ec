"""The at-rest estimator (`worker.ruler.rest`): K traced bounces, then the bake read as a cache."""
from __future__ import annotations


import numpy as np
import pytest

from illumgrid.worker.ruler.closed_forms import SphericalCavity
from illumgrid.worker.ruler.rest import shade_at_rest, walls_at_rest
from illumgrid.worker.scene import Material
from illumgrid.worker.ruler.shade import ShadeError
from illumgrid.worker.transport import TransportSettings, estimate_radiance
from tests.kit.support import cli

CAVITY = SphericalCavity(subdivisions=4)


def cavity_at_rest(bounces: int, cache_scale: float, samples: int = 512, seed: int = 0):
    """The at-rest indirect light at 64 wall points of the cavity with a uniform cache of
    `cache_scale` times the cavity's own closed-form indirect light."""
    geometry = CAVITY.geometry()
    x, n = CAVITY.wall_samples(64, np.random.default_rng(seed))
    truth = CAVITY.indirect(CAVITY.triangles())
    wall_row = geometry.materials.index("wall")

    def cache(_x, _n, prim):  # the indirect light leaving a wall point, zero off the wall
        on_wall = (prim >= 0) & (geometry.material.take(np.maximum(prim, 0)) == wall_row)
        return np.where(on_wall, cache_scale * truth[:, None], 0.0).astype(np.float32)

    est = estimate_radiance(geometry, x, n, Material(albedo=CAVITY.albedo), samples=samples,
                            rng=np.random.default_rng(seed + 1),
                            settings=TransportSettings(max_bounces=bounces), cache=cache)
    return est, truth


@pytest.mark.parametrize("bounces", [1, 2, 3])
def test_cavity_at_rest_keeps_rho_to_the_k_of_the_caches_error(bounces):
    # Inside a closed diffuse sphere the light after one bounce is uniform, so K bounces then a
    # cache of c times the truth give (1 - rho^K + c rho^K) times the truth, channel by channel.
    rho = np.asarray(CAVITY.albedo)
    for c in (0.0, 1.0, 2.0):
        est, truth = cavity_at_rest(bounces, c)
        expected = truth * (1 - rho ** bounces + c * rho ** bounces)
        mean = est.indirect.mean(axis=0)
        se = np.sqrt(np.mean(est.indirect_stderr ** 2, axis=0) / len(est.indirect))
        assert np.all(np.abs(mean - expected) < 4 * se + 0.005 * truth), (bounces, c, mean, expected, se)


def test_cavity_cache_error_shrinks_with_each_bounce():
    # A cache twice too bright: the error falls as rho^K (red 0.8, green 0.5, blue 0.25).
    errors = []
    for k in (1, 3):
        est, truth = cavity_at_rest(k, 2.0, samples=256)
        errors.append(est.indirect.mean(axis=0) / truth - 1)
    rho = np.asarray(CAVITY.albedo)
    assert np.allclose(errors[0], rho, atol=0.03), errors[0]
    assert np.allclose(errors[1], rho ** 3, atol=0.03), errors[1]




def _ball(n: int = 14) -> np.ndarray:
    """A ball (value 12 - r in voxels: high inside) off the volume's centre, C-order (z, y, x)."""
    z, y, x = np.mgrid[:n, :n, :n].astype(np.float64)
    return (n / 2 - np.sqrt((x - n * 0.45) ** 2 + (y - n * 0.55) ** 2 + (z - n * 0.5) ** 2)).astype(np.float32)


@pytest.fixture(scope="module")
def tiny_bake(tmp_path_factory):
    """A ball baked coarsely (2 paths, an 8-point grid: a poor cache), with its volume file."""
    d = tmp_path_factory.mktemp("rest")
    vol, grid = d / "v.npy", d / "g.exr"
    np.save(vol, _ball())
    r = cli("bake", str(vol), "-o", str(grid), "--samples", "2", "--grid", "8", "--levels", "3",
             "--processes", "1")
    assert r.returncode == 0, r.stderr
    return vol, grid


def test_cli_shade_converged_is_shade_at_rest_with_its_noise(tiny_bake, tmp_path):
    from illumgrid.worker.gridfile import read_grid
    from illumgrid.worker.volume import Volume

    vol, grid = tiny_bake
    outs = {n: tmp_path / f"rest{n}.npz" for n in (16, 64)}
    for n, out in outs.items():
        r = cli("shade", str(grid), str(vol), "--iso", "1.5", "--mode", "converged", "--paths", str(n),
                 "--bounces", "2", "--direct-samples", "1024", "-o", str(out))
        assert r.returncode == 0 and "converged mode" in r.stdout, r.stderr
    volume = Volume(np.load(vol), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    want = shade_at_rest(read_grid(grid), volume, 1.5, paths=64, bounces=2, rng=np.random.default_rng(0),
                         direct_samples=1024)
    with np.load(outs[16]) as a, np.load(outs[64]) as b:
        for name in ("vertices", "radiance", "radiance_indirect", "radiance_stderr"):
            np.testing.assert_array_equal(b[name], getattr(want, name), err_msg=f"the CLI's {name} is not shade_at_rest's")
        # its standard error is the estimate's own (the direct light's, from 1024 light samples, is
        # small beside it): four times the paths, half the error
        # (the variances' mean: a mean of sample variances is unbiased, their ratios are not)
        ratio = np.sqrt(np.mean(a["radiance_stderr"] ** 2) / np.mean(b["radiance_stderr"] ** 2))
    assert 1.6 < ratio < 2.4, ratio


def test_at_rest_shrinks_a_wrong_cache_by_the_bounces_it_traces(tiny_bake):
    # A bake whose cached indirect light is twice too bright: the baked view is +100 % off in its
    # indirect part; at rest with K bounces only the light that survives K albedos (0.75^K, less what
    # leaves the box) still comes from the cache.
    from dataclasses import replace

    from illumgrid.worker.bake import render_level_set
    from illumgrid.worker.gridfile import read_grid
    from illumgrid.worker.ruler.shade import shade_level_set
    from illumgrid.worker.volume import Volume

    vol, grid = tiny_bake
    volume = Volume(np.load(vol), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    gf = read_grid(grid)
    doubled = replace(gf, levels=replace(gf.levels, values=2 * gf.levels.values),
                      walls=replace(gf.walls, indirect=2 * gf.walls.indirect))
    ref = render_level_set(volume, 1.5, samples=64, rng=np.random.default_rng(3))
    rng = np.random.default_rng(4)
    mean = lambda r: float(np.mean(r.radiance_indirect.sum(axis=1)))
    truth = mean(ref)
    baked = mean(shade_level_set(doubled, volume, 1.5, "hybrid", rng=rng, direct_samples=4)) / truth - 1
    bias = {k: mean(shade_at_rest(doubled, volume, 1.5, paths=32, bounces=k, rng=rng, direct_samples=4)) / truth - 1
            for k in (1, 3)}
    honest = mean(shade_at_rest(gf, volume, 1.5, paths=32, bounces=1, rng=rng, direct_samples=4)) / truth - 1
    print(f"\nindirect bias with a doubled cache: baked {baked:+.0%}, at rest K=1 {bias[1]:+.0%}, K=3 {bias[3]:+.0%};"
          f" the true cache at K=1 {honest:+.1%}")
    assert 0.7 < baked < 1.3, baked
    assert bias[1] < 0.8 and bias[3] < 0.5 * bias[1], bias
    assert abs(honest) < 0.1, honest


@pytest.mark.parametrize("args, message", [(["--paths", "0"], "--paths and --bounces"),
                                           (["--bounces", "0"], "--paths and --bounces")])
def test_cli_shade_converged_refuses_no_paths_in_one_line(tiny_bake, tmp_path, args, message):
    vol, grid = tiny_bake
    r = cli("shade", str(grid), str(vol), "--iso", "1.5", "--mode", "converged", *args, "-o", str(tmp_path / "x.npz"))
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_at_rest_with_no_bounce_is_refused_by_name(tiny_bake):
    from illumgrid.worker.volume import Volume

    vol, grid = tiny_bake
    volume = Volume(np.load(vol), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    with pytest.raises(ShadeError, match="at least 1 bounce"):
        shade_at_rest(grid, volume, 1.5, paths=4, bounces=0, rng=np.random.default_rng(0))


def test_walls_at_rest_converge_with_paths(tiny_bake):
    # the standard error falls as 1 / sqrt(paths) and the two estimates agree within it
    from illumgrid.worker.volume import Volume

    vol, grid = tiny_bake
    volume = Volume(np.load(vol), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    a, sa = walls_at_rest(grid, volume, 1.5, paths=16, bounces=2, rng=np.random.default_rng(1))
    b, sb = walls_at_rest(grid, volume, 1.5, paths=64, bounces=2, rng=np.random.default_rng(2))
    ratio = np.sqrt(np.mean(sa ** 2) / np.mean(sb ** 2))
    assert 1.7 < ratio < 2.3, ratio
    # the walls' mean light agrees within its standard error (per vertex, 16 skewed paths are not normal)
    diff = a.mean(axis=0) - b.mean(axis=0)
    se = np.sqrt((sa ** 2).sum(axis=0) + (sb ** 2).sum(axis=0)) / len(a)
    assert np.all(np.abs(diff) < 4 * se), (diff, se)
