"""The bake end to end: plan, level sets on processes, cache, grid file, reference render, CLI."""

import numpy as np
import pytest

from illumgrid.worker.bake import (BakeError, BakeSettings, LevelResult, assemble, illuminate_level, plan_bake,
                                   render_level_set, write_bake)
from illumgrid.worker.driver import bake
from illumgrid.worker.ruler.accuracy import luminance
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.ruler.shade import shade_level_set
from illumgrid.worker.volume import Volume
from tests.kit.support import cli


def two_blobs(n=20):
    """Two Gaussian blobs of different height: level sets with one or two components."""
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(np.float32) / (n - 1)
    a = np.exp(-((x - 0.35) ** 2 + (y - 0.5) ** 2 + (z - 0.45) ** 2) / 0.03)
    b = 0.6 * np.exp(-((x - 0.7) ** 2 + (y - 0.5) ** 2 + (z - 0.45) ** 2) / 0.02)
    return Volume(a + b, spacing=(2.0, 2.0, 2.0), origin=(-10.0, 5.0, 0.0))


SMALL = BakeSettings.model_validate({
    "transport": {"samples": 4},
    "grid": {"resolution": 12},
    "isovalues": {"method": "uniform", "count": 4},
    "wall_resolution": 4,
    "wall_samples": 8,
    "wall_smoothing": 1.0,  # one cell of four: the default's 1.5 cells of 32 would blur a wall this coarse away
})


@pytest.fixture(scope="module")
def baked():
    volume = two_blobs()
    plan, assembled = bake(volume, SMALL, processes=1)
    return volume, plan, assembled


def test_bake_grid_covers_the_volume_box_and_holds_the_samples_radiance(baked):
    """The grid spans the volume's box; 4 uniform isovalues are 4 equal steps inside the values'
    range; every cell's radiance is a convex mix of the level sets' samples (within their range
    per channel, indirect never above total), and the brightest cell reaches most of the way to
    the brightest sample."""
    volume, plan, assembled = baked
    lo, hi = volume.bounds()
    spec = assembled.grid.spec
    np.testing.assert_allclose(spec.origin, lo, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(spec.origin) + (np.asarray(spec.dims_xyz) - 1) * spec.spacing, hi,
                               rtol=1e-6)
    iso = np.asarray(plan.isovalues)
    assert len(iso) == 4, f"4 uniform isovalues were asked for, the plan has {len(iso)}"
    np.testing.assert_allclose(np.diff(iso), np.diff(iso).mean(), rtol=1e-6, err_msg="uniform steps in value")
    assert volume.values.min() < iso[0] and iso[-1] < volume.values.max(), f"{iso} outside the volume's values"
    results = [illuminate_level(volume, plan, k) for k in range(len(iso))]
    samples = np.concatenate([r.total for r in results])
    total = assembled.grid.total[..., :3]
    indirect = assembled.grid.indirect[..., :3]
    assert np.isfinite(total).all(), "the grid holds non-finite radiance"
    assert (total >= 0).all() and (total <= samples.max(axis=0) + 1e-4).all(), \
        f"the grid's radiance {total.reshape(-1, 3).max(0)} leaves the samples' range {samples.max(0)}"
    assert (total.reshape(-1, 3).max(0) >= 0.5 * samples.max(axis=0)).all(), \
        f"the grid's brightest cell {total.reshape(-1, 3).max(0)} is far below the brightest sample {samples.max(0)}"
    assert (indirect <= total + 1e-4).all(), "indirect light exceeds the total somewhere"
    assert assembled.walls.total.shape == (len(iso), assembled.walls.vertices.shape[0], 3)


def test_bake_is_reproducible_on_two_processes_and_resumes_from_its_cache(baked, tmp_path):
    volume, plan, assembled = baked
    seen = []
    plan2, again = bake(volume, SMALL, processes=2, cache_dir=tmp_path,
                        progress=lambda d, t: seen.append((d, t)))
    assert plan2.hash == plan.hash
    np.testing.assert_array_equal(again.grid.total, assembled.grid.total)
    assert seen[-1] == (len(plan.isovalues), len(plan.isovalues))
    cached = sorted((tmp_path / plan.light_hash).glob("level_*.npz"))
    assert len(cached) == len(plan.isovalues)
    # The per-level cubes' resolution only changes the assembly: the level results stay valid.
    other = plan_bake(volume, BakeSettings.model_validate({**SMALL.model_dump(), "grid": {
        **SMALL.grid.model_dump(), "level_resolution": SMALL.grid.level_resolution + 1}}))
    assert other.hash != plan.hash and other.light_hash == plan.light_hash
    smoother = plan_bake(volume, SMALL.model_copy(update={"wall_smoothing": 2.0}))
    assert smoother.hash != plan.hash and smoother.light_hash == plan.light_hash, "the walls' smoothing is assembly"
    # A cached level set is reused, not recomputed: poison one and see it come back.
    r = LevelResult.load(cached[0])
    poisoned = LevelResult(**{**r.__dict__, "indirect": r.indirect + 7.0})
    poisoned.save(cached[0])
    _, resumed = bake(volume, SMALL, processes=1, cache_dir=tmp_path)
    assert resumed.grid.indirect[..., :3].max() > assembled.grid.indirect[..., :3].max() + 1.0


def test_the_queue_tasks_make_the_bake_drivers_grid_with_its_error_estimate(baked, tmp_path):
    """One bake driver: the service's tasks (each level set, then the assemble task, one claim
    at a time) give the grid file that `worker.driver.bake` (the command line's, the Python
    API's, Dask's) writes for the same plan, its error estimate included."""
    from illumgrid.service.records import ASSEMBLE, JobFiles
    from illumgrid.service.tasks import compute_task
    from illumgrid.worker.formats import save_normalised

    volume, plan, assembled = baked
    files = JobFiles(tmp_path / "job")
    files.root.mkdir()
    save_normalised(volume, files.volume_npy)
    for k in [*range(len(plan.isovalues)), ASSEMBLE]:
        compute_task(files, volume, plan, k)
    write_bake(tmp_path / "driver.exr", volume, plan, assembled)
    queued, driven = read_grid(files.grid_exr), read_grid(tmp_path / "driver.exr")
    assert assembled.meta["error_estimate"] is not None and driven.error_overall is not None
    np.testing.assert_array_equal(queued.error_per_level, driven.error_per_level)
    assert queued.error_overall == driven.error_overall
    for name in ("total", "indirect"):
        np.testing.assert_array_equal(getattr(queued.grid, name), getattr(driven.grid, name), err_msg=name)
    np.testing.assert_array_equal(queued.walls.total, driven.walls.total)


def test_walls_smooth_only_their_indirect_light(baked):
    volume, plan, assembled = baked
    raw = assemble(volume, plan_bake(volume, SMALL.model_copy(update={"wall_smoothing": 0.0})),
                   [illuminate_level(volume, plan, k) for k in range(len(plan.isovalues))])
    w, w0 = assembled.walls, raw.walls
    assert not np.allclose(w.indirect, w0.indirect), "wall_smoothing 1 changed nothing"
    # the direct light keeps its shadows: total - indirect is the same with and without smoothing
    np.testing.assert_allclose(w.total - w.indirect, w0.total - w0.indirect, atol=1e-5)
    # the smoothing spreads noise, it does not add or remove light on a wall (up to its edges)
    assert abs(w.indirect.mean() / w0.indirect.mean() - 1) < 0.05


def test_a_range_without_level_sets_is_refused_by_name():
    settings = SMALL.model_copy(update={"isovalues": SMALL.isovalues.model_copy(update={"range": (5.0, 6.0)})})
    with pytest.raises(BakeError, match="nothing to bake"):
        plan_bake(two_blobs(), settings)


def test_a_different_seed_or_setting_names_a_different_bake(baked):
    volume, plan, _ = baked
    other = plan_bake(volume, SMALL.model_copy(update={"seed": 1}))
    assert other.hash != plan.hash
    assert plan_bake(volume, SMALL).hash == plan.hash


def test_grid_file_round_trips_the_bake(baked, tmp_path):
    volume, plan, assembled = baked
    path = tmp_path / "grid.exr"
    write_bake(path, volume, plan, assembled)
    f = read_grid(path)
    np.testing.assert_allclose(f.isovalues, plan.isovalues, rtol=1e-6)
    np.testing.assert_allclose(f.grid.total, assembled.grid.total, rtol=2e-3, atol=1e-3)
    assert f.bake_meta["hash"] == plan.hash
    assert tuple(f.volume_dims) == volume.shape_xyz
    assert '"light"' in f.scene_json


def test_render_level_set_reports_every_vertex_with_its_error():
    """Every vertex with direct + indirect = total, and a standard error that is what it says: two
    renders of other seeds differ by it (their z-scores' RMS near 1), more paths shrink it as
    1 / sqrt(paths)."""
    volume = two_blobs(16)
    r = render_level_set(volume, 0.5, SMALL, samples=8, rng=np.random.default_rng(3))
    n = len(r.vertices)
    for name in ("normals", "radiance", "radiance_direct", "radiance_indirect", "radiance_stderr"):
        assert getattr(r, name).shape == (n, 3), name
    np.testing.assert_allclose(r.radiance, r.radiance_direct + r.radiance_indirect, rtol=1e-5, atol=1e-6)
    other = render_level_set(volume, 0.5, SMALL, samples=32, rng=np.random.default_rng(4))
    np.testing.assert_array_equal(other.vertices, r.vertices)
    lit = (r.radiance_stderr > 0) & (other.radiance_stderr > 0)
    z = (r.radiance - other.radiance)[lit] / np.hypot(r.radiance_stderr, other.radiance_stderr)[lit]
    rms = float(np.sqrt(np.mean(z ** 2)))
    assert lit.mean() > 0.5 and 0.7 <= rms <= 1.4, f"z-scores' RMS {rms:.2f} over {lit.mean():.0%} of the vertices"
    shrink = float(np.median(other.radiance_stderr[lit] / r.radiance_stderr[lit]))
    print(f"\nrender_level_set: z-scores' RMS {rms:.2f}, standard error x{shrink:.2f} with 4x the paths")
    assert 0.35 <= shrink <= 0.65, f"4x the paths should halve the standard error, it shrinks by {shrink:.2f}"
    assert render_level_set(volume, 5.0, SMALL, samples=2) is None




def test_cli_bakes_a_volume_file(tmp_path):
    vol = tmp_path / "v.npy"
    np.save(vol, two_blobs(14).values)
    out = tmp_path / "g.exr"
    r = cli("bake", str(vol), "-o", str(out), "--samples", "2", "--grid", "8", "--max-levels", "3",
             "--processes", "1")
    assert r.returncode == 0, r.stderr
    assert read_grid(out).grid.spec.dims_xyz[0] == 8


@pytest.mark.parametrize("args, message", [
    (["bake", "/nonexistent.npy", "-o", "x.exr"], "no such volume file"),
    (["bake", "{vol}", "-o", "x.exr", "--samples", "0"], "transport.samples"),
    (["bake", "{vol}", "-o", "x.exr", "--shape", "1,2"], "three comma-separated"),
    (["demo-volume", "teapot", "-o", "x.npy"], "unknown demo"),
])
def test_cli_reports_bad_input_in_one_line(tmp_path, args, message):
    vol = tmp_path / "v.npy"
    np.save(vol, two_blobs(8).values)
    r = cli(*[a.format(vol=vol) for a in args])
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert message in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_cli_shade_writes_what_the_viewer_shows_with_the_reference_arrays(tmp_path):
    vol = tmp_path / "v.npy"
    np.save(vol, two_blobs(14).values)
    grid = tmp_path / "g.exr"
    assert cli("bake", str(vol), "-o", str(grid), "--samples", "2", "--grid", "8", "--levels", "3",
                "--processes", "1").returncode == 0
    ref, shaded = tmp_path / "ref.npz", tmp_path / "shade.npz"
    assert cli("render-levelset", str(vol), "--iso", "0.5", "--paths", "16", "-o", str(ref)).returncode == 0
    r = cli("shade", str(grid), str(vol), "--iso", "0.5", "--mode", "hybrid", "-o", str(shaded))
    assert r.returncode == 0, r.stderr
    volume = Volume(np.load(vol), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    want = shade_level_set(read_grid(grid), volume, 0.5, "hybrid", rng=np.random.default_rng(0))
    with np.load(ref) as a, np.load(shaded) as b:
        assert set(a.files) == set(b.files)
        np.testing.assert_allclose(a["vertices"], b["vertices"])
        for name in ("vertices", "normals", "radiance", "radiance_direct", "radiance_indirect"):
            np.testing.assert_array_equal(b[name], getattr(want, name),
                                          err_msg=f"the CLI's {name} is not shade_level_set's")
        Y, Yref = luminance(b["radiance"]), luminance(a["radiance"])
        err = float(np.sqrt(np.mean((Y - Yref) ** 2) / np.mean(Yref ** 2)))
        print(f"\nshade --mode hybrid: {err:.1%} relative RMS of luminance off render-levelset")
        assert err < 0.2, f"what the viewer shows is {err:.1%} off the traced reference"
    bad = cli("shade", str(tmp_path / "missing.exr"), str(vol), "--iso", "0.5", "-o", str(shaded))
    assert bad.returncode == 2 and "no such grid file" in bad.stderr
