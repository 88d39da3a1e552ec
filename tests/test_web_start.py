"""The start page (/) in a real headless Chromium against a real server: the jobs list, an upload
by drop or file picker (raw layout included) with its progress, then the job's, into the viewer;
the server's refusals on the page; a token-protected server from the page."""
from __future__ import annotations

import io
import json

import numpy as np
import pytest

from illumgrid.service.models import UploadForm
from illumgrid.service.store import Store
from tests.kit.servers import start_server
from tests.kit.support import TINY_SETTINGS, npy_bytes, sphere_values

pytestmark = pytest.mark.browser

TOKEN = "start-page-token"

# Every change of the page's progress box, in order, reported to the test as it happens (the
# page leaves for the viewer at the end, taking its own record with it).
REPORT_PHASES = """
  document.addEventListener('DOMContentLoaded', () => {
    const box = document.getElementById('phase');
    if (!box) return;
    const report = () => window.reportPhase(document.body.dataset.phase || '',
      document.getElementById('phase-bar').getAttribute('value'),
      document.getElementById('phase-detail').textContent);
    new MutationObserver(report).observe(box, { subtree: true, childList: true, characterData: true, attributes: true });
  });
"""


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    s = start_server(tmp_path_factory.mktemp("start") / "data", workers=2)
    yield s
    s.stop()


def open_start(browser, url: str):
    """The start page at `url`, ready; returns (page, phases seen, console errors, the answer)."""
    page = browser.new_page(viewport={"width": 1000, "height": 700})
    phases: list[tuple[str, float | None, str]] = []
    errors: list[str] = []
    on_start = lambda: "/view/" not in page.url  # the viewer's own errors are its tests' business
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" and on_start() else None)
    page.on("pageerror", lambda e: errors.append(str(e)) if on_start() else None)
    page.expose_function("reportPhase", lambda p, v, d: phases.append((p, None if v is None else float(v), d)))
    page.add_init_script(REPORT_PHASES)
    answer = page.goto(url)
    return page, phases, errors, answer


def ready(page):
    page.wait_for_selector("body[data-ready='1']", timeout=15_000)
    page.wait_for_function("document.getElementById('dtype').options.length > 1", timeout=15_000)


def tiny_settings(page) -> None:
    """Open the settings box and ask for a bake of seconds."""
    page.click("details summary")
    page.fill("#settings", json.dumps(TINY_SETTINGS))


def drop_file(page, name: str, data: bytes) -> None:
    """Drop a file on the page's drop zone, as a user dragging it from the desktop does."""
    page.evaluate("""([name, bytes]) => {
      const dt = new DataTransfer();
      dt.items.add(new File([new Uint8Array(bytes)], name));
      document.getElementById('drop').dispatchEvent(
        new DragEvent('drop', { dataTransfer: dt, bubbles: true, cancelable: true }));
    }""", [name, list(data)])


def test_dropped_npy_shows_upload_then_job_progress_and_opens_the_viewer(served, browser):
    values = sphere_values(20)
    page, phases, errors, _ = open_start(browser, f"{served.url}/")
    try:
        ready(page)
        drop_file(page, "ball.npy", npy_bytes(values))
        assert "ball.npy" in page.locator("#file-name").inner_text()
        tiny_settings(page)
        page.click("#submit")
        page.wait_for_url("**/view/*", timeout=120_000)
        job_id = page.url.rsplit("/view/", 1)[1]
        assert page.title() == "illumgrid viewer"
        page.goto(f"{served.url}/")
        row = page.locator(f"tr[data-job='{job_id}'][data-state='done']")
        row.wait_for(timeout=15_000)
        cells = row.locator("td").all_inner_texts()
        links = {a.inner_text(): a.get_attribute("href") for a in row.locator("a").all()}
    finally:
        page.close()
    names = [p for p, _, _ in phases]
    uploads = [(f, d) for p, f, d in phases if p == "uploading"]
    assert uploads and names.index("uploading") == 0, f"the upload's progress comes first: {phases}"
    assert uploads[-1][0] == 1.0 and "MB" in uploads[-1][1], f"the upload reaches its end: {uploads}"
    baking = [d for p, _, d in phases if p in ("queued", "running")]
    assert baking and all("level sets" in d for d in baking), f"then the job's progress: {phases}"
    last_upload = max(i for i, n in enumerate(names) if n == "uploading")
    assert last_upload < names.index(next(n for n in names if n in ("queued", "running"))), phases
    assert names[-1] == "done", phases
    assert "ball.npy" in cells[0] and cells[1] == "done" and "20×20×20" in cells[3], cells
    assert "left" not in cells[2] and "baked in" in cells[2], f"a finished job has no time left: {cells[2]!r}"
    assert links == {"viewer": f"/view/{job_id}", "grid": f"/jobs/{job_id}/grid.exr",
                     "volume": f"/jobs/{job_id}/volume"}, links
    with served.client() as c:
        assert c.get(links["grid"]).status_code == 200
    assert not errors, errors


def test_raw_file_with_its_layout_is_read_as_given(served, browser):
    values_zyx = np.round(sphere_values(20)[:16, :18, :20]).astype(">i2")  # asymmetric: 20 x 18 x 16
    page, _, errors, _ = open_start(browser, f"{served.url}/")
    try:
        ready(page)
        page.set_input_files("#file", files=[{"name": "ramp.raw", "mimeType": "application/octet-stream",
                                              "buffer": values_zyx.tobytes()}])
        assert page.is_checked("#raw"), "a .raw file asks for its layout"
        page.fill("#shape", "20,18,16")
        page.select_option("#dtype", "int16")
        page.select_option("#byte-order", "big")
        page.fill("#spacing", "0.5,1,2")
        tiny_settings(page)
        page.click("#submit")
        page.wait_for_function("document.body.dataset.job", timeout=30_000)
        job_id = page.evaluate("document.body.dataset.job")
        page.locator(f"tr[data-job='{job_id}']").wait_for(timeout=15_000)
        size = page.locator(f"tr[data-job='{job_id}'] td").nth(3).inner_text()
    finally:
        page.close()
    with served.client() as c:
        job = c.get(f"/jobs/{job_id}").json()
        volume = np.load(io.BytesIO(c.get(f"/jobs/{job_id}/volume").content))
        c.delete(f"/jobs/{job_id}")
    assert job["volume"]["shape_zyx"] == [16, 18, 20] and job["volume"]["spacing"] == [0.5, 1.0, 2.0], job
    np.testing.assert_array_equal(volume, values_zyx.astype(np.float32), err_msg="big-endian int16 misread")
    assert "20×18×16" in size, size
    assert not errors, errors


def test_bad_file_shows_the_servers_message(served, browser):
    data = b"\x93NUMPY this is not an array"
    with served.client() as c:
        expected = c.post("/jobs", files={"file": ("broken.npy", data)})
    assert 400 <= expected.status_code < 500, expected.text
    page, _, _, _ = open_start(browser, f"{served.url}/")
    try:
        ready(page)
        hint = page.inner_text("#formats")
        page.set_input_files("#file", files=[{"name": "broken.npy", "mimeType": "application/octet-stream",
                                              "buffer": data}])
        page.click("#submit")
        page.wait_for_selector("#message:not([hidden])", timeout=15_000)
        message = page.locator("#message").inner_text()
        phase = page.evaluate("document.body.dataset.phase")
    finally:
        page.close()
    assert expected.json()["detail"] in message and str(expected.status_code) in message, message
    assert phase == "refused"
    # The drop zone offers what the service's form says it takes, not a list typed into the page.
    described = UploadForm.model_fields["file"].description
    assert hint == described.removeprefix("the volume: "), f"the page offers {hint!r}, the API {described!r}"
    assert all(f in hint for f in ("DICOM", "TIFF", "OME-Zarr", "MetaImage")), hint


def test_token_server_works_from_the_page_given_the_token_and_says_so_without(tmp_path_factory, browser):
    server = start_server(tmp_path_factory.mktemp("start-token") / "data", token=TOKEN, workers=0,
                          lease_seconds=600.0)
    try:
        page, phases, errors, answer = open_start(browser, f"{server.url}/")
        try:
            assert answer.status == 401
            assert "access token" in page.locator("#auth-message").inner_text()
            page.fill("input[name=token]", TOKEN)
            page.click("button[type=submit]")
            ready(page)
            errors.clear()  # the refused page and its favicon, seen before the token was given
            page.wait_for_selector("body[data-jobs='0']", timeout=15_000)  # the list, answered
            assert page.locator("#message").is_hidden() and page.locator("#jobs-empty").is_visible()
            drop_file(page, "ball.npy", npy_bytes(sphere_values(16)))
            tiny_settings(page)
            page.click("#submit")
            page.wait_for_function("document.body.dataset.job", timeout=30_000)
            job_id = page.evaluate("document.body.dataset.job")
            row = page.locator(f"tr[data-job='{job_id}']")
            row.wait_for(timeout=15_000)
            assert row.get_attribute("data-state") == "queued"
            store = Store(server.data_dir, lease_seconds=600.0)  # finish two level sets in a worker's place
            for _ in range(2):
                claim = store.claim("start-page-test")
                assert claim is not None and claim.job_id == job_id, claim
                assert store.complete(claim, seconds=1.0)
            page.locator(f"tr[data-job='{job_id}'][data-state='running']").wait_for(timeout=15_000)
            page.wait_for_function(f"document.querySelector(\"tr[data-job='{job_id}'] td.progress\")"
                                   ".innerText.includes('2 / 3 level sets')", timeout=15_000)
            progress = row.locator("td.progress").inner_text()
            hrefs = [a.get_attribute("href") for a in row.locator("a").all()]
            page.wait_for_function("document.getElementById('phase-detail').textContent.includes('2 / 3')",
                                   timeout=15_000)
        finally:
            page.close()
        assert "left" in progress, f"the list shows the time left: {progress!r}"
        assert hrefs and all(f"token={TOKEN}" in h for h in hrefs), hrefs
        assert not errors, errors

        page, _, _, answer = open_start(browser, f"{server.url}/?token=wrong")
        try:
            assert answer.status == 401 and "access token" in page.locator("#auth-message").inner_text()
        finally:
            page.close()
    finally:
        server.stop()
