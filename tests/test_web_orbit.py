"""The viewer's orbit controls (web/page/ui.js `bindOrbit` over web/draw/camera.js `OrbitCamera`) driven by
real mouse input in headless Chromium: a drag orbits by 3 radians per canvas height, a shift drag
pans so the point under the pointer follows it, the wheel zooms by exp(deltaY / 1000), and the
view's reset undoes them; each checked against `worker.ruler.camera.orbit_camera`'s projection."""
from __future__ import annotations

import numpy as np
import pytest

from illumgrid.worker.bake import BakeSettings
from illumgrid.worker.ruler.camera import ELEVATION_RAD, orbit_camera
from illumgrid.worker.volume import Volume
from tests.kit.support import open_page, serve_bake, sphere_values

pytestmark = pytest.mark.browser

WIDTH, HEIGHT = 320, 240
MAX_OFF_PX = 0.5
SETTINGS = BakeSettings.model_validate({
    "isovalues": {"method": "uniform", "count": 2, "range": [4.0, 7.0]},
    "transport": {"samples": 2}, "grid": {"resolution": 6}, "wall_resolution": 2, "wall_samples": 8})


@pytest.fixture(scope="module")
def orbit_page(browser, tmp_path_factory):
    volume = Volume(12 - sphere_values(12), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    service, plan, _ = serve_bake(tmp_path_factory.mktemp("orbit"), volume, SETTINGS, "orbit")
    with service:
        page, errors = open_page(browser, f"{service.url}/view/orbit")
        page.add_style_tag(content=f"#view {{ width: {WIDTH}px !important; height: {HEIGHT}px !important; }}")
        page.wait_for_selector("body[data-ready='1']", timeout=60_000)
        page.evaluate("window.illumgrid.resetView()")
        yield page, plan.scene, errors
        page.close()


def drag(page, dx: float, dy: float, shift: bool = False) -> None:
    """Press the left button at the canvas's centre, move by (dx, dy) CSS pixels in steps, release."""
    box = page.locator("#view").bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    if shift:
        page.keyboard.down("Shift")
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + dx, y + dy, steps=5)
    page.mouse.up()
    if shift:
        page.keyboard.up("Shift")
    page.evaluate("window.illumgrid.settled()")


def probe_points(scene) -> np.ndarray:
    """The box's corners and centre, world xyz."""
    lo, hi = np.asarray(scene.box_lo), np.asarray(scene.box_hi)
    corners = [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    return np.array(corners + [(lo + hi) / 2])


def projected(page, points) -> np.ndarray:
    page.evaluate("window.illumgrid.settled()")
    return np.asarray(page.evaluate("(p) => window.illumgrid.project(p)", points.tolist()))


def orbit(scene, **kw):
    return orbit_camera(scene.box_lo, scene.box_hi, scene.up, scene.forward, **kw)


def test_a_drag_orbits_by_three_radians_per_canvas_height(orbit_page):
    page, scene, errors = orbit_page
    points = probe_points(scene)
    page.evaluate("window.illumgrid.resetView()")
    np.testing.assert_allclose(projected(page, points), orbit(scene).project(points, WIDTH, HEIGHT), atol=MAX_OFF_PX,
                               err_msg="the reset view should be orbit_camera's default")
    drag(page, 48, -24)
    want = orbit(scene, azimuth=-3 * 48 / HEIGHT, elevation=ELEVATION_RAD - 3 * 24 / HEIGHT)
    off = np.abs(projected(page, points) - want.project(points, WIDTH, HEIGHT)).max()
    assert off <= MAX_OFF_PX, f"after the drag the box's corners are {off:.2f} px from orbit_camera's"
    assert not errors, errors


def test_a_shift_drag_pans_the_point_under_the_pointer_along_with_it(orbit_page):
    page, scene, errors = orbit_page
    page.evaluate("window.illumgrid.resetView()")
    centre = probe_points(scene)[-1:]
    before = projected(page, centre)[0]
    drag(page, 30, 20, shift=True)
    moved = projected(page, centre)[0] - before
    np.testing.assert_allclose(moved, [30, 20], atol=MAX_OFF_PX, err_msg="the box's centre should follow the pointer")
    assert not errors, errors


def test_the_wheel_zooms_by_exp_of_its_delta_and_reset_undoes_it(orbit_page):
    page, scene, errors = orbit_page
    points = probe_points(scene)
    page.evaluate("window.illumgrid.resetView()")
    default = orbit(scene)
    distance = float(np.linalg.norm(default.eye - default.target))
    box = page.locator("#view").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.wheel(0, 200)
    want = orbit(scene, distance=distance * np.exp(0.2))
    off = np.abs(projected(page, points) - want.project(points, WIDTH, HEIGHT)).max()
    assert off <= MAX_OFF_PX, \
        f"after the wheel the box's corners are {off:.2f} px from a camera {np.exp(0.2):.3f}x as far"
    page.click("#reset-view")
    np.testing.assert_allclose(projected(page, points), default.project(points, WIDTH, HEIGHT), atol=MAX_OFF_PX,
                               err_msg="the reset button should bring the default view back")
    assert not errors, errors
