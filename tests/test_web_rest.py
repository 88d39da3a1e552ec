"""The page's at-rest estimator (web/light/bvh.js, web/light/rest.js), in headless Chromium."""
from __future__ import annotations

import io
import json
from dataclasses import replace

import numpy as np
import pytest

from tests.kit.servers import FakeJob, FakeService, fake_job
from illumgrid.worker.bake import BakeSettings, write_bake
from illumgrid.worker.driver import bake
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.volume import Volume
from tests.kit.support import TINY_SETTINGS, converged_frame, open_page, serve_bake, sphere_values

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
  const m = await import('/web/light/bvh.js');
  const p = Float32Array.from(positions), idx = Uint32Array.from(indices);
  const flat = m.flattenBvh(p, new Float32Array(p.length), idx);
  const out = [];
  for (let r = 0; r < origins.length / 3; r++) {
    const h = m.closestHit(flat, origins.slice(3 * r, 3 * r + 3), dirs.slice(3 * r, 3 * r + 3));
    out.push(h ? [h.t, h.triangle] : [-1, -1]);
  }
  return {hits: out, depth: flat.depth, nodes: flat.nodeCount};
}"""


GPU_HITS = """async ([positions, indices, origins, dirs]) => {
  const { flattenBvh, TEXTURE_WIDTH } = await import('/web/light/bvh.js');
  const { TRACE_GLSL } = await import('/web/light/trace.glsl.js');
  const { compile } = await import('/web/gl/programs.js');
  const { QUAD_VS } = await import('/web/light/passes.glsl.js');
  const gl = document.createElement('canvas').getContext('webgl2');
  gl.getExtension('EXT_color_buffer_float');
  const p = Float32Array.from(positions);
  const flat = flattenBvh(p, new Float32Array(p.length), Uint32Array.from(indices));
  const n = origins.length / 3;
  const texture = (width, height, data) => {
    const t = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, t);
    gl.texStorage2D(gl.TEXTURE_2D, 1, gl.RGBA32F, width, height);
    if (data) gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, width, height, gl.RGBA, gl.FLOAT, data);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);  // float: unfiltered
    return t;
  };
  const rays = (xyz) => { const a = new Float32Array(4 * n); for (let i = 0; i < n; i++) a.set(xyz.slice(3 * i, 3 * i + 3), 4 * i); return a; };
  const prog = compile(gl, QUAD_VS, `#version 300 es
precision highp float;
precision highp int;
precision highp sampler2D;
${TRACE_GLSL}
uniform sampler2D uOrigins, uDirs;
out vec4 outHit;
void main() {
  ivec2 px = ivec2(gl_FragCoord.xy);
  Hit h = meshHit(texelFetch(uOrigins, px, 0).xyz, texelFetch(uDirs, px, 0).xyz, 3.4e38, false);
  outHit = vec4(h.t, float(h.tri), h.u, h.v);
}`);
  const units = [texture(TEXTURE_WIDTH, flat.nodes.height, flat.nodes.data), texture(TEXTURE_WIDTH, flat.corners.height, flat.corners.data),
                 texture(n, 1, rays(origins)), texture(n, 1, rays(dirs))];
  const target = texture(n, 1);
  gl.useProgram(prog.program);
  ['uNodes', 'uCorners', 'uOrigins', 'uDirs'].forEach((name, i) => {
    gl.activeTexture(gl.TEXTURE0 + i);
    gl.bindTexture(gl.TEXTURE_2D, units[i]);
    gl.uniform1i(prog.u[name], i);
  });
  gl.uniform1i(prog.u.uTriangles, flat.triangleCount);
  gl.uniform1i(prog.u.uNodeCount, flat.nodeCount);
  const fbo = gl.createFramebuffer();
  gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
  gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, target, 0);
  gl.viewport(0, 0, n, 1);
  gl.bindVertexArray(gl.createVertexArray());
  gl.drawArrays(gl.TRIANGLES, 0, 3);
  const out = new Float32Array(4 * n);
  gl.readPixels(0, 0, n, 1, gl.RGBA, gl.FLOAT, out);
  const hits = [];
  for (let i = 0; i < n; i++) hits.push(out[4 * i + 1] >= 0 ? [out[4 * i], flat.order[out[4 * i + 1]]] : [-1, -1]);
  return hits;
}"""


def ray_scene():
    """A sphere mesh and a soup of small triangles, rays from inside the sphere and around it."""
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
    return vertices, faces, origins, rng.normal(size=(300, 3))


def test_bvh_closest_hits_equal_a_brute_force_over_the_triangles(browser):
    """Rays from inside and outside a sphere mesh and a soup of small triangles: the BVH's closest
    hit is the brute force's, triangle and distance, walked in JavaScript and in the tracer's GLSL
    (float32 there: distances within 1e-5)."""
    vertices, faces, origins, dirs = ray_scene()
    args = [vertices.ravel().tolist(), faces.ravel().tolist(), origins.ravel().tolist(), dirs.ravel().tolist()]
    with FakeService() as service:
        page, errors = open_page(browser, service.url + "/view/none")
        got = page.evaluate(BVH_HITS, args)
        gpu = np.asarray(page.evaluate(GPU_HITS, args))
        page.close()
    hits = np.asarray(got["hits"])
    t, tri = brute_force_hits(vertices.astype(np.float64), faces.astype(np.int64), origins, dirs)
    print(f"\nBVH: {len(faces)} triangles, {got['nodes']} nodes, depth {got['depth']}; "
          f"{(tri >= 0).sum()} of {len(tri)} rays hit")
    assert (tri >= 0).sum() > 150 and (tri < 0).sum() > 10, "the rays should both hit and miss"
    np.testing.assert_array_equal(hits[:, 1].astype(int), tri, err_msg="the BVH's closest triangle differs")
    hit = tri >= 0
    np.testing.assert_allclose(hits[hit, 0], t[hit], rtol=1e-9, err_msg="the BVH's hit distance differs")
    np.testing.assert_array_equal(gpu[:, 1].astype(int), tri, err_msg="the shader's closest triangle differs")
    np.testing.assert_allclose(gpu[hit, 0], t[hit], rtol=1e-5, err_msg="the shader's hit distance differs")


# --- the page at rest against the Python twin (worker/ruler/rest.py) --------------------------------

REST_SETTINGS = {**TINY_SETTINGS, "grid": {"resolution": 8, "level_resolution": 8}, "wall_resolution": 4}
ISO = 5.3          # between the baked 4.0 and 6.5
PASSES = 48        # paths per start in the page
PY_PATHS = 256     # paths per vertex in the Python twin
DIRECT_SAMPLES = 4096


@pytest.fixture(scope="module")
def rest_page(browser, tmp_path_factory):
    """A tiny bake of a ball (cubes and walls as the cache) and the page on it, resting at ISO
    until PASSES paths per start are in."""
    volume = Volume(12 - sphere_values(16), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    plan, assembled = bake(volume, BakeSettings.model_validate(REST_SETTINGS), processes=1)
    tmp = tmp_path_factory.mktemp("rest")
    write_bake(tmp / "grid.exr", volume, plan, assembled)
    buf = io.BytesIO()
    np.save(buf, volume.values)
    service = FakeService([FakeJob(fake_job("ball", isovalues=list(plan.isovalues)),
                                   {"grid.exr": (tmp / "grid.exr").read_bytes(), "volume": buf.getvalue()})])
    page, errors = open_page(browser, f"{service.url}/view/ball?frames=1&workers=1&paths={PASSES}")
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    page.evaluate(f"window.illumgrid.setIsovalue({ISO})")
    page.wait_for_function(f"window.illumgrid.state().rest?.passes >= {PASSES}", timeout=240_000, polling=500)
    rest = page.evaluate("window.illumgrid.readRest()")
    state = page.evaluate("window.illumgrid.state().rest")
    print(f"\nat rest: {state['starts']} starts, {state['triangles']} triangles, a pass {state['passMs']:.0f} ms")
    yield {"volume": volume, "grid": read_grid(tmp / "grid.exr"), "page": page, "errors": errors, "rest": rest,
           "url": f"{service.url}/view/ball"}
    page.close()
    service.close()


def agreement(page_mean, page_se, py_mean, py_se):
    """The mean relative difference of luminance over starts with its standard error, and the
    mean and spread of the per-start z = (page - python) / combined standard error. Two runs of
    the twin give z a mean near -0.15 here, not 0: a start's mean and its standard error rise
    together when a rare bright path comes in (the estimate is skewed)."""
    lum = lambda a: a @ np.array([0.2126, 0.7152, 0.0722])
    se = lambda s: s @ np.array([0.2126, 0.7152, 0.0722])  # the channels share their paths: their noise adds
    d, s = lum(page_mean) - lum(py_mean), np.sqrt(se(page_se) ** 2 + se(py_se) ** 2)
    scale = lum(py_mean).mean()
    z = d[s > 0] / s[s > 0]
    return d.mean() / scale, np.sqrt((s ** 2).sum()) / len(s) / scale, z.mean(), z.std()


def matched(page_positions, points):
    """Index into `points` of every page start (by position), asserting they coincide."""
    from scipy.spatial import cKDTree

    dist, index = cKDTree(points).query(page_positions)
    assert dist.max() < 1e-3, f"page starts {dist.max():.2g} away from the twin's vertices"
    return index


def test_page_at_rest_converges_to_the_python_estimator_on_the_object(rest_page):
    from illumgrid.worker.ruler.rest import shade_at_rest

    rest = rest_page["rest"]
    assert rest["passes"] >= PASSES and rest["bounces"] == 3
    obj = {k: np.asarray(v, np.float64).reshape(-1, 3) for k, v in rest["object"].items()}
    # Its standard error holds the direct term's too: enough light samples make that negligible.
    twin = shade_at_rest(rest_page["grid"], rest_page["volume"], ISO, paths=PY_PATHS, bounces=3,
                         rng=np.random.default_rng(11), direct_samples=DIRECT_SAMPLES)
    i = matched(obj["positions"], twin.vertices)
    rel, rel_se, z_mean, z_std = agreement(obj["mean"], obj["stderr"], twin.radiance_indirect[i], twin.radiance_stderr[i])
    # The same twin with the cache dropped (the baked light zero): the test must see the difference.
    gf = rest_page["grid"]
    no_cache = replace(gf, levels=replace(gf.levels, values=np.zeros_like(gf.levels.values)),
                       walls=replace(gf.walls, indirect=np.zeros_like(gf.walls.indirect)))
    dropped = shade_at_rest(no_cache, rest_page["volume"], ISO, paths=PY_PATHS, bounces=3, rng=np.random.default_rng(12),
                            direct_samples=DIRECT_SAMPLES)
    rel_d, _, z_d, _ = agreement(obj["mean"], obj["stderr"], dropped.radiance_indirect[i], dropped.radiance_stderr[i])
    # ... and with one bounce where the page makes three (this tiny bake's cache errs by a fifth).
    one = shade_at_rest(gf, rest_page["volume"], ISO, paths=PY_PATHS, bounces=1, rng=np.random.default_rng(14),
                        direct_samples=DIRECT_SAMPLES)
    rel_1, _, _, _ = agreement(obj["mean"], obj["stderr"], one.radiance_indirect[i], one.radiance_stderr[i])
    print(f"\nobject, {len(i)} vertices, {rest['passes']} page passes, {PY_PATHS} twin paths: mean relative "
          f"difference {rel:+.4f} +- {rel_se:.4f}, z mean {z_mean:+.3f} std {z_std:.3f}; "
          f"against the twin without its cache {rel_d:+.4f}, z mean {z_d:+.3f}; against K = 1 {rel_1:+.4f}")
    assert len(i) > 200
    assert abs(rel) <= 4 * rel_se + 0.005, f"page and twin differ by {rel:+.2%} (noise {rel_se:.2%})"
    # A start's standard error from 48 paths is itself noisy and rises with a rare bright path: z
    # leans below 0 (-0.30 here after 48 passes, -0.13 after 96).
    assert abs(z_mean) <= 0.45 and 0.75 <= z_std <= 1.3, f"z mean {z_mean:+.3f}, std {z_std:.3f}: off the noise"
    assert abs(rel_d) > 4 * rel_se + 0.005, "dropping the cache should be seen by this comparison"
    assert abs(rel_1) > 4 * rel_se + 0.005, "a twin of another K should be seen by this comparison"
    assert not rest_page["errors"], rest_page["errors"]


def test_page_at_rest_converges_to_the_python_estimator_on_the_walls(rest_page):
    """A wall start traces WALL_PATHS_PER_PASS (16) paths a pass: the twin runs twice as many paths
    per wall vertex as the page has traced, and the bound sees a twin without its cache."""
    from illumgrid.worker.ruler.rest import walls_at_rest
    from illumgrid.worker.scene import Scene, wall_points

    rest = rest_page["rest"]
    assert rest["wallPaths"] == 16 * rest["passes"], f"{rest['wallPaths']} wall paths in {rest['passes']} passes"
    walls = {k: np.asarray(v, np.float64).reshape(-1, 3) for k, v in rest["walls"].items()}
    gf = rest_page["grid"]
    mesh = wall_points(Scene.from_json(gf.scene_json), REST_SETTINGS["wall_resolution"])
    twin_paths = 2 * rest["wallPaths"]  # the twin's noise a third of the sum's, not a half
    mean, se = walls_at_rest(gf, rest_page["volume"], ISO, paths=twin_paths, bounces=3,
                             rng=np.random.default_rng(13))
    i = matched(walls["positions"], mesh.points)
    assert len(np.unique(i)) == len(mesh.points), "every wall vertex should be a start"
    rel, rel_se, z_mean, z_std = agreement(walls["mean"], walls["stderr"], mean[i], se[i])
    # The twin with the cache dropped (-12 % here; K = 1 gives -5 %, too near this bound to be seen).
    no_cache = replace(gf, levels=replace(gf.levels, values=np.zeros_like(gf.levels.values)),
                       walls=replace(gf.walls, indirect=np.zeros_like(gf.walls.indirect)))
    dropped, dropped_se = walls_at_rest(no_cache, rest_page["volume"], ISO, paths=twin_paths, bounces=3,
                                        rng=np.random.default_rng(15))
    rel_d, _, _, _ = agreement(walls["mean"], walls["stderr"], dropped[i], dropped_se[i])
    print(f"\nwalls, {len(i)} vertices, {rest['wallPaths']} paths each ({twin_paths} in the twin): mean relative difference {rel:+.4f} "
          f"+- {rel_se:.4f}, z mean {z_mean:+.3f} std {z_std:.3f}; against the twin without its cache {rel_d:+.4f}")
    assert abs(rel) <= 4 * rel_se + 0.005, f"page and twin differ by {rel:+.2%} on the walls (noise {rel_se:.2%})"
    assert abs(z_mean) <= 0.35 and 0.6 <= z_std <= 1.5, f"z mean {z_mean:+.3f}, std {z_std:.3f}: off the noise"
    assert abs(rel_d) > 4 * rel_se + 0.005, "dropping the cache should be seen on the walls"


def test_rest_estimate_survives_an_orbit_and_restarts_on_a_new_isovalue(rest_page):
    page = rest_page["page"]
    before = page.evaluate("window.illumgrid.state().rest.passes")
    page.evaluate("window.illumgrid.setCamera({azimuth: 0.7, elevation: 0.3})")
    after_orbit = page.evaluate("window.illumgrid.state().rest.passes")
    assert after_orbit >= before, f"an orbit dropped the estimate: {before} passes, then {after_orbit}"
    page.evaluate("window.illumgrid.setIsovalue(6.0)")
    assert page.evaluate("window.illumgrid.state().rest.passes") < before, "a new isovalue should start anew"
    page.wait_for_function("window.illumgrid.state().rest?.passes >= 2", timeout=60_000, polling=200)
    rest = page.evaluate("window.illumgrid.readRest()")
    assert rest["passes"] >= 2 and len(rest["object"]["mean"]) > 0


def test_rest_traces_a_surface_made_on_the_gpu(browser, rest_page):
    """Where the GPU makes the triangles from cut cells (a triangle list), every corner is a start
    and the estimate is the CPU mesh's: the object's mean within its noise of the resting page's."""
    page, errors = open_page(browser, rest_page["url"] + "?frames=1&workers=1&paths=2&vertices=cells")
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    page.evaluate(f"window.illumgrid.setIsovalue({ISO})")
    page.wait_for_function("window.illumgrid.state().rest?.passes >= 2", timeout=240_000, polling=500)
    state = page.evaluate("window.illumgrid.state()")
    rest = page.evaluate("window.illumgrid.readRest()")
    page.close()
    assert state["vertices"] == "cells"
    assert state["rest"]["starts"]["object"] == 3 * state["triangles"], "every corner of the list is a start"
    lum = lambda a: (np.asarray(a).reshape(-1, 3) @ np.array([0.2126, 0.7152, 0.0722]))
    gpu, cpu = lum(rest["object"]["mean"]), lum(rest_page["rest"]["object"]["mean"])
    noise = lambda est: np.sqrt((lum(est["object"]["stderr"]) ** 2).sum()) / len(lum(est["object"]["stderr"]))
    se = np.hypot(noise(rest), noise(rest_page["rest"]))  # both pages' noise: each has traced few passes
    print(f"\nlist of {len(gpu)} corners after {state['rest']['passes']} passes: mean luminance {gpu.mean():.4f} +- {se:.4f}, "
          f"the CPU mesh's {cpu.mean():.4f}")
    assert np.isfinite(gpu).all()
    assert abs(gpu.mean() - cpu.mean()) <= 4 * se + 0.01 * cpu.mean(), "the list's estimate should be the mesh's"
    assert not errors, errors


# --- when the estimate is shown, where it is on, and the object's side ------------------------

SMALL_VIEW = (240, 180)


def test_rest_estimate_is_shown_only_from_its_threshold_pass(browser, rest_page):
    """Before ?restShownFrom passes (default 64) the surfaces keep the baked indirect light: the
    frame is the baked page's, pixel for pixel; from then on it is the estimate's. Without ?paths
    a renderer that rasterises on the CPU traces nothing (the baked page here)."""
    baked_page, baked_errors = open_page(browser, rest_page["url"] + "?frames=1&workers=1", viewport=SMALL_VIEW)
    baked_frame = converged_frame(baked_page, ISO, "hybrid")
    baked_state = baked_page.evaluate("window.illumgrid.state()")
    baked_page.close()
    assert baked_state["softwareGpu"] and baked_state["rest"] is None, "SwiftShader without ?paths: no paths"

    page, errors = open_page(browser, rest_page["url"] + "?frames=1&workers=1&paths=12&restShownFrom=8",
                             viewport=SMALL_VIEW)
    converged_frame(page, ISO, "hybrid")
    page.wait_for_function("window.illumgrid.state().rest?.passes >= 1", timeout=120_000, polling=100)
    # The frame and the state read in one task of the page: no pass comes between them.
    read = """async () => { await window.illumgrid.converged();
      return {rest: window.illumgrid.state().rest, frame: window.illumgrid.readFrame()}; }"""
    before = page.evaluate(read)
    page.wait_for_function("window.illumgrid.state().rest?.shownPasses >= 8", timeout=240_000, polling=200)
    after = page.evaluate(read)
    page.close()
    rgb = lambda f: np.asarray(f["rgb"], np.float64).reshape(f["height"], f["width"], 3)
    baked = rgb(baked_frame)
    scale = baked.mean()
    diff_before = np.abs(rgb(before["frame"]) - baked).mean() / scale
    diff_after = np.abs(rgb(after["frame"]) - baked).mean() / scale
    print(f"\nframe against the baked page's: {diff_before:.2e} after {before['rest']['passes']} passes "
          f"(shown {before['rest']['shownPasses']}), {diff_after:.2e} after {after['rest']['shownPasses']} shown")
    assert before["rest"]["shownFrom"] == 8 and 1 <= before["rest"]["passes"] < 8
    assert before["rest"]["shownPasses"] == 0, "nothing should be shown before the threshold"
    assert diff_before <= 1e-4, f"before the threshold the frame should be the baked one (differs {diff_before:.2e})"
    assert after["rest"]["shownPasses"] >= 8
    assert diff_after > 3e-3 and diff_after > 30 * diff_before, f"the estimate should be shown ({diff_after:.2e})"
    assert not errors and not baked_errors, errors + baked_errors


def test_rest_paths_default_on_a_gpu_and_off_on_a_cpu_rasteriser(browser):
    """restPathsFor: 1024 paths per vertex on a GPU, none on SwiftShader or llvmpipe unless asked,
    ?paths=0 off anywhere, ?paths=N as asked."""
    with FakeService() as service:
        page, errors = open_page(browser, service.url + "/view/none")
        got = page.evaluate("""async () => {
          const { restPathsFor, DEFAULT_REST_PATHS, MIN_SHOWN_PASSES, WALL_PATHS_PER_PASS } = await import('/web/light/rest.js');
          const cases = [[null, false], [null, true], [0, false], [0, true], [96, true], [96, false], [NaN, false], [NaN, true]];
          return { got: cases.map(([a, s]) => restPathsFor(a, s)), constants: [DEFAULT_REST_PATHS, MIN_SHOWN_PASSES, WALL_PATHS_PER_PASS] };
        }""")
        page.close()
    assert got["constants"] == [1024, 64, 16]
    assert got["got"] == [1024, 0, 0, 0, 96, 96, 1024, 0], got["got"]


def test_page_at_rest_follows_the_solid_side(browser, tmp_path):
    """A distance-field ball baked with scene.solid 'below' (the object is f < iso): the page's
    starts and cache normals point out of the ball, as the surface's shader turns them, and its
    object estimate is the twin's (which follows the solid side); against the twin lit from the
    other side (scene.solid 'above': the starts face into the dark cavity) it is far off."""
    from illumgrid.worker.ruler.rest import shade_at_rest

    iso, passes, twin_paths = 12 - ISO, 32, 128
    volume = Volume(sphere_values(16), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    settings = {**REST_SETTINGS, "isovalues": {"method": "uniform", "count": 3, "range": [3.0, 8.0]},
                "scene": {"solid": "below"}}
    service, _, path = serve_bake(tmp_path, volume, BakeSettings.model_validate(settings), "below")
    with service:
        page, errors = open_page(browser, f"{service.url}/view/below?frames=1&workers=1&paths={passes}",
                                 viewport=SMALL_VIEW)
        page.wait_for_selector("body[data-ready='1']", timeout=60_000)
        page.evaluate(f"window.illumgrid.setIsovalue({iso})")
        page.wait_for_function(f"window.illumgrid.state().rest?.passes >= {passes}", timeout=240_000, polling=500)
        rest = page.evaluate("window.illumgrid.readRest()")
        page.close()
    gf = read_grid(path)
    obj = {k: np.asarray(v, np.float64).reshape(-1, 3) for k, v in rest["object"].items()}
    twin = shade_at_rest(gf, volume, iso, paths=twin_paths, bounces=3, rng=np.random.default_rng(21),
                         direct_samples=DIRECT_SAMPLES)
    i = matched(obj["positions"], twin.vertices)
    rel, rel_se, z_mean, z_std = agreement(obj["mean"], obj["stderr"], twin.radiance_indirect[i], twin.radiance_stderr[i])
    scene = json.loads(gf.scene_json)
    above = {**scene, "settings": {**scene.get("settings", {}), "solid": "above"}}
    other = shade_at_rest(replace(gf, scene_json=json.dumps(above)), volume, iso, paths=twin_paths, bounces=3, rng=np.random.default_rng(22),
                          direct_samples=DIRECT_SAMPLES)
    j = matched(obj["positions"], other.vertices)
    rel_o, _, _, _ = agreement(obj["mean"], obj["stderr"], other.radiance_indirect[j], other.radiance_stderr[j])
    print(f"\nsolid below, {len(i)} vertices, {rest['passes']} page passes, {twin_paths} twin paths: mean relative "
          f"difference {rel:+.4f} +- {rel_se:.4f}, z mean {z_mean:+.3f} std {z_std:.3f}; against the other side {rel_o:+.4f}")
    assert len(i) > 200
    assert abs(rel) <= 4 * rel_se + 0.005, f"page and twin differ by {rel:+.2%} (noise {rel_se:.2%})"
    # After 32 passes a start's standard error is itself noisy and rises with a rare bright path: z
    # leans further below 0 than after 96 (-0.32 here against -0.13).
    assert abs(z_mean) <= 0.45 and 0.7 <= z_std <= 1.4, f"z mean {z_mean:+.3f}, std {z_std:.3f}: off the noise"
    assert abs(rel_o) > 4 * rel_se + 0.005, "the twin lit from the other side should be seen by this comparison"
    assert not errors, errors
