"""The Python API: `illumgrid.bake` of an array, a file or a Volume, `.shade`, `.save`,
`illumgrid.open`, and the widget's state."""
from __future__ import annotations

import io

import numpy as np
import pytest
from pydantic import ValidationError

import illumgrid
from illumgrid.worker.demos import make_demo
from illumgrid.worker.formats import VolumeError, write_volume
from illumgrid.worker.ruler.accuracy import luminance
from illumgrid.worker.bake import render_level_set
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.ruler.shade import ShadeError

TINY = {"transport": {"samples": 4}, "grid": {"resolution": 12, "level_resolution": 8},
        "isovalues": {"method": "uniform", "count": 3}, "wall_resolution": 4, "wall_samples": 8}


@pytest.fixture(scope="module")
def demo():
    return make_demo("head", size=24)


@pytest.fixture(scope="module")
def baked(demo):
    return illumgrid.bake(demo.values, spacing=demo.spacing, origin=demo.origin, settings=TINY, processes=1)


def test_bake_of_an_array_keeps_its_placement_and_settings(baked, demo):
    assert baked.volume.shape_xyz == demo.shape_xyz
    np.testing.assert_allclose(baked.grid_file.volume_spacing, demo.spacing, rtol=1e-6)
    np.testing.assert_allclose(baked.grid_file.volume_origin, demo.origin, rtol=1e-6)
    assert len(baked.isovalues) == 3 and np.all(np.diff(baked.isovalues) > 0)
    assert baked.plan.settings.transport.samples == 4 and baked.grid_file.grid.spec.dims_xyz[0] == 12


def test_save_writes_the_grid_file_the_bake_made(baked, tmp_path):
    path = baked.save(tmp_path / "head.exr")
    back = read_grid(path)
    np.testing.assert_array_equal(back.isovalues, baked.isovalues)
    np.testing.assert_array_equal(back.grid.total, baked.grid_file.grid.total)
    assert back.bake_meta["hash"] == baked.plan.hash
    assert back.grid.total[..., :3].max() > 0, "the saved grid holds no light"


def test_shade_returns_the_lit_level_set_and_open_shades_the_same(baked, demo, tmp_path):
    c = float(np.mean(baked.isovalues[:2]))
    r = baked.shade(c, "grid")
    assert r.vertices.shape[1] == 3 and len(r.faces) > 100 and r.radiance.shape == r.vertices.shape
    assert (r.radiance > 0).all(axis=1).mean() > 0.9, "most vertices should be lit"
    lo, hi = baked.volume.bounds()
    assert (r.vertices >= lo - 1e-4).all() and (r.vertices <= hi + 1e-4).all(), "vertices outside the volume"
    # Hybrid: the traced direct light on top of the baked indirect light, nearer the traced
    # reference than the grid's total (54 % and 18 % off when measured, direct 17 %).
    hybrid = baked.shade(c)
    np.testing.assert_allclose(hybrid.radiance, hybrid.radiance_direct + hybrid.radiance_indirect, rtol=1e-5, atol=1e-6)
    ref = render_level_set(baked.volume, c, baked.plan.settings, samples=64, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(ref.vertices, r.vertices)
    rel = lambda x, y: float(np.sqrt(np.mean((luminance(x) - luminance(y)) ** 2) / np.mean(luminance(y) ** 2)))
    grid_err, hybrid_err = rel(r.radiance, ref.radiance), rel(hybrid.radiance, ref.radiance)
    direct_err = rel(hybrid.radiance_direct, ref.radiance_direct)
    assert hybrid_err < 0.3 and hybrid_err < 0.5 * grid_err and direct_err < 0.25, \
        f"off the traced reference: hybrid {hybrid_err:.1%} (its direct part {direct_err:.1%}), grid {grid_err:.1%}"
    # Reopened from the saved file with the bare array: placement from the file, same shading.
    again = illumgrid.open(baked.save(tmp_path / "again.exr"), demo.values)
    np.testing.assert_allclose(again.shade(c, "grid").radiance, r.radiance, rtol=1e-5, atol=1e-6)
    with pytest.raises(ShadeError, match="empty"):
        baked.shade(float(demo.values.max()) + 1.0)


def test_volumes_come_as_arrays_in_either_axis_order_files_and_volumes(demo, tmp_path):
    xyz = demo.values.transpose(2, 1, 0)
    v = illumgrid.as_volume(xyz, spacing=(1, 2, 3), axes="xyz")
    np.testing.assert_array_equal(v.values, demo.values)
    assert v.spacing == (1.0, 2.0, 3.0)
    path = write_volume(demo, tmp_path / "head.nrrd")
    from_file = illumgrid.as_volume(path)
    np.testing.assert_allclose(from_file.spacing, demo.spacing, rtol=1e-6)
    np.testing.assert_array_equal(from_file.values, demo.values)
    assert illumgrid.as_volume(demo, spacing=(2, 2, 2)).spacing == (2.0, 2.0, 2.0)
    with pytest.raises(ValueError, match="axes"):
        illumgrid.as_volume(xyz, axes="yxz")
    with pytest.raises(VolumeError):
        illumgrid.as_volume(np.zeros((4, 4)))


def test_bad_settings_and_a_foreign_volume_are_refused_by_name(baked, demo, tmp_path):
    with pytest.raises(ValidationError, match="samples"):
        illumgrid.bake(demo, settings={"transport": {"samples": "many"}})
    path = baked.save(tmp_path / "head.exr")
    with pytest.raises(illumgrid.BakeMismatchError, match="24, 24, 24"):
        illumgrid.open(path, make_demo("head", size=20))


def test_bake_shows_its_progress_over_the_level_sets(demo, capsys):
    illumgrid.bake(demo, settings=TINY, processes=1, progress=True)
    err = capsys.readouterr().err
    assert "illuminating" in err and "3/3" in err, f"no progress bar on stderr: {err!r}"


def test_the_widget_carries_the_grid_file_and_the_volume(baked):
    w = baked.show(isovalue=float(baked.isovalues[1]), height=320)
    assert w.grid == baked.file_bytes and w.height == 320 and w.isovalue == float(baked.isovalues[1])
    np.testing.assert_array_equal(np.load(io.BytesIO(w.volume)), baked.volume.values)
    assert w._esm.startswith("http://127.0.0.1:") and w._esm.endswith("/web/page/widget.js")
