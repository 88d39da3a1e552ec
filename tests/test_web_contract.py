"""The page against the real service: what it reads of the API's JSON is what the service sends.

A server without workers holds a job half done (two of five level sets finished by this test in
the worker's place, through the store), so it stays running while the page shows it; the page's
status must carry the count and the time left as `GET /jobs/{id}` reports them, and every field the
page's modules read of a job must be in the service's OpenAPI schema.
"""
from __future__ import annotations

import math
import re

import pytest

from illumgrid.service.store import Store
from illumgrid.service.testing import WEB, start_server
from tests.support import npy_bytes, open_page, sphere_values

pytestmark = pytest.mark.browser

LEVELS = 5
FINISHED = 2
SETTINGS = {"isovalues": {"method": "uniform", "count": LEVELS, "range": [4.0, 9.0]},
            "transport": {"samples": 2}, "grid": {"resolution": 8}, "wall_resolution": 2}


@pytest.fixture(scope="module")
def running_job(tmp_path_factory):
    """(server, job id) of a job with FINISHED of LEVELS level sets done, on a runner-less server."""
    import json

    server = start_server(tmp_path_factory.mktemp("contract") / "data", workers=0, lease_seconds=600.0)
    try:
        with server.client() as c:
            r = c.post("/jobs", files={"file": ("ball.npy", npy_bytes(sphere_values(16)))},
                       data={"settings": json.dumps(SETTINGS)})
            assert r.status_code == 202, r.text
            job_id = r.json()["id"]
        store = Store(server.data_dir, lease_seconds=600.0)
        for _ in range(FINISHED):
            claim = store.claim("contract-test")
            assert claim is not None and claim.job_id == job_id and claim.idx >= 0, claim
            assert store.complete(claim, seconds=1.0)
        yield server, job_id
    finally:
        server.stop()


def page_fields(variable: str) -> set[str]:
    """Fields the page's modules read as `<variable>.<field>` (web/**/*.js, comments left out)."""
    found = set()
    for path in WEB.rglob("*.js"):
        code = re.sub(r"/\*.*?\*/|//[^\n]*", "", path.read_text(), flags=re.S)
        found |= set(re.findall(rf"(?<![\w.$]){variable}\??\.(\w+)", code))
    return found


def test_page_reads_only_fields_the_api_schema_has(running_job):
    server, _ = running_job
    with server.client() as c:
        schemas = c.get("/openapi.json").json()["components"]["schemas"]
    for variable, model in (("job", "Job"), ("progress", "JobProgress")):
        read = page_fields(variable)
        assert read, f"found no `{variable}.<field>` in web/: the page names {model} objects `{variable}`"
        missing = read - set(schemas[model]["properties"])
        assert not missing, f"the page reads {model} fields the API does not send: {sorted(missing)}"
    assert {"levels_done", "levels_total", "eta_seconds"} <= page_fields("progress")


def test_running_job_shows_level_count_and_time_left_as_the_api_reports(running_job, browser):
    """The page's status carries the count, the fraction and the time left of the very `GET
    /jobs/{id}` answer it polled (caught as it arrives, not bracketed by the test's own polls)."""
    server, job_id = running_job
    page, errors = open_page(browser, f"{server.url}/view/{job_id}")
    polled = lambda r: r.request.method == "GET" and r.url.split("?")[0].endswith(f"/jobs/{job_id}")
    try:
        page.wait_for_function("document.body.dataset.state === 'running'", timeout=30_000)
        with page.expect_response(polled, timeout=10_000) as answer:
            pass
        job = answer.value.json()
        progress = job["progress"]
        eta = progress["eta_seconds"]
        assert job["state"] == "running" and progress["levels_done"] == FINISHED and 0 < eta < 90, job
        want = [f"{round(100 * progress['fraction'])} %", f"{FINISHED} / {LEVELS} level sets",
                f"about {math.ceil(eta)} s left"]
        page.wait_for_function("(want) => want.every((w) => document.getElementById('status').innerText.includes(w))",
                               arg=want, timeout=5_000)
    finally:
        page.close()
    assert not errors, errors
