"""The viewer in a second browser engine: Debian's Firefox, driven over WebDriver BiDi.

A job baked by the real service (tiny settings, behind a token) is opened in Firefox on a private
Xvfb display, where Mesa's llvmpipe gives it WebGL2; Firefox's own --headless mode has no WebGL,
and there the page must say so plainly. See tests/kit/firefox.py for why BiDi and why Xvfb.
"""
from __future__ import annotations

import io
import math

import numpy as np
import pytest

from tests.kit.servers import CHROMIUM, CHROMIUM_ARGS, start_server
from tests.kit.support import bake_tiny_job
from tests.kit.firefox import FIREFOX, XVFB, Firefox, virtual_display

pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(FIREFOX is None, reason="firefox-esr is not installed (bin/setup installs it as root)")]

TOKEN = "firefox-token"
VIEWPORT = (800, 560)


@pytest.fixture(scope="module")
def baked_job(tmp_path_factory):
    """(server url, job id) of a job the real service baked from a 24^3 ball."""
    server = start_server(tmp_path_factory.mktemp("ffsvc") / "data", token=TOKEN)
    try:
        with server.client() as c:
            job_id = bake_tiny_job(c)
        yield server.url, job_id
    finally:
        server.stop()


@pytest.fixture(scope="module")
def firefox(tmp_path_factory, baked_job):
    """Firefox on an Xvfb display with the viewer loaded on the baked job and its first surface drawn."""
    if XVFB is None:
        pytest.skip("Xvfb is not installed (bin/setup installs it as root): headless Firefox has no WebGL")
    url, job_id = baked_job
    with virtual_display() as display, Firefox(tmp_path_factory.mktemp("ffgl") / "profile", display=display) as ff:
        ff.set_viewport(*VIEWPORT)
        # 4 light sets at rest keep llvmpipe's frames few.
        ff.navigate(f"{url}/view/{job_id}?token={TOKEN}&frames=4")
        try:
            ff.wait_for("document.body.dataset.ready === '1' || document.body.dataset.state === 'error'", timeout=60)
        except Exception:
            raise AssertionError(f"page never got ready; status: {status_text(ff)!r}; errors: {ff.errors()}") from None
        assert ff.evaluate("document.body.dataset.ready") == "1", f"the page failed: {status_text(ff)!r}"
        ff.evaluate("window.illumgrid.settled()", timeout=60)
        yield ff


def status_text(ff: Firefox) -> str:
    return ff.evaluate("document.getElementById('status').innerText")


def canvas_pixels(ff: Firefox) -> np.ndarray:
    """The canvas as an (h, w, 3) uint8 array, from Firefox's screenshot of it."""
    import matplotlib.image as mpimg

    png = ff.screenshot("#view")
    return (mpimg.imread(io.BytesIO(png), format="png")[..., :3] * 255).astype(np.uint8)


def test_firefox_draws_the_baked_job_with_webgl2(firefox):
    gl = firefox.evaluate("""(() => {
      const gl = document.getElementById('view').getContext('webgl2');  // the canvas's own context, if WebGL2
      return gl instanceof WebGL2RenderingContext
        ? { version: gl.getParameter(gl.VERSION), renderer: gl.getParameter(gl.RENDERER), lost: gl.isContextLost() }
        : null; })()""")
    print(f"Firefox {firefox.capabilities['browserVersion']}: {gl}")
    assert gl is not None, "the viewer's canvas has no WebGL2 context in Firefox"
    assert gl["version"].startswith("WebGL 2.0") and not gl["lost"], gl
    img = canvas_pixels(firefox).astype(float)
    assert img.shape[0] > 100 and img.shape[1] > 100, f"canvas screenshot is only {img.shape}"
    assert firefox.evaluate("window.illumgrid.state().triangles") > 100
    assert img.std() > 20, f"canvas looks blank in Firefox (pixel std {img.std():.1f})"
    assert (img.max(-1) > 60).mean() > 0.3, "less than 30 % of the canvas is lit in Firefox"


def test_dragging_the_isovalue_slider_changes_triangles_in_firefox(firefox):
    firefox.evaluate("window.illumgrid.setIsovalue(window.illumgrid.isovalues[1])")
    firefox.evaluate("window.illumgrid.settled()", timeout=60)
    before = firefox.evaluate("[Number(document.getElementById('isovalue').value), document.getElementById('triangles').textContent]")
    width = firefox.evaluate("document.getElementById('isovalue').getBoundingClientRect().width")
    # Press on the thumb (mid-range: the middle baked isovalue) and drag it most of the way right.
    firefox.drag("#isovalue", (0, 0), (0.35 * width, 0))
    value = firefox.evaluate("Number(document.getElementById('isovalue').value)")
    firefox.wait_for(f"Math.abs(window.illumgrid.state().meshIsovalue - {value}) < 1e-3", timeout=30)
    firefox.evaluate("window.illumgrid.settled()", timeout=60)
    after = firefox.evaluate("document.getElementById('triangles').textContent")
    assert value > before[0] + 1.0, f"dragging the slider right moved it from {before[0]} to {value}"
    # Bigger distance isovalue, bigger ball: more triangles.
    assert int(after) > int(before[1]), f"isovalue {before[0]} -> {value}: triangles {before[1]} -> {after}"
    shown = float(firefox.evaluate("document.getElementById('isovalue-value').textContent"))
    assert shown == pytest.approx(value, abs=1e-3), f"readout says {shown}, slider is at {value}"
    # Firefox's performance.now() steps by 1 ms: a short frame or extraction may read 0.0, but
    # never a negative, NaN or missing figure.
    for readout in ("extract-ms", "frame-ms"):
        text = firefox.evaluate(f"document.getElementById('{readout}').textContent")
        ms = float(text)
        assert math.isfinite(ms) and ms >= 0, f"#{readout} reads {text!r} in Firefox"


def test_firefox_and_chromium_draw_the_same_converged_picture(firefox, baked_job):
    """Same job, same isovalue, same seeded light sets: the two engines' pictures agree."""
    from playwright.sync_api import sync_playwright

    if not CHROMIUM.exists():
        pytest.skip("no Chromium to compare with")
    url, job_id = baked_job
    iso = "window.illumgrid.isovalues[1]"
    firefox.evaluate(f"window.illumgrid.resetView(), window.illumgrid.setIsovalue({iso})")
    firefox.evaluate("window.illumgrid.converged()", timeout=60)
    ff_img = canvas_pixels(firefox).astype(float)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": VIEWPORT[0], "height": VIEWPORT[1]})
            page.goto(f"{url}/view/{job_id}?token={TOKEN}&frames=4")
            page.wait_for_selector("body[data-ready='1']", timeout=60_000)
            page.evaluate(f"window.illumgrid.setIsovalue({iso})")
            page.evaluate("window.illumgrid.converged()")
            png = page.locator("#view").screenshot()
        finally:
            browser.close()
    import matplotlib.image as mpimg

    cr_img = mpimg.imread(io.BytesIO(png), format="png")[..., :3].astype(float) * 255
    assert ff_img.shape == cr_img.shape, f"canvas is {ff_img.shape} in Firefox, {cr_img.shape} in Chromium"
    diff = np.abs(ff_img - cr_img)
    print(f"Firefox vs Chromium: mean |diff| {diff.mean():.3f} of 255, {(diff.max(-1) > 16).mean():.2%} pixels off by > 16")
    assert diff.mean() < 2.0, f"Firefox's picture differs from Chromium's by {diff.mean():.2f} of 255 on average"
    assert (diff.max(-1) > 16).mean() < 0.01, "more than 1 % of the pixels differ visibly between the engines"


def test_firefox_logs_no_console_errors_and_no_refused_requests(firefox):
    firefox.evaluate("window.illumgrid.setIsovalue(window.illumgrid.isovalues[0])")
    firefox.evaluate("window.illumgrid.settled()", timeout=60)
    refused = [f"{r.get('status')} {r.get('url')}" for r in firefox.responses if r.get("status", 0) >= 400]
    assert not refused, f"requests the service refused in Firefox: {refused}"
    assert not firefox.errors(), f"console errors in Firefox: {firefox.errors()}"


def test_firefox_without_webgl_says_so_plainly(tmp_path, baked_job):
    """WebGL turned off by Firefox's own pref (`webgl.disabled`), so the case is reached whether or
    not this Firefox draws WebGL2 headless."""
    url, job_id = baked_job
    with Firefox(tmp_path / "profile", prefs={"webgl.disabled": True}) as ff:  # --headless
        ff.navigate(f"{url}/view/{job_id}?token={TOKEN}")
        assert not ff.evaluate("!!document.createElement('canvas').getContext('webgl2')"), \
            "webgl.disabled should leave the page without WebGL2"
        ff.wait_for("document.body.dataset.state === 'error'", timeout=20)
        text = status_text(ff)
        assert "WebGL2 is not available" in text, f"without WebGL2 the page says {text!r}"
        assert ff.evaluate("document.body.dataset.ready") is None, "page claims to be ready without WebGL2"
        assert not ff.errors(), f"console errors: {ff.errors()}"


def test_a_pool_of_slab_workers_gives_the_single_workers_surface_in_firefox(firefox, baked_job):
    """?workers=2 splits extraction over module workers in z slabs, as a pool does by default on more cores."""
    url, job_id = baked_job
    isovalues = firefox.evaluate("window.illumgrid.isovalues")
    probes = [0.8 * isovalues[0] + 0.2 * isovalues[-1], 0.3 * isovalues[0] + 0.7 * isovalues[-1]]
    counts = {}
    for workers in (1, 2):
        firefox.navigate(f"{url}/view/{job_id}?token={TOKEN}&frames=1&workers={workers}")
        firefox.wait_for("document.body.dataset.ready === '1'", timeout=60)
        counts[workers] = [firefox.call("async (c) => { await window.illumgrid.setIsovalue(c); return window.illumgrid.state().triangles; }", c)
                           for c in probes]
    assert counts[1] == counts[2] and min(counts[1]) > 0, f"triangles per isovalue {probes}: {counts}"
    assert counts[1][1] > counts[1][0], f"a bigger isovalue should give a bigger ball: {counts[1]}"
    assert not firefox.errors(), f"console errors in Firefox: {firefox.errors()}"


def test_surfaces_made_on_the_gpu_draw_the_cpu_surface_in_firefox(firefox, baked_job):
    """?vertices=cells (cut cells, triangles made by transform feedback) in Firefox's WebGL2: the
    CPU mesh's triangles and pictures, lit locally and with GI."""
    url, job_id = baked_job
    isovalues = firefox.evaluate("window.illumgrid.isovalues")
    c = 0.5 * (isovalues[0] + isovalues[-1])
    seen = {}
    for vertices in ("cpu", "cells"):
        firefox.navigate(f"{url}/view/{job_id}?token={TOKEN}&frames=1&workers=2&vertices={vertices}")
        firefox.wait_for("document.body.dataset.ready === '1'", timeout=60)
        firefox.call("async (c) => { await window.illumgrid.setIsovalue(c); await window.illumgrid.setMode('local'); }", c)
        state = firefox.evaluate("window.illumgrid.state()")
        assert state["vertices"] == vertices
        local = canvas_pixels(firefox).astype(int)
        firefox.call("async () => { await window.illumgrid.setMode('hybrid'); }")
        seen[vertices] = (state["triangles"], np.concatenate([local, canvas_pixels(firefox).astype(int)], axis=1))
        assert not firefox.errors(), f"{vertices}: console errors in Firefox: {firefox.errors()}"
    (n_cpu, cpu), *gpu = seen.values()
    assert n_cpu > 0
    for vertices, (n, image) in zip(("cells",), gpu):
        assert n == n_cpu, f"{vertices}: {n} triangles, the CPU mesh {n_cpu}"
        off = (np.abs(image - cpu).max(axis=2) > 12).mean()
        assert off < 0.002, f"{vertices}: {off:.2%} of pixels differ from the CPU surface's"
