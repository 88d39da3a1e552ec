"""The viewer's own frame against a path-traced image through the same pinhole camera.

A small ball is baked (`worker.bake`) and served to the page; `worker.camera` must place world
points where the page's `illumgrid.project` does, and the page's linear frame
(`illumgrid.readFrame`) must cover the pixels `worker.image.render_image` sees and agree with its
radiance within the bake's error.
"""
from __future__ import annotations

import io

import numpy as np
import pytest

from tests.support import sphere_values
from illumgrid.service.testing import FakeJob, FakeService, fake_job
from tests.support import open_page
from illumgrid.worker.bake import BakeSettings, bake, write_bake
from illumgrid.worker.camera import default_camera, frame_offsets
from illumgrid.worker.image import luminance_error, render_image
from illumgrid.worker.levelset import extract_level_set
from illumgrid.worker.volume import Volume

pytestmark = pytest.mark.browser

WIDTH, HEIGHT = 160, 120
FRAMES = 4
ISO = 6.5  # a baked level: the grid's light there is no blend of two levels
SETTINGS = BakeSettings.model_validate({
    "isovalues": {"method": "uniform", "count": 3, "range": [4.0, 9.0]},
    "transport": {"samples": 8}, "grid": {"resolution": 12},
    "wall_resolution": 8, "wall_samples": 64, "seed": 7})
MAX_PROJECTION_PX = 0.5
MAX_COVERAGE_MISMATCH = 0.01   # mean |coverage difference| over the image
MAX_HYBRID_ERROR = 0.10        # relative RMS of luminance, the bake's (coarse) indirect light included


@pytest.fixture(scope="module")
def ball(browser, tmp_path_factory):
    """The baked ball on a page with a WIDTH x HEIGHT canvas, specular off, at ISO."""
    volume = Volume(12 - sphere_values(16), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    plan, assembled = bake(volume, SETTINGS, processes=1)
    path = tmp_path_factory.mktemp("image") / "grid.exr"
    write_bake(path, volume, plan, assembled)
    buf = io.BytesIO()
    np.save(buf, volume.values)
    service = FakeService([FakeJob(fake_job("ball", isovalues=list(plan.isovalues)),
                                   {"grid.exr": path.read_bytes(), "volume": buf.getvalue()})])
    page, errors = open_page(browser, f"{service.url}/view/ball?frames={FRAMES}")
    page.add_style_tag(content=f"#view {{ width: {WIDTH}px !important; height: {HEIGHT}px !important; }}")
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    page.evaluate("(c) => window.illumgrid.setIsovalue(c)", ISO)
    page.evaluate("window.illumgrid.setOptions({ specular: false })")
    level_set = extract_level_set(volume, ISO)
    reference = render_image(plan.scene, level_set, default_camera(plan.scene), WIDTH, HEIGHT, samples=4,
                             rng=np.random.default_rng(1), offsets=frame_offsets(FRAMES))
    yield {"page": page, "errors": errors, "scene": plan.scene, "reference": reference}
    page.close()
    service.close()


def page_frame(page, mode: str) -> dict:
    page.evaluate("(m) => window.illumgrid.setMode(m)", mode)
    page.evaluate("window.illumgrid.converged()")
    f = page.evaluate("window.illumgrid.readFrame()")
    f["rgb"] = np.asarray(f["rgb"], np.float64).reshape(f["height"], f["width"], 3)
    f["coverage"] = np.asarray(f["coverage"], np.float64).reshape(f["height"], f["width"])
    return f


def test_python_camera_projects_world_points_where_the_page_does(ball):
    scene = ball["scene"]
    lo, hi = np.asarray(scene.box_lo), np.asarray(scene.box_hi)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    points = np.concatenate([corners, lo + (hi - lo) * np.random.default_rng(0).random((24, 3))])
    got = np.asarray(ball["page"].evaluate("(p) => window.illumgrid.project(p)", points.tolist()))
    expected = default_camera(scene).project(points, WIDTH, HEIGHT)
    off = np.abs(got - expected).max()
    assert off <= MAX_PROJECTION_PX, f"the page projects world points up to {off:.3f} px from worker.camera's"
    assert not ball["errors"], f"console errors: {ball['errors']}"


def test_page_frame_covers_the_pixels_the_tracer_sees(ball):
    frame = page_frame(ball["page"], "hybrid")
    assert (frame["width"], frame["height"], frame["frames"]) == (WIDTH, HEIGHT, FRAMES), \
        f"the frame should be {WIDTH} x {HEIGHT}, {FRAMES} frames averaged, is {frame['width']} x {frame['height']}, {frame['frames']}"
    mismatch = np.abs(frame["coverage"] - ball["reference"].coverage).mean()
    assert 0.1 < ball["reference"].coverage.mean() < 0.99, "the view should show both the box and the background"
    assert mismatch <= MAX_COVERAGE_MISMATCH, f"page and tracer disagree on coverage by {mismatch:.4f} per pixel"


def test_hybrid_frame_matches_the_path_traced_image(ball):
    frame = page_frame(ball["page"], "hybrid")
    err = luminance_error(frame["rgb"], ball["reference"])
    flipped = luminance_error(frame["rgb"][::-1], ball["reference"])
    print(f"\nhybrid frame {WIDTH}x{HEIGHT}: {err:.2%} relative RMS of luminance off the traced image "
          f"({flipped:.2%} upside down)")
    assert err <= MAX_HYBRID_ERROR, f"the page's hybrid frame is {err:.2%} off the path-traced image"
    assert flipped > 3 * MAX_HYBRID_ERROR, "an upside-down frame should fail the comparison, or it shows nothing"
    assert not ball["errors"], f"console errors: {ball['errors']}"
