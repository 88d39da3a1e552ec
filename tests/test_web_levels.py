"""The viewer's hybrid indirect light from the grid file's per-level ambient cubes, in headless Chromium.

A small volume is baked with a `levels` part (`worker.levelcubes`); the page reads back its
indirect term at the vertices of a level set between two baked ones, which must match
`worker.ruler.shade.shade_level_set(..., mode="hybrid")`: the two bracketing levels' cubes, trilinear,
binned by the normal. The same bake written without the part falls back to the grid's indirect.
"""
from __future__ import annotations

import io

import numpy as np
import pytest

from tests.kit.support import TINY_SETTINGS, sphere_values
from tests.kit.servers import FakeJob, FakeService, fake_job
from tests.kit.support import canvas_pixels, open_page
from illumgrid.worker.bake import BakeSettings, write_bake
from illumgrid.worker.driver import bake
from illumgrid.worker.gridfile import read_grid, write_grid
from illumgrid.worker.levelcubes import bracket_levels
from illumgrid.worker.ruler.shade import shade_level_set
from illumgrid.worker.volume import Volume

pytestmark = pytest.mark.browser

SETTINGS = BakeSettings.model_validate({**TINY_SETTINGS, "grid": {"resolution": 8, "level_resolution": 8}})
ISO_LOW = 5.3    # between the baked 4.0 and 6.5
ISO_HIGH = 7.7   # between the baked 6.5 and 9.0
MAX_REL_RMS = 0.01


@pytest.fixture(scope="module")
def baked(browser, tmp_path_factory):
    """Two jobs on one bake: `cubes` with the levels part, `plain` without it; the pages open."""
    # A ball whose value falls outward: the region f > iso is inside, its surface faces the box.
    volume = Volume(12 - sphere_values(16), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    plan, assembled = bake(volume, SETTINGS, processes=1)
    assert assembled.levels is not None and np.all(assembled.levels.samples > 0)
    tmp = tmp_path_factory.mktemp("levels")
    write_bake(tmp / "cubes.exr", volume, plan, assembled)
    write_grid(tmp / "plain.exr", assembled.grid, assembled.walls, dict(assembled.meta),
               isovalues=plan.isovalues, scene_json=plan.scene.to_json(), volume=volume)
    buf = io.BytesIO()
    np.save(buf, volume.values)
    service = FakeService([FakeJob(fake_job(name, isovalues=list(plan.isovalues)),
                                   {"grid.exr": (tmp / f"{name}.exr").read_bytes(), "volume": buf.getvalue()})
                           for name in ("cubes", "plain")])
    pages = {}
    for name in ("cubes", "plain"):
        page, errors = open_page(browser, f"{service.url}/view/{name}?frames=1")
        page.wait_for_selector("body[data-ready='1']", timeout=60_000)
        pages[name] = (page, errors)
    yield {"volume": volume, "files": {n: read_grid(tmp / f"{n}.exr") for n in ("cubes", "plain")}, "pages": pages}
    for page, _ in pages.values():
        page.close()
    service.close()


def reference(baked, name, iso, indirect="auto"):
    """The off-line hybrid shading's vertices, normals and indirect light at isovalue `iso`."""
    r = shade_level_set(baked["files"][name], baked["volume"], iso, mode="hybrid", direct_samples=1,
                        rng=np.random.default_rng(0), indirect=indirect)
    return r.vertices, r.normals, r.radiance_indirect.astype(np.float64)


def page_indirect(page, iso, vertices, normals) -> np.ndarray:
    page.evaluate("(c) => window.illumgrid.setIsovalue(c)", iso)
    got = page.evaluate("([p, n]) => Array.from(window.illumgrid.readIndirectAt(p, n))",
                        [vertices.ravel().tolist(), normals.ravel().tolist()])
    return np.asarray(got, np.float64).reshape(-1, 3)


def relative_rms(got, expected) -> float:
    return float(np.sqrt(np.mean((got - expected) ** 2) / np.mean(expected ** 2)))


@pytest.mark.parametrize("iso", [ISO_LOW, ISO_HIGH])
def test_page_indirect_light_matches_offline_hybrid_shading(baked, iso):
    page, errors = baked["pages"]["cubes"]
    vertices, normals, expected = reference(baked, "cubes", iso)
    got = page_indirect(page, iso, vertices, normals)
    err = relative_rms(got, expected)
    grid_err = relative_rms(got, reference(baked, "cubes", iso, indirect="grid")[2])
    state = page.evaluate("window.illumgrid.state().levels")
    print(f"\nindirect light at {len(vertices)} vertices, iso {iso}: {err:.2e} relative RMS off shade.py's "
          f"(the grid's indirect is {grid_err:.3f} off); bracket {state}")
    assert state["source"] == "levels", f"the page should shade from the level cubes, says {state}"
    lo, hi, t = bracket_levels(baked["files"]["cubes"].isovalues, baked["files"]["cubes"].levels.samples, iso)
    assert (state["lo"], state["hi"]) == (lo, hi) and abs(state["t"] - t) < 1e-9, \
        f"bracket should be {(lo, hi, t)}, page has {state}"
    assert err <= MAX_REL_RMS, f"page's indirect light is {err:.2%} RMS off shade_level_set's"
    assert grid_err > 5 * MAX_REL_RMS, "the cubes should differ from the grid's indirect, or the test shows nothing"
    assert not errors, f"console errors: {errors}"


def test_crossing_a_baked_level_changes_the_bracket_and_the_light(baked):
    page, errors = baked["pages"]["cubes"]
    vertices, normals, _ = reference(baked, "cubes", ISO_LOW)
    low = page_indirect(page, ISO_LOW, vertices, normals)
    before = page.evaluate("window.illumgrid.state().levels")
    same = page_indirect(page, ISO_LOW + 0.4, vertices, normals)  # same bracket: nothing uploaded
    within = page.evaluate("window.illumgrid.state().levels")
    high = page_indirect(page, ISO_HIGH, vertices, normals)
    after = page.evaluate("window.illumgrid.state().levels")
    assert (before["lo"], before["hi"]) == (0, 1) and (after["lo"], after["hi"]) == (1, 2), (before, after)
    assert within["uploads"] == before["uploads"], f"a new isovalue in the same bracket re-uploaded: {before} -> {within}"
    assert after["uploads"] == before["uploads"] + 1, \
        f"moving to the next bracket should upload only the new level (the shared one stays): {before} -> {after}"
    assert relative_rms(same, low) > 1e-3, "t changed inside the bracket: the light should too"
    assert relative_rms(high, low) > 0.02, "the light of another bracket pair should differ"
    assert not errors, f"console errors: {errors}"


def test_drawn_surface_takes_its_indirect_light_from_the_cubes(baked):
    """The same bake, view and light sets with and without the cubes: only the surface differs."""
    shots = {}
    for name in ("cubes", "plain"):
        page, errors = baked["pages"][name]
        page.evaluate("(c) => window.illumgrid.setIsovalue(c)", ISO_LOW)
        centre = page.evaluate("window.illumgrid.project([[7.5, 7.5, 7.5]])[0]")
        shots[name] = canvas_pixels(page).astype(int)
        assert not errors, f"console errors on {name}: {errors}"
    diff = np.abs(shots["cubes"] - shots["plain"]).max(axis=2)
    x, y = (int(round(c)) for c in centre)
    changed = diff > 2
    print(f"\n{changed.sum()} of {changed.size} pixels differ; at the ball's centre by {diff[y, x]}")
    assert diff[y - 2:y + 3, x - 2:x + 3].min() > 2, "the surface's colour should follow the cubes' indirect light"
    assert changed[:, :40].mean() < 0.01 and changed[:, -40:].mean() < 0.01, \
        "the walls (left and right edges) should not change with the surface's indirect light"


def test_file_without_level_cubes_loads_draws_and_uses_the_grid(baked):
    page, errors = baked["pages"]["plain"]
    vertices, normals, expected = reference(baked, "plain", ISO_LOW)
    got = page_indirect(page, ISO_LOW, vertices, normals)
    state = page.evaluate("window.illumgrid.state()")
    assert state["levels"]["source"] == "grid" and not state["levels"]["hasLevels"], state["levels"]
    assert state["triangles"] > 0 and state["framesAveraged"] >= 1, f"the surface should be drawn: {state}"
    err = relative_rms(got, expected)
    assert err <= MAX_REL_RMS, f"without cubes the page's indirect light is {err:.2%} RMS off the grid's"
    assert not errors, f"console errors: {errors}"


@pytest.mark.parametrize("samples, iso", [
    ([5, 0, 3, 2], 1.5), ([5, 0, 3, 2], 2.0), ([5, 0, 3, 2], 0.5), ([5, 0, 3, 2], 9.0),
    ([5, 0, 3, 2], 1.0), ([0, 4, 4, 0], 0.2), ([0, 4, 4, 0], 3.5), ([0, 0, 7, 0], 1.7), ([1, 1, 1, 1], 3.0)])
def test_page_bracket_follows_bracket_levels(baked, samples, iso):
    page, _ = baked["pages"]["plain"]
    isovalues = [1.0, 2.0, 3.0, 4.0]
    got = page.evaluate("""async ([c, s, iso]) => {
      const m = await import('/web/light/indirect.js');
      return m.bracketLevels(Float32Array.from(c), Float32Array.from(s), iso);
    }""", [isovalues, samples, iso])
    lo, hi, t = bracket_levels(np.asarray(isovalues, np.float32), np.asarray(samples), iso)
    assert (got["lo"], got["hi"]) == (lo, hi) and abs(got["t"] - t) < 1e-12, f"expected {(lo, hi, t)}, page {got}"


def test_page_without_any_sampled_level_has_no_bracket(baked):
    page, _ = baked["pages"]["plain"]
    got = page.evaluate("""async () => (await import('/web/light/indirect.js')).bracketLevels([1, 2], [0, 0], 1.5)""")
    assert got is None
