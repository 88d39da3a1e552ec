"""The object's side and the scene preset in the pages, in headless Chromium: the viewer shades a
distance field baked with `scene.solid = "below"` as it shades the negated field (and not as the
unlit inside), and the start page's form sends the preset and the side; a bake lit from its solid
side says so, naming the setting, in the viewer's panel and in the start page's job list."""
from __future__ import annotations

import json

import numpy as np
import pytest

from illumgrid.worker.bake import BakeSettings
from illumgrid.worker.volume import Volume
from tests.kit.support import TINY_SETTINGS, converged_frame, done, open_page, serve_bake, sphere_values, wait_until

pytestmark = pytest.mark.browser

ISO = 5.5
# One level set: the negated field's is traced with the very same random numbers.
SETTINGS = {"isovalues": {"method": "explicit", "values": [ISO], "min_count": 1}, "transport": {"samples": 128},
            "grid": {"resolution": 8}, "wall_resolution": 4, "wall_samples": 512, "seed": 1}


def hybrid_frame(browser, folder, values, settings: dict, iso: float) -> tuple[np.ndarray, str | None]:
    """The viewer's converged hybrid frame (linear radiance, (h, w, 3)) of `values` baked with
    `settings`, at `iso`, and the bake's warnings the panel shows (None: none shown)."""
    service, _, _ = serve_bake(folder, Volume(values), BakeSettings.model_validate(settings), "ball")
    with service:
        page, errors = open_page(browser, f"{service.url}/view/ball?frames=4", viewport=(320, 240))
        f = converged_frame(page, iso, "hybrid")
        warning = page.text_content("#bake-warnings") if page.is_visible("#bake-warnings") else None
        page.close()
    assert not errors, f"console errors: {errors}"
    return np.asarray(f["rgb"], np.float64).reshape(f["height"], f["width"], 3), warning


def test_viewer_shades_solid_below_as_the_negated_field(browser, tmp_path):
    d = sphere_values(16)
    negated_settings = {**SETTINGS, "isovalues": {"method": "explicit", "values": [-ISO], "min_count": 1}}
    below, no_warning = hybrid_frame(browser, tmp_path / "below", d, {**SETTINGS, "scene": {"solid": "below"}}, ISO)
    negated, _ = hybrid_frame(browser, tmp_path / "negated", -d, negated_settings, -ISO)
    inside, warning = hybrid_frame(browser, tmp_path / "inside", d, SETTINGS, ISO)
    assert no_warning is None, f"solid below: the viewer warns {no_warning!r}"
    assert warning and "scene.solid = 'below'" in warning, f"lit from inside: the viewer shows {warning!r}"
    lum = lambda f: f.mean(axis=2)
    # Where the ball lit from inside is dark (its lower half, lit by indirect light alone), solid
    # below must be as bright as the negated field.
    dark = (lum(inside) < 0.5 * lum(negated)) & (lum(negated) > 0.01)
    assert dark.sum() > 200, f"the unlit inside should darken the ball's lower half, darkens {dark.sum()} pixels"
    lit, want = lum(below)[dark].mean(), lum(negated)[dark].mean()
    print(f"\nthe ball's lower half: solid below {lit:.4g}, the negated field {want:.4g}, "
          f"lit from inside {lum(inside)[dark].mean():.4g} W/(sr m^2)")
    # Runs of the page differ by a few per cent there (0.04 % to 7 % seen); unflipped, by 90 %.
    assert abs(lit - want) < 0.2 * abs(lum(inside)[dark].mean() - want), \
        f"solid below shows {lit:.4g} where the negated field shows {want:.4g}"


def upload(page, path) -> None:
    page.set_input_files("#file", str(path))
    page.click("details summary")
    page.fill("#settings", json.dumps(TINY_SETTINGS))


def test_start_page_sends_preset_and_side_and_the_pages_say_when_a_bake_is_lit_inside(shared_server, browser, tmp_path):
    np.save(tmp_path / "ball.npy", sphere_values(16))
    client = shared_server.client()
    page, _ = open_page(browser, f"{shared_server.url}/", viewport=(1000, 700))
    page.wait_for_selector("body[data-ready='1']", timeout=15_000)
    upload(page, tmp_path / "ball.npy")
    page.select_option("#preset", "studio")
    page.select_option("#solid", "below")
    page.click("#submit")
    page.wait_for_url("**/view/**", timeout=120_000)  # no warning: straight into the viewer
    job_id = page.url.split("/view/")[1].split("?")[0]
    job = wait_until(client, job_id, done)
    assert job["settings"]["scene"]["preset"] == "studio" and job["settings"]["scene"]["solid"] == "below"
    assert job["settings"]["transport"]["samples"] == TINY_SETTINGS["transport"]["samples"], "the JSON kept"
    assert job["warnings"] == []

    page.goto(f"{shared_server.url}/")
    page.wait_for_selector("body[data-ready='1']", timeout=15_000)
    upload(page, tmp_path / "ball.npy")
    page.click("#submit")
    page.wait_for_url("**/view/**", timeout=120_000)
    page.wait_for_selector("#bake-warnings:not([hidden])", timeout=60_000)
    assert "scene.solid = 'below'" in page.text_content("#bake-warnings"), "the viewer names the setting"
    page.goto(f"{shared_server.url}/")  # and the jobs list, in the job's row
    page.wait_for_function("[...document.querySelectorAll('#jobs .warning')].some((p) => p.textContent.includes('scene.solid'))",
                           timeout=15_000)
    page.close()
