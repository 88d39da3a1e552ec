"""The real service feeds the real viewer: a baked job opens in headless Chromium, token included."""
from __future__ import annotations

import json

import pytest

from tests.conftest import TINY_SETTINGS, npy_bytes, sphere_values

pytestmark = pytest.mark.browser

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def test_viewer_opens_a_baked_job_through_the_token_guard(server_factory):
    from playwright.sync_api import sync_playwright

    from tests.test_service_jobs import done, wait_until

    s = server_factory(token="view-token")
    with s.client() as c:
        r = c.post("/jobs", files={"file": ("ball.npy", npy_bytes(sphere_values(24)))},
                   data={"settings": json.dumps(TINY_SETTINGS)})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        wait_until(c, job_id, done)

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 640, "height": 480})
            errors: list[str] = []
            failed: list[str] = []
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("response", lambda resp: failed.append(f"{resp.status} {resp.url}")
                    if resp.status >= 400 else None)
            page.goto(f"{s.url}/view/{job_id}?token=view-token")
            page.wait_for_selector("body[data-ready='1']", timeout=90_000)
        finally:
            browser.close()
    assert not failed, f"requests the service refused: {failed}"
    assert not errors, f"console errors: {errors}"
