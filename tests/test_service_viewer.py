"""The real service feeds the real viewer: a baked job opens in headless Chromium, token included."""
from __future__ import annotations

import pytest

from tests.kit.support import bake_tiny_job
from tests.kit.servers import CHROMIUM, CHROMIUM_ARGS

pytestmark = pytest.mark.browser


def test_viewer_opens_a_baked_job_through_the_token_guard(server_factory):
    from playwright.sync_api import sync_playwright

    s = server_factory(token="view-token")
    with s.client() as c:
        job_id = bake_tiny_job(c)

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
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
