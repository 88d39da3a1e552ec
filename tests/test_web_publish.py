"""`illumgrid publish`: a bake as a static folder, opened from a plain `python -m http.server` in
headless Chromium, against the service's own `/view/{id}` of the same bake."""
from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest

from tests.kit.support import cli, bake_tiny_job, canvas_pixels, open_page, sphere_values, static_server

pytestmark = pytest.mark.browser
# The first one the published page is asked for (--mode); each compared after it switches.
MODES = ("grid", "hybrid")
VIEWPORT, LIGHT_SETS = (400, 300), 8  # a small view, converged over 8 light sets




@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    """A tiny bake on a real server: (server, job id, its grid.exr and its volume .npy on disk)."""
    from tests.kit.servers import start_server

    tmp = tmp_path_factory.mktemp("publish")
    s = start_server(tmp / "data")
    try:
        with s.client() as c:
            job_id = bake_tiny_job(c)
            (tmp / "grid.exr").write_bytes(c.get(f"/jobs/{job_id}/grid.exr").content)
        np.save(tmp / "sphere.npy", sphere_values(24))
        yield s, job_id, tmp
    finally:
        s.stop()


def test_published_volume_and_headers_are_the_services(baked, tmp_path):
    s, job_id, tmp = baked
    local, remote = tmp_path / "local", tmp_path / "remote"
    r = cli("publish", str(tmp / "grid.exr"), str(tmp / "sphere.npy"), "-o", str(local))
    assert r.returncode == 0, r.stderr
    assert "MB" in r.stdout, f"the size is printed: {r.stdout}"
    r = cli("publish", "--server", s.url, "--job", job_id, "-o", str(remote))
    assert r.returncode == 0, r.stderr
    with s.client() as c:
        served = c.get(f"/jobs/{job_id}/volume", params={"encoding": "auto"})
    want = {k: v for k, v in served.headers.items() if k.startswith("x-volume-")}
    for folder in (local, remote):
        manifest = json.loads((folder / "manifest.json").read_text())
        assert manifest["volume"]["headers"] == want, f"{folder.name}: the volume's headers as the API sends them"
        volume = gzip.decompress((folder / manifest["volume"]["file"]).read_bytes())
        assert volume == served.content, f"{folder.name}: the volume's bytes as the API sends them"
        assert (folder / manifest["grid"]["file"]).read_bytes() == (tmp / "grid.exr").read_bytes()
        assert (folder / "web" / "mc" / "wasm" / "mc.wasm").is_file() and (folder / "web" / "page" / "viewer.js").is_file()


def test_publish_refuses_a_volume_that_is_not_the_grids(baked, tmp_path):
    _, _, tmp = baked
    np.save(tmp_path / "other.npy", sphere_values(20))
    r = cli("publish", str(tmp / "grid.exr"), str(tmp_path / "other.npy"), "-o", str(tmp_path / "site"))
    assert r.returncode == 2 and "24x24x24" in r.stderr and "20x20x20" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    r = cli("publish", str(tmp / "grid.exr"), str(tmp / "sphere.npy"), "-o", str(tmp_path / "mine"))
    assert r.returncode == 2 and "no published folder" in r.stderr, r.stderr
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def converged_frames(page, modes) -> dict:
    """The canvas in each of `modes` once converged (the first as the page shows it)."""
    frames = {}
    for k, mode in enumerate(modes):
        page.evaluate(f"() => {'Promise.resolve()' if k == 0 else f'window.illumgrid.setMode({mode!r})'}"
                      ".then(() => window.illumgrid.converged())")
        frames[mode] = canvas_pixels(page)
    return frames


def test_published_folder_shows_the_frame_of_the_services_viewer(baked, browser, tmp_path):
    s, job_id, tmp = baked
    site = tmp_path / "site"
    iso, az, el = 6.5, 30.0, 20.0
    r = cli("publish", str(tmp / "grid.exr"), str(tmp / "sphere.npy"), "-o", str(site), "--iso", str(iso),
            "--mode", MODES[0], "--camera", f"{az},{el}", "--title", "A sphere", "--caption", "distance to the centre")
    assert r.returncode == 0, r.stderr
    with static_server(site) as url:
        page, errors = open_page(browser, f"{url}/?frames={LIGHT_SETS}", viewport=VIEWPORT)
        page.wait_for_selector("body[data-ready='1']", timeout=90_000)
        published = converged_frames(page, MODES)
        page.evaluate("() => window.illumgrid.setMode(%r)" % MODES[0])
        state = page.evaluate("() => window.illumgrid.state()")
        assert state["isovalue"] == iso, f"--iso: the page shows {state['isovalue']}"
        assert page.title() == "A sphere" and page.locator("#caption").inner_text() == "distance to the centre"
        assert not errors, f"console errors on the published page: {errors}"
        page.close()
    page, errors = open_page(browser, f"{s.url}/view/{job_id}?frames={LIGHT_SETS}", viewport=VIEWPORT)
    page.wait_for_selector("body[data-ready='1']", timeout=90_000)
    page.evaluate(f"""async () => {{
        await window.illumgrid.setCamera({{azimuth: {math.radians(az)}, elevation: {math.radians(el)}}});
        await window.illumgrid.setIsovalue({iso});
        await window.illumgrid.setMode({MODES[0]!r}); }}""")
    served = converged_frames(page, MODES)
    assert not errors, f"console errors on /view: {errors}"
    page.close()
    for mode in MODES:
        a, b = published[mode].astype(np.int16), served[mode].astype(np.int16)
        assert a.shape == b.shape
        diff = np.abs(a - b)
        assert a.std() > 5, f"{mode}: the frame shows something (std {a.std():.1f})"
        # the camera reaches the two pages by different roads (degrees in the manifest, radians through the
        # hook), so a silhouette may move by a fraction of a pixel: edge pixels may differ (measured up to
        # 0.83 % of them, in hybrid mode, by at most 18 of 255), no more; a wrong isovalue, camera or mode
        # moves the mean by many times its bound
        off = float(np.mean(diff.max(axis=-1) > 3))
        assert diff.mean() < 0.5 and off < 0.02, (
            f"{mode}: the published frame differs from /view's: mean {diff.mean():.2f}, {off:.2%} of the "
            f"pixels by more than 3 of 255, max {diff.max()}")


def test_published_folder_opens_in_firefox(baked, tmp_path):
    from tests.kit.firefox import FIREFOX, XVFB, Firefox, virtual_display

    if FIREFOX is None or XVFB is None:
        pytest.skip("firefox-esr and Xvfb are not installed (bin/setup installs them as root)")
    _, _, tmp = baked
    site = tmp_path / "site"
    r = cli("publish", str(tmp / "grid.exr"), str(tmp / "sphere.npy"), "-o", str(site), "--iso", "6.5",
            "--title", "A sphere")
    assert r.returncode == 0, r.stderr
    with static_server(site) as url, virtual_display() as display, \
            Firefox(tmp_path / "profile", display=display) as ff:
        ff.set_viewport(*VIEWPORT)
        ff.navigate(f"{url}/?frames=4")
        ff.wait_for("document.body.dataset.ready === '1' || document.body.dataset.state === 'error'", timeout=90)
        status = ff.evaluate("document.getElementById('status').innerText")
        assert ff.evaluate("document.body.dataset.ready") == "1", f"the published page failed in Firefox: {status!r}"
        state = ff.evaluate("window.illumgrid.state()")
        assert state["isovalue"] == 6.5 and state["triangles"] > 0, state
        assert ff.evaluate("document.title") == "A sphere"
        assert not ff.errors(), f"Firefox's console errors: {ff.errors()}"
