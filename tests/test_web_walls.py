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
