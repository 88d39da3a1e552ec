"""The page's at-rest estimator (web/bvh.js, web/rest.js), in headless Chromium."""
from __future__ import annotations

import numpy as np
import pytest

from illumgrid.service.testing import FakeService
from tests.support import open_page

pytestmark = pytest.mark.browser


def brute_force_hits(vertices, faces, origins, dirs):
    """Closest t > 0 and triangle of every ray against every triangle (Moller-Trumbore, float64)."""
    p0, p1, p2 = (vertices[faces[:, k]][None] for k in range(3))
    e1, e2 = p1 - p0, p2 - p0
    d = dirs[:, None]
    s = origins[:, None] - p0
    pv = np.cross(d, e2)
    det = (e1 * pv).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (s * pv).sum(-1) / det
        q = np.cross(s, e1)
        v = (d * q).sum(-1) / det
        t = (e2 * q).sum(-1) / det
    ok = (det != 0) & (u >= 0) & (u <= 1) & (v >= 0) & (u + v <= 1) & (t > 0)
    t = np.where(ok, t, np.inf)
    tri = t.argmin(1)
    return t[np.arange(len(t)), tri], np.where(np.isfinite(t.min(1)), tri, -1)


BVH_HITS = """async ([positions, indices, origins, dirs]) => {
  const m = await import('/web/bvh.js');
  const p = Float32Array.from(positions), idx = Uint32Array.from(indices);
  const flat = m.flattenBvh(p, new Float32Array(p.length), idx);
  const out = [];
  for (let r = 0; r < origins.length / 3; r++) {
    const h = m.closestHit(flat, origins.slice(3 * r, 3 * r + 3), dirs.slice(3 * r, 3 * r + 3));
    out.push(h ? [h.t, h.triangle] : [-1, -1]);
  }
  return {hits: out, depth: flat.depth, nodes: flat.nodeCount};
}"""


def test_bvh_closest_hits_equal_a_brute_force_over_the_triangles(browser):
    """Rays from inside and outside a sphere mesh and a soup of small triangles: the BVH's closest
    hit is the brute force's, triangle and distance."""
    from skimage.measure import marching_cubes

    rng = np.random.default_rng(3)
    g = np.linspace(-1.2, 1.2, 24)
    f = np.sqrt(sum(a ** 2 for a in np.meshgrid(g, g, g, indexing="ij")))
    sphere, faces, _, _ = marching_cubes(f, 1.0, spacing=(g[1] - g[0],) * 3)
    sphere = sphere - 1.2
    centres = rng.uniform(-2, 2, (300, 1, 3))
    soup = (centres + rng.normal(0, 0.15, (300, 3, 3))).reshape(-1, 3)
    vertices = np.concatenate([sphere, soup]).astype(np.float32)
    faces = np.concatenate([faces, len(sphere) + np.arange(len(soup)).reshape(-1, 3)]).astype(np.uint32)
    origins = np.concatenate([rng.uniform(-0.5, 0.5, (150, 3)), rng.uniform(-3, 3, (150, 3))])
    dirs = rng.normal(size=(300, 3))
    with FakeService() as service:
        page, errors = open_page(browser, service.url + "/view/none")
        got = page.evaluate(BVH_HITS, [vertices.ravel().tolist(), faces.ravel().tolist(),
                                       origins.ravel().tolist(), dirs.ravel().tolist()])
        page.close()
    hits = np.asarray(got["hits"])
    t, tri = brute_force_hits(vertices.astype(np.float64), faces.astype(np.int64), origins, dirs)
    print(f"\nBVH: {len(faces)} triangles, {got['nodes']} nodes, depth {got['depth']}; "
          f"{(tri >= 0).sum()} of {len(tri)} rays hit")
    assert (tri >= 0).sum() > 150 and (tri < 0).sum() > 10, "the rays should both hit and miss"
    np.testing.assert_array_equal(hits[:, 1].astype(int), tri, err_msg="the BVH's closest triangle differs")
    hit = tri >= 0
    np.testing.assert_allclose(hits[hit, 0], t[hit], rtol=1e-9, err_msg="the BVH's hit distance differs")
