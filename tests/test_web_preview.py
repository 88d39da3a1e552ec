"""The viewer of a running job in a real headless Chromium against a real server: it opens on the
first partial grid (coarse in value), shows the bake's progress, and takes each newer grid's
lighting as its round lands. The server runs no workers: the test completes the tasks itself,
round by round, through the same store and task code the workers use."""
from __future__ import annotations

import numpy as np
import pytest

from illumgrid.service.records import ASSEMBLE, preview_of
from illumgrid.service.store import Store
from illumgrid.service.tasks import compute_task, load_job
from illumgrid.worker.gridfile import read_grid
from tests.kit.support import TINY_SETTINGS, canvas_pixels, open_page, sphere_values, submit

pytestmark = pytest.mark.browser

NINE = dict(TINY_SETTINGS, isovalues={"method": "uniform", "count": 9, "range": [3.0, 9.0]})


def run_round(data, job_id: str) -> int:
    """Claim and complete the job's tasks in the store's order up to and including the next
    preview (or the assemble task); returns the index of that last task."""
    store = Store(data)
    files = store.files(job_id)
    volume, plan = load_job(files, store.get_job(job_id).plan)
    while True:
        claim = store.claim("test-worker")
        assert claim is not None and claim.job_id == job_id, claim
        assert store.complete(claim, **compute_task(files, volume, plan, claim.idx).fields())
        if claim.idx < 0:
            return claim.idx


def test_viewer_of_a_running_job_shows_each_round_as_it_lands(server_factory, tmp_path, browser):
    data = tmp_path / "data"
    server = server_factory(data, workers=0)
    with server.client() as c:
        job = submit(c, 12 - sphere_values(20), NINE)  # a ball: lit from outside, its indirect light above the noise
        job_id = job["id"]
        assert c.get(f"/jobs/{job_id}/grid.exr").status_code == 409, "no grid before the first round"
        assert preview_of(run_round(data, job_id)) == 0
        status = c.get(f"/jobs/{job_id}").json()
        assert status["state"] == "running" and status["grid_version"] == 1 and status["grid_versions"] == 3, status
        assert status["progress"]["levels_done"] == 3, "every 4th level set and the last come first"
        r = c.get(f"/jobs/{job_id}/grid.exr")
        assert r.status_code == 200 and r.headers["x-grid-version"] == "1" and r.headers["x-grid-partial"] == "1"
    isovalues = job["isovalues"]
    page, errors = open_page(browser, f"{server.url}/view/{job_id}")
    try:
        page.wait_for_selector("body[data-ready='1']", timeout=60_000)
        state = page.evaluate("window.illumgrid.state()")
        assert state["gridVersion"] == 1
        assert page.evaluate("window.illumgrid.isovalues") == pytest.approx(isovalues[::4])
        # between two levels of round 0 (c4, c8) that round 1 splits (c6): its light changes there
        page.evaluate(f"window.illumgrid.setIsovalue({0.5 * (isovalues[4] + isovalues[6])})")
        page.wait_for_selector("#bake-progress:not([hidden])", timeout=10_000)
        assert "level sets" in page.inner_text("#bake-progress")
        first = canvas_pixels(page).astype(int)

        assert preview_of(run_round(data, job_id)) == 1
        page.wait_for_function("window.illumgrid.state().gridVersion === 2", timeout=20_000)
        assert page.evaluate("window.illumgrid.isovalues") == pytest.approx(isovalues[::2])
        page.evaluate("window.illumgrid.settled()")
        second = canvas_pixels(page).astype(int)
        changed = np.abs(second - first).max(axis=-1) > 8
        assert changed.mean() > 0.01, f"the new round changed {changed.mean():.2%} of the pixels"

        assert run_round(data, job_id) == ASSEMBLE
        page.wait_for_function("window.illumgrid.state().gridVersion === 3", timeout=20_000)
        page.wait_for_selector("#bake-progress[hidden]", state="attached", timeout=10_000)
        assert page.evaluate("window.illumgrid.isovalues") == pytest.approx(isovalues)
        assert page.is_visible("#error-strip")
        shown_error = page.inner_text("#isovalue-error")
        shown_at = page.evaluate("window.illumgrid.state().isovalue")
    finally:
        page.close()
    assert not errors, errors
    with server.client() as c:
        done = c.get(f"/jobs/{job_id}").json()
        (tmp_path / "grid.exr").write_bytes(c.get(f"/jobs/{job_id}/grid.exr").content)
    assert done["state"] == "done" and done["grid_version"] == 3
    est, header = done["error_estimate"], read_grid(tmp_path / "grid.exr")
    # The job reports the figures its grid file holds, fractions above 0 (a hollow level set in
    # the dark, as a distance field's spheres are with the solid side above, estimated 0 everywhere).
    np.testing.assert_allclose(est["per_level"], header.error_per_level, rtol=1e-6)
    assert est["overall"] == pytest.approx(header.error_overall, rel=1e-6)
    assert all(0 < e < 1 for e in est["per_level"]) and 0 < est["overall"] < 1, est
    # ... and the page shows the one at its isovalue, mixed linearly between the levels around it.
    want = 100 * float(np.interp(shown_at, isovalues, est["per_level"]))
    got = float(shown_error.split()[1])
    print(f"\nerror estimate per level {np.round(est['per_level'], 4)}, the page shows {shown_error!r} at {shown_at:.3f}")
    assert shown_error.endswith("% (estimated)") and abs(got - want) <= (0.05 if want < 10 else 0.5), \
        f"the page shows {shown_error!r} at {shown_at}, the file's estimate there is {want:.2f} %"
