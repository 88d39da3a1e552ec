"""Denoising of the walls' baked colour vectors in the page (web/walls.js), in headless Chromium."""
from __future__ import annotations

import numpy as np
import pytest

from illumgrid.service.testing import FakeService
from tests.support import open_page
from illumgrid.worker.scene import SceneSettings, build_scene, wall_points

pytestmark = pytest.mark.browser


def denoise_in_page(browser, walls):
    with FakeService() as service:  # no jobs: just a page to run in
        page, _ = open_page(browser, service.url + "/view/none")
        got = page.evaluate(DENOISE, walls)
        page.close()
    return {k: np.asarray(v).reshape(-1, walls["n"], 3) for k, v in got.items()}


DENOISE = """async (w) => {
      const m = await import('/web/walls.js');
      const r = m.denoiseWalls({total: Float32Array.from(w.total), indirect: Float32Array.from(w.indirect),
                                indices: Uint32Array.from(w.indices), vertexCount: w.n});
      return {total: Array.from(r.total), indirect: Array.from(r.indirect)};
    }"""


@pytest.fixture(scope="module")
def noisy_walls():
    """Smooth indirect radiance on the box walls plus 20 % noise, a sharp direct edge, 2 levels."""
    scene = build_scene(SceneSettings(), np.zeros(3), np.ones(3) * 10)
    mesh = wall_points(scene, 16)
    rng = np.random.default_rng(4)
    x = mesh.vertices
    clean = 0.2 + 0.05 * np.sin(x / 4) + 0.02 * x[:, 2:3] / 10
    clean = np.stack([clean, 1.3 * clean])
    indirect = clean * (1 + 0.2 * rng.standard_normal(clean.shape))
    direct = np.where(x[:, :1] > 5, 1.0, 0.0) * np.ones(3)
    return {"mesh": mesh, "clean": clean, "indirect": indirect, "total": indirect + direct, "direct": direct}


def test_wall_denoising_reduces_noise_and_keeps_direct_light(browser, noisy_walls):
    w = noisy_walls
    got = denoise_in_page(browser, {
        "total": w["total"].ravel().tolist(), "indirect": w["indirect"].ravel().tolist(),
        "indices": w["mesh"].faces.ravel().tolist(), "n": len(w["mesh"].vertices)})
    rel = lambda a: np.sqrt(np.mean((a - w["clean"]) ** 2) / np.mean(w["clean"] ** 2))
    before, after = rel(w["indirect"]), rel(got["indirect"])
    print(f"\nwall indirect noise {before:.3f} -> {after:.3f}")
    assert after < 0.7 * before, f"one smoothing step should cut 20 % noise by a third: {before:.3f} -> {after:.3f}"
    np.testing.assert_allclose(got["total"] - got["indirect"], w["direct"][None].repeat(2, 0), atol=1e-5,
                               err_msg="the direct part of the walls' total must stay as baked")
    np.testing.assert_allclose(got["indirect"].mean((1, 2)), w["indirect"].mean((1, 2)), rtol=0.02,
                               err_msg="smoothing should keep each level's mean radiance")


def test_wall_denoising_keeps_a_constant_field(browser):
    mesh = wall_points(build_scene(SceneSettings(), np.zeros(3), np.ones(3)), 3)
    n = len(mesh.vertices)
    const = np.full((1, n, 3), 0.37)
    got = denoise_in_page(browser, {
        "total": const.ravel().tolist(), "indirect": const.ravel().tolist(),
        "indices": mesh.faces.ravel().tolist(), "n": n})
    np.testing.assert_allclose(got["indirect"], const, rtol=1e-6)


MIX = """async ([levels, n, isovalues, isos]) => {
      const m = await import('/web/render.js');
      return isos.map((c) => Array.from(m.wallColoursAt(Float32Array.from(levels), n, isovalues, c)));
    }"""


def test_page_mixes_wall_levels_in_value_as_the_shading_code_does(browser):
    """The walls' colours between baked levels: the page's monotone cubic equals
    `worker.shade.wall_colours_at` (what the accuracy figures measure), passes through every baked
    level, stays within the two levels around it, and is clamped outside their range."""
    from illumgrid.worker.shade import wall_colours_at

    rng = np.random.default_rng(7)
    isovalues = np.array([1.3, 12.6, 20.0, 91.6, 102.9, 160.0])
    n = 40
    steps = rng.uniform(-0.2, 1.0, (len(isovalues), n))  # rising mostly, some turning points
    levels = np.cumsum(steps, axis=0).astype(np.float32)
    isos = [0.0, 1.3, 5.0, 12.6, 15.0, 50.0, 91.6, 95.0, 130.0, 160.0, 400.0]
    with FakeService() as service:
        page, _ = open_page(browser, service.url + "/view/none")
        got = np.asarray(page.evaluate(MIX, [levels.ravel().tolist(), n, isovalues.tolist(), isos]))
        page.close()
    want = np.array([wall_colours_at(levels[:, :, None], isovalues, c)[:, 0] for c in isos])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    for c, row in zip(isos, want):
        l = int(np.clip(np.searchsorted(isovalues, c) - 1, 0, len(isovalues) - 2))
        lo, hi = np.minimum(levels[l], levels[l + 1]), np.maximum(levels[l], levels[l + 1])
        assert np.all(row >= lo - 1e-6) and np.all(row <= hi + 1e-6), f"overshoots between levels at {c}"
        if c in isovalues:
            np.testing.assert_allclose(row, levels[list(isovalues).index(c)], atol=1e-6)
    np.testing.assert_allclose(want[0], levels[0], atol=1e-6)  # clamped below and above
    np.testing.assert_allclose(want[-1], levels[-1], atol=1e-6)
    linear = levels[3] + (95.0 - 91.6) / (102.9 - 91.6) * (levels[4] - levels[3])
    assert np.abs(want[7] - linear).max() > 1e-3, "a cubic, not the linear mix"
