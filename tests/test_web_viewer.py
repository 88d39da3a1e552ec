"""The browser viewer (web/) in a real headless Chromium: EXR reading, drawing, shadows, job states.

A stand-in for the service (tests.kit.servers.FakeService, its JSON from service.models) serves web/
(subfolders included, so the wasm engine loads as users get it) and fake jobs under its routes (`/view/{id}`, `/web/*`, `/jobs/{id}`,
`/jobs/{id}/grid.exr`, `/jobs/{id}/volume`). The job's grid.exr is written by worker/gridfile.py
around a scene built by worker/scene.py.
"""
from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from illumgrid.service.models import JobState
from tests.kit.servers import FakeJob, FakeService, fake_job
from tests.kit.support import canvas_pixels, open_page
from illumgrid.worker.grid import GridSpec, IlluminationGrid
from illumgrid.worker.gridfile import WallSamples, write_grid
from illumgrid.worker.scene import SceneSettings, build_scene, wall_points
from illumgrid.worker.volume import Volume

pytestmark = pytest.mark.browser

# The fake job: a ball whose radius grows as the isovalue falls, inside the box.
VOL_DIMS_XYZ = (26, 22, 30)
VOL_SPACING = (1.0, 1.25, 0.9)
VOL_ORIGIN = (-12.0, 3.0, 5.0)
GRID_DIMS_XYZ = (13, 11, 15)
ISOVALUES = np.array([0.2, 0.4, 0.6, 0.8], np.float32)
LIGHT_LE = (16.0, 16.0, 16.0)


def ball_volume() -> np.ndarray:
    """C-order (z, y, x) float32 in [0, 1]: 1 at the ball's centre, 0 at its radius 0.45 * extent."""
    w, h, d = VOL_DIMS_XYZ
    z, y, x = np.meshgrid(*(np.arange(n) * s + o for n, s, o in zip((d, h, w), VOL_SPACING[::-1], VOL_ORIGIN[::-1])),
                          indexing="ij")
    lo = np.asarray(VOL_ORIGIN)
    hi = lo + (np.asarray(VOL_DIMS_XYZ) - 1) * VOL_SPACING
    c = (lo + hi) / 2
    r = np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2)
    return np.clip(1 - r / (0.3 * np.max(hi - lo)), 0, 1).astype(np.float32)


def volume_bounds():
    lo = np.asarray(VOL_ORIGIN, np.float64)
    return lo, lo + (np.asarray(VOL_DIMS_XYZ) - 1) * VOL_SPACING


def write_job_exr(path: Path) -> dict:
    """grid.exr written by worker/gridfile.py around a scene from worker/scene.py, with made-up
    smooth radiance; returns the scene and walls, for the tests' expectations."""
    lo, hi = volume_bounds()
    scene = build_scene(SceneSettings(light_radiance=LIGHT_LE), lo, hi)
    mesh = wall_points(scene, 6)
    W, H, D = GRID_DIMS_XYZ
    spec = GridSpec(dims_xyz=GRID_DIMS_XYZ, origin=tuple(lo), spacing=tuple((hi - lo) / (np.asarray(GRID_DIMS_XYZ) - 1)))
    k, j, i = np.meshgrid(np.arange(D), np.arange(H), np.arange(W), indexing="ij")
    total = np.stack([0.6 + 0.3 * i / W, 0.5 + 0.3 * j / H, 0.4 + 0.3 * k / D], -1)
    grid = IlluminationGrid.from_rgb(total, 0.3 * total, np.ones((D, H, W)), spec)
    level = (1 + 0.1 * np.arange(len(ISOVALUES)))[:, None, None]
    walls = WallSamples(vertices=mesh.vertices, normals=mesh.normals, albedo=mesh.albedo, faces=mesh.faces,
                        total=mesh.albedo[None] * 1.2 * level, indirect=mesh.albedo[None] * 0.15 * level)
    volume = Volume(ball_volume(), VOL_SPACING, VOL_ORIGIN)
    write_grid(path, grid, walls, {"method": "fake"}, isovalues=ISOVALUES, scene_json=scene.to_json(), volume=volume)
    return {"scene": scene, "walls": walls}


@pytest.fixture(scope="module")
def fake_service(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("viewer")
    written = write_job_exr(tmp / "grid.exr")
    buf = io.BytesIO()
    np.save(buf, ball_volume())
    files = {"grid.exr": (tmp / "grid.exr").read_bytes(), "volume": buf.getvalue()}
    jobs = [FakeJob(fake_job("done1", isovalues=ISOVALUES.tolist()), files),
            FakeJob(fake_job("run1", state=JobState.running, levels_done=3, levels_total=10, eta_seconds=11.2)),
            FakeJob(fake_job("fail1", state=JobState.failed, levels_done=1, levels_total=10,
                             error="ray tracer ran out of memory"))]
    with FakeService(jobs) as service:
        yield {"url": service.url, "service": service, "tmp": tmp, **written}


@pytest.fixture(scope="module")
def viewer(browser, fake_service):
    """The viewer on the finished fake job, its first surface drawn."""
    # 8 light sets at rest (not 32) keep the tests short; the soft-shadow test asks for more itself.
    page, errors = open_page(browser, fake_service["url"] + "/view/done1?frames=8")
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    page.evaluate("window.illumgrid.settled()")
    yield page, errors
    page.close()


# ------------------------------------------------------------------------------- the EXR reader


def test_exr_reader_matches_python_openexr(browser, fake_service):
    rng = np.random.default_rng(3)
    half = rng.normal(1.0, 2.0, (37, 9)).astype(np.float16)          # 37 rows: a partial ZIP block
    floats = rng.normal(0.0, 5.0, (5, 11)).astype(np.float32)
    smooth = np.linspace(0, 1, 40 * 8, dtype=np.float32).reshape(40, 8)  # compresses: really zipped
    attrs = {"anInt": 42, "aFloat": 2.5, "aString": "héllo {\"json\": 1}",
             "aV3i": np.array([3, -4, 5], np.int32), "aV3f": np.array([0.5, 1.5, -2.0], np.float32),
             "aList": [0.25, -1.0, 1e6]}
    display = (np.array([0, 0], np.int32), np.array([8, 36], np.int32))
    multi = fake_service["tmp"] / "reader-multi.exr"
    OpenEXR.File([
        OpenEXR.Part({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, **attrs},
                     {"h.R": half, "h.G": -half}, "zipped"),
        OpenEXR.Part({"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage, "displayWindow": display},
                     {"f": floats}, "raw"),
        OpenEXR.Part({"compression": OpenEXR.ZIPS_COMPRESSION, "type": OpenEXR.scanlineimage, "displayWindow": display},
                     {"s": smooth}, "zips"),
    ]).write(str(multi))
    single = fake_service["tmp"] / "reader-single.exr"
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"Y": smooth.astype(np.float16)}).write(str(single))
    fake_service["service"].files.update({"/files/multi.exr": multi.read_bytes(), "/files/single.exr": single.read_bytes()})

    page, _ = open_page(browser, fake_service["url"] + "/view/none")  # an unknown job: just a page to run in
    got = page.evaluate("""async () => {
      const m = await import('/web/formats/exr.js');
      const out = {};
      for (const f of ['multi', 'single']) {
        const parts = await m.parseExr(await (await fetch(`/files/${f}.exr`)).arrayBuffer());
        out[f] = parts.map((p) => {
          const h = {};
          for (const [k, v] of Object.entries(p.header)) h[k] = ArrayBuffer.isView(v) ? Array.from(v) : v;
          const ch = {};
          for (const n of Object.keys(p.channels)) ch[n] = { type: p.channels[n].type, data: Array.from(m.channelAsFloat(p, n)) };
          return { name: p.name ?? null, width: p.width, height: p.height, header: h, channels: ch };
        });
      }
      return out;
    }""")
    page.close()
    zipped, raw, zips = got["multi"]
    assert (zipped["name"], raw["name"], zips["name"]) == ("zipped", "raw", "zips")
    assert (zipped["width"], zipped["height"]) == (9, 37)
    assert zipped["channels"]["h.R"]["type"] == "half" and raw["channels"]["f"]["type"] == "float"
    np.testing.assert_array_equal(np.array(zipped["channels"]["h.R"]["data"], np.float32).reshape(37, 9),
                                  half.astype(np.float32), err_msg="ZIP HALF channel differs from OpenEXR's")
    np.testing.assert_array_equal(np.array(zipped["channels"]["h.G"]["data"], np.float32).reshape(37, 9),
                                  -half.astype(np.float32))
    np.testing.assert_array_equal(np.array(raw["channels"]["f"]["data"], np.float32).reshape(5, 11), floats,
                                  err_msg="uncompressed FLOAT channel differs")
    np.testing.assert_array_equal(np.array(zips["channels"]["s"]["data"], np.float32).reshape(40, 8), smooth,
                                  err_msg="ZIPS FLOAT channel differs")
    h = zipped["header"]
    assert h["anInt"] == 42 and h["aFloat"] == 2.5 and h["aString"] == attrs["aString"]
    assert h["aV3i"] == [3, -4, 5] and h["aV3f"] == [0.5, 1.5, -2.0]
    np.testing.assert_allclose(h["aList"], attrs["aList"], rtol=1e-7)
    assert h["compression"] == "zip" and raw["header"]["compression"] == "none"
    (only,) = got["single"]
    np.testing.assert_array_equal(np.array(only["channels"]["Y"]["data"], np.float32).reshape(40, 8),
                                  smooth.astype(np.float16).astype(np.float32))


# ------------------------------------------------------------------------------- job states


@pytest.mark.parametrize("job, expected", [
    ("run1", ["still running", "30 %", "3 / 10 level sets", "about 12 s left"]),
    ("fail1", ["failed", "ray tracer ran out of memory"]),
    ("nosuchjob", ["Unknown job", "nosuchjob"]),
])
def test_job_state_is_shown(browser, fake_service, job, expected):
    page, _ = open_page(browser, fake_service["url"] + f"/view/{job}")
    page.wait_for_function("document.getElementById('status-text').textContent !== 'Loading…'", timeout=20_000)
    text = page.locator("#status").inner_text()
    page.close()
    for e in expected:
        assert e in text, f"status for {job} should say {e!r}, says {text!r}"


# ------------------------------------------------------------------------------- drawing


def test_canvas_shows_a_lit_surface_extracted_with_wasm(viewer):
    page, _ = viewer
    engines = page.evaluate("window.__meshEngines")
    assert engines and set(engines) == {"wasm"}, f"the page's meshes came from engines {engines}, not wasm"
    img = canvas_pixels(page).astype(float)
    assert page.evaluate("window.illumgrid.state().triangles") > 100
    assert img.std() > 20, "canvas looks blank (almost uniform)"
    assert (img.max(-1) > 60).mean() > 0.3, "less than 30 % of the canvas is lit"


def test_isovalue_slider_changes_triangles_and_image(viewer):
    page, _ = viewer
    page.evaluate("window.illumgrid.setIsovalue(0.7)")
    t_small, img_small = page.evaluate("window.illumgrid.state().triangles"), canvas_pixels(page)
    # Drive the real range input, as a user would.
    page.locator("#isovalue").fill("0.3")
    page.wait_for_function("Math.abs(window.illumgrid.state().meshIsovalue - 0.3) < 2e-3", timeout=20_000)
    page.evaluate("window.illumgrid.settled()")
    t_big, img_big = page.evaluate("window.illumgrid.state().triangles"), canvas_pixels(page)
    assert page.locator("#isovalue-value").inner_text().startswith("0.3")
    assert t_big > t_small * 1.5, f"a lower isovalue should give a bigger ball: {t_small} -> {t_big} triangles"
    assert np.abs(img_big.astype(int) - img_small).mean() > 3, "image did not change with the isovalue"
    assert float(page.locator("#extract-ms").inner_text()) > 0 and page.evaluate("window.illumgrid.state().extractMs") > 0, \
        "the extraction's time should be measured and shown"
    assert float(page.locator("#frame-ms").inner_text()) > 0
    assert int(page.locator("#triangles").inner_text()) == t_big


def test_global_and_local_lighting_differ(viewer):
    page, _ = viewer
    page.evaluate("window.illumgrid.setIsovalue(0.5)")
    images = {}
    for mode in ("hybrid", "grid", "local"):
        page.evaluate(f"window.illumgrid.setMode('{mode}')")
        images[mode] = canvas_pixels(page).astype(int)
    page.evaluate("window.illumgrid.setMode('hybrid')")
    assert np.abs(images["hybrid"] - images["local"]).mean() > 5, "GI and local lighting look the same"
    assert np.abs(images["grid"] - images["local"]).mean() > 5, "grid and local lighting look the same"


def floor_points(fake_service, fractions):
    """World points on the floor at (right, depth) fractions of the box."""
    scene = fake_service["scene"]
    floor = scene.wall("floor")
    c, u, v = (np.asarray(a) for a in (floor.corner, floor.u, floor.v))
    return [(c + s * u + t * v).tolist() for s, t in fractions]


def test_floor_under_the_object_is_shadowed(viewer, fake_service):
    page, _ = viewer
    page.evaluate("window.illumgrid.setIsovalue(0.2)")
    page.evaluate("window.illumgrid.setCamera({azimuth: 0, elevation: 0.75})")
    under = floor_points(fake_service, [(0.5, 0.5)])
    corners = floor_points(fake_service, [(0.1, 0.9), (0.9, 0.9)])
    xy = page.evaluate("(p) => window.illumgrid.project(p)", under + corners)
    img = canvas_pixels(page).astype(float)
    lum = [img[int(y) - 2:int(y) + 3, int(x) - 2:int(x) + 3].mean() for x, y in xy]
    page.evaluate("window.illumgrid.resetView()")
    assert lum[0] < 0.7 * min(lum[1:]), f"floor under the ball ({lum[0]:.0f}) not darker than its corners {lum[1:]}"


def test_live_direct_light_matches_quadrature_where_unshadowed(viewer, fake_service):
    page, _ = viewer
    page.evaluate("window.illumgrid.setIsovalue(0.8)")  # the smallest ball: these floor points see all the light
    pts = np.array(floor_points(fake_service, [(0.1, 0.1), (0.9, 0.15), (0.85, 0.9)]))
    n = np.tile(np.asarray(fake_service["scene"].wall("floor").normal), (len(pts), 1))
    albedo = [0.5, 0.5, 0.5]
    got = np.array(page.evaluate("([p, n, a]) => Array.from(window.illumgrid.readDirectAt(p, n, {albedo: a, transmission: [0, 0, 0]}))",
                                 [pts.ravel().tolist(), n.ravel().tolist(), albedo])).reshape(-1, 3)
    light = fake_service["scene"].light
    s = (np.arange(200) + 0.5) / 200
    ys = (np.asarray(light.corner) + s[:, None, None] * np.asarray(light.u) + s[None, :, None] * np.asarray(light.v)).reshape(-1, 3)
    wi = ys[None] - pts[:, None]
    d2 = (wi ** 2).sum(-1)
    wi /= np.sqrt(d2)[..., None]
    g = np.clip((wi * n[:, None]).sum(-1), 0, None) * np.clip(-(wi @ np.asarray(light.normal)), 0, None) / d2
    expected = 0.5 / np.pi * LIGHT_LE[0] * light.area * g.mean(-1)
    np.testing.assert_allclose(got[:, 0], expected, rtol=0.05,
                               err_msg="GPU direct light differs from the light's quadrature on open floor")
    page.evaluate("window.illumgrid.setIsovalue(0.2)")  # the biggest ball hides the light from the floor's centre
    shadowed = np.array(page.evaluate("([p, n]) => Array.from(window.illumgrid.readDirectAt(p, n))",
                                      [floor_points(fake_service, [(0.5, 0.5)])[0], n[0].tolist()]))
    assert shadowed[0] < 0.1 * expected.max(), f"floor under the ball gets direct light {shadowed[0]}"


def test_viewer_logs_no_console_errors(viewer):
    page, errors = viewer
    page.evaluate("window.illumgrid.setIsovalue(0.45)")
    page.locator("#play").click()
    page.wait_for_timeout(500)
    page.locator("#play").click()
    page.locator("#reset-view").click()
    assert not errors, f"console errors: {errors}"


def test_screenshot_button_saves_a_png(viewer, tmp_path):
    page, _ = viewer
    page.evaluate("window.illumgrid.setIsovalue(0.4)")
    with page.expect_download() as download:
        page.locator("#screenshot").click()
    path = tmp_path / "shot.png"
    download.value.save_as(path)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5_000, "screenshot is not a PNG of the view"
    # ILLUMGRID_VIEWER_PNG=docs/viewer.png keeps a picture of the whole page for the docs.
    if os.environ.get("ILLUMGRID_VIEWER_PNG"):
        page.screenshot(path=os.environ["ILLUMGRID_VIEWER_PNG"])


# ------------------------------------------------------------------------------- progressive refinement


def ball_radius(iso: float) -> float:
    """World radius of the fake volume's level set at `iso` (f falls linearly with r)."""
    lo, hi = volume_bounds()
    return (1 - iso) * 0.3 * float(np.max(hi - lo))


def direct_past_a_sphere(points, normal, light, Le, albedo, centre, radius, n=160):
    """albedo/pi * E at `points` under the area light with a sphere in the way, by a fine
    midpoint quadrature over the light (n*n points): the converged soft shadow."""
    s = (np.arange(n) + 0.5) / n
    ys = (np.asarray(light.corner) + s[:, None, None] * np.asarray(light.u)
          + s[None, :, None] * np.asarray(light.v)).reshape(-1, 3)
    d = ys[None] - points[:, None]
    dist = np.linalg.norm(d, axis=-1)
    wi = d / dist[..., None]
    # the segment from the point to the light sample misses the sphere
    oc = centre - points[:, None]
    t = np.clip((oc * wi).sum(-1), 0, dist)
    miss = np.linalg.norm(points[:, None] + t[..., None] * wi - centre, axis=-1) > radius
    g = np.clip(wi @ normal, 0, None) * np.clip(-(wi @ np.asarray(light.normal)), 0, None) / dist ** 2
    return albedo / np.pi * Le * light.area * (g * miss).mean(-1)


def test_soft_shadow_converges_over_fresh_light_sets(viewer, fake_service):
    page, _ = viewer
    iso = 0.2
    page.evaluate(f"window.illumgrid.setIsovalue({iso})")
    scene = fake_service["scene"]
    floor = scene.wall("floor")
    # A line across the ball's shadow on the floor, through its umbra and penumbra.
    pts = np.array(floor_points(fake_service, [(f, 0.5) for f in np.linspace(0.5, 0.95, 40)]))
    normal = np.asarray(floor.normal)
    lo, hi = volume_bounds()
    expected = direct_past_a_sphere(pts, normal, scene.light, LIGHT_LE[0], 0.5, (lo + hi) / 2, ball_radius(iso))
    read = lambda sets: np.array(page.evaluate(
        "([p, n, k]) => Array.from(window.illumgrid.readDirectAt(p, n, {albedo: [0.5, 0.5, 0.5], transmission: [0, 0, 0]}, {sets: k, onSurface: false}))",
        [pts.ravel().tolist(), np.tile(normal, len(pts)).tolist(), sets])).reshape(-1, 3)[:, 0]
    one, many = read(1), read(32)
    unshadowed = expected.max()
    err_one = np.sqrt(np.mean((one - expected) ** 2)) / unshadowed
    err_many = np.sqrt(np.mean((many - expected) ** 2)) / unshadowed
    print(f"soft shadow RMS error / unshadowed: 1 set {err_one:.4f}, 32 sets {err_many:.4f}")
    assert expected.min() < 0.2 * unshadowed < 0.9 * unshadowed < expected.max(), "line misses the penumbra"
    assert err_many <= 0.02, f"32 light sets leave {err_many:.3%} RMS error in the penumbra"
    assert err_many <= 0.6 * err_one, f"averaging light sets did not converge: {err_one:.4f} -> {err_many:.4f}"


def test_resting_view_averages_light_sets_and_a_change_restarts(viewer):
    page, _ = viewer
    page.evaluate("window.illumgrid.setIsovalue(0.35)")
    first = canvas_pixels(page).astype(int)
    page.evaluate("window.illumgrid.converged()")
    s = page.evaluate("window.illumgrid.state()")
    assert not s["refining"] and s["framesAveraged"] == 8, f"resting view should average 8 light sets: {s}"
    assert s["samplesShown"] == s["framesAveraged"] * s["lightPoints"]
    done = canvas_pixels(page).astype(int)
    assert 0 < np.abs(done - first).mean() < 8, "the converged image should refine, not replace, the first"
    page.evaluate("window.illumgrid.setCamera({azimuth: 0.2})")
    moved = page.evaluate("window.illumgrid.state()")
    assert moved["framesAveraged"] < s["framesAveraged"], "a camera change did not restart the average"
    page.evaluate("window.illumgrid.setIsovalue(0.3)")
    new_surface = page.evaluate("window.illumgrid.state()")
    assert new_surface["framesAveraged"] < s["framesAveraged"], "a new surface did not restart the average"
    page.evaluate("window.illumgrid.resetView()")


def test_page_with_a_pool_of_slab_workers_draws_the_single_workers_surface(browser, fake_service, viewer):
    """?workers=2 extracts over two z slabs, as a pool of slab workers does by default on more cores."""
    single, _ = viewer
    page, errors = open_page(browser, fake_service["url"] + "/view/done1?frames=1&workers=2")
    try:
        page.wait_for_selector("body[data-ready='1']", timeout=60_000)
        for iso in (0.3, 0.7):
            page.evaluate(f"window.illumgrid.setIsovalue({iso})")
            single.evaluate(f"window.illumgrid.setIsovalue({iso})")
            pooled = page.evaluate("window.illumgrid.state().triangles")
            alone = single.evaluate("window.illumgrid.state().triangles")
            assert pooled == alone and pooled > 0, f"iso {iso}: {pooled} triangles pooled, {alone} alone"
        engines = page.evaluate("window.__meshEngines")
        assert engines and set(engines) == {"wasm"}, f"the pool's slab meshes came from engines {engines}"
        assert not errors, errors
    finally:
        page.close()


def test_surfaces_made_on_the_gpu_draw_the_cpu_meshs_picture(browser, fake_service):
    """Cut cells from a pool of 2 slab workers, triangles made on the GPU from the volume texture
    (the default on a GPU), and positions and normals from one worker (the default on
    SwiftShader, a CPU rasteriser): the same triangles and, lit locally or with GI, the same
    picture."""
    pages = {}
    try:
        for name, query in (("cells", "workers=2&vertices=cells"), ("cpu", "workers=1")):
            page, errors = open_page(browser, fake_service["url"] + f"/view/done1?frames=1&{query}")
            page.wait_for_selector("body[data-ready='1']", timeout=60_000)
            pages[name] = (page, errors)
        assert {n: p.evaluate("window.illumgrid.state().vertices") for n, (p, _) in pages.items()} == \
            {n: n for n in pages}
        state = pages["cpu"][0].evaluate("window.illumgrid.state()")
        assert state["softwareGpu"] and "SwiftShader" in state["gpu"], state["gpu"]  # hence 'cpu' by default
        for iso in (0.3, 0.6):
            images = {}
            for name, (page, _) in pages.items():
                page.evaluate(f"window.illumgrid.setIsovalue({iso})")
                for mode in ("local", "hybrid"):
                    page.evaluate(f"window.illumgrid.setMode('{mode}')")
                    images[name, mode] = canvas_pixels(page).astype(int)
                images[name, "triangles"] = page.evaluate("window.illumgrid.state().triangles")
            assert images["cells", "triangles"] == images["cpu", "triangles"] > 0
            assert np.abs(images["cpu", "hybrid"] - images["cpu", "local"]).mean() > 5
            for mode in ("local", "hybrid"):
                off = (np.abs(images["cells", mode] - images["cpu", mode]).max(axis=2) > 12).mean()
                assert off < 0.002, f"iso {iso}, {mode}: {off:.2%} of pixels differ between cells and CPU vertices"
        for name, (_, errors) in pages.items():
            assert not errors, f"{name}: {errors}"
    finally:
        for page, _ in pages.values():
            page.close()
