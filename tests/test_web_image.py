"""The viewer's own frame against a path-traced image through the same pinhole camera.

A small ball is baked (`worker.bake`) and served to the page; `worker.ruler.camera` must place world
points where the page's `illumgrid.project` does, and the page's linear frame
(`illumgrid.readFrame`) must cover the pixels `worker.ruler.image.render_image` sees and agree with its
radiance within the bake's error. A half ball open towards the camera checks the inner side of
an open surface against the traced image.
"""
from __future__ import annotations

import io

import numpy as np
import pytest

from tests.kit.support import sphere_values
from tests.kit.servers import FakeJob, FakeService, fake_job
from tests.kit.support import open_page
from illumgrid.worker.bake import BakeSettings, write_bake
from illumgrid.worker.driver import bake
from illumgrid.worker.ruler.camera import default_camera, frame_offsets, orbit_camera
from illumgrid.worker.ruler.accuracy import luminance
from illumgrid.worker.ruler.image import first_drawn_hit, luminance_error, render_image
from illumgrid.worker.levelset import extract_level_set
from illumgrid.worker.scene import scene_geometry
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
MAX_INNER_OFF = 0.05           # mean luminance of an open surface's inner side, fraction of the image's mean
DISH_ELEVATION = 1.0           # radians: the camera looks into a bowl open towards the light
DISH_SHOWN = (0.35, 0.8)       # failure case: the share of the traced light its inner side shows (0.55)


def baked_page(browser, folder, volume: Volume, elevation: float | None = None) -> dict:
    """`volume` baked with SETTINGS on a page with a WIDTH x HEIGHT canvas, specular off, at ISO,
    and its path-traced reference image; the page's default camera, or its orbit lifted to
    `elevation` (radians)."""
    plan, assembled = bake(volume, SETTINGS, processes=1)
    path = folder / "grid.exr"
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
    camera = default_camera(plan.scene)
    if elevation is not None:
        page.evaluate("(e) => window.illumgrid.setCamera({ elevation: e })", elevation)
        scene = plan.scene
        camera = orbit_camera(scene.box_lo, scene.box_hi, scene.up, scene.forward, elevation=elevation)
    reference = render_image(plan.scene, level_set, camera, WIDTH, HEIGHT, samples=4,
                             rng=np.random.default_rng(1), offsets=frame_offsets(FRAMES))
    return {"page": page, "errors": errors, "scene": plan.scene, "reference": reference, "service": service,
            "level_set": level_set, "camera": camera}


@pytest.fixture(scope="module")
def ball(browser, tmp_path_factory):
    """The baked ball (closed, inside the volume)."""
    baked = baked_page(browser, tmp_path_factory.mktemp("image"), Volume(12 - sphere_values(16), (1.0, 1.0, 1.0),
                                                                          (0.0, 0.0, 0.0)))
    yield baked
    baked["page"].close()
    baked["service"].close()


@pytest.fixture(scope="module")
def bowl(browser, tmp_path_factory):
    """A ball centred on the volume's front face: the level set is a half sphere open towards
    the camera, whose inner side the camera sees through the opening."""
    k, j, i = np.mgrid[0:16, 0:16, 0:16].astype(np.float32)
    values = 12 - np.sqrt((i - 7.5) ** 2 + j ** 2 + (k - 7.5) ** 2)
    baked = baked_page(browser, tmp_path_factory.mktemp("bowl"), Volume(values, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0)))
    yield baked
    baked["page"].close()
    baked["service"].close()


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
    assert off <= MAX_PROJECTION_PX, f"the page projects world points up to {off:.3f} px from worker.ruler.camera's"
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


@pytest.fixture(scope="module")
def dish(browser, tmp_path_factory):
    """A ball centred on the volume's top face: a bowl open towards the light, seen from above."""
    k, j, i = np.mgrid[0:16, 0:16, 0:16].astype(np.float32)
    values = 12 - np.sqrt((i - 7.5) ** 2 + (j - 7.5) ** 2 + (k - 15) ** 2)
    baked = baked_page(browser, tmp_path_factory.mktemp("dish"), Volume(values, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0)),
                       elevation=DISH_ELEVATION)
    yield baked
    baked["page"].close()
    baked["service"].close()


def inner_side_pixels(baked) -> np.ndarray:
    """(H, W) bool: pixels whose centre sees the level set from its inner side (the side its
    normals point away from), the first surface the page draws there."""
    ls, scene = baked["level_set"], baked["scene"]
    origins, directions = baked["camera"].rays(WIDTH, HEIGHT)
    o, d = origins.reshape(-1, 3), directions.reshape(-1, 3)
    geometry = scene_geometry(scene, ls.vertices, ls.faces)
    prim, _ = first_drawn_hit(geometry, scene, o, d)
    first_object = int(np.flatnonzero(geometry.material == geometry.materials.index("object"))[0])
    on_object = prim >= first_object
    face = ls.faces[np.maximum(prim - first_object, 0)]
    outward = ls.normals[face].sum(axis=1)
    inner = on_object & (np.einsum("nc,nc->n", outward, d) > 0)
    return inner.reshape(HEIGHT, WIDTH)


@pytest.mark.parametrize("mode", ["hybrid", "grid"])
def test_inner_side_of_an_open_surface_takes_no_baked_light_of_its_outer_side(bowl, mode):
    """The bake samples outer sides only; seen through the opening, the bowl's inside is dark in the
    traced image (its opening faces the open front of the box), and must not show the light baked
    for its outer side (it showed 0.66 of the image's mean luminance where the tracer sees 0.017)."""
    frame = page_frame(bowl["page"], mode)
    inner = inner_side_pixels(bowl)
    ref = bowl["reference"]
    Y, Yref = luminance(frame["rgb"]), luminance(ref.radiance)
    scale = Yref[ref.coverage > 0].mean()
    shown, traced = Y[inner].mean() / scale, Yref[inner].mean() / scale
    print(f"\nbowl's inner side, {inner.sum()} pixels, {mode}: page {shown:.3f}, traced {traced:.3f} of the image's mean")
    assert inner.sum() >= 200, f"the camera should see the bowl's inner side, sees {inner.sum()} pixels of it"
    assert abs(shown - traced) <= MAX_INNER_OFF, \
        f"the inner side shows {shown:.3f} of the image's mean luminance in {mode} mode, the traced image {traced:.3f}"
    assert not bowl["errors"], f"console errors: {bowl['errors']}"


def test_failure_case_an_opening_that_faces_the_light_shows_the_inner_side_only_its_direct_light(dish):
    """Light bounced in through an opening reaches the inner side in the tracer; no baked sample
    holds it, so the page shows the direct part alone (hybrid: 0.55 of the traced luminance when
    measured) and nothing in grid mode. docs/accuracy.md, "Image-space error"."""
    inner = inner_side_pixels(dish)
    ref = dish["reference"]
    traced = luminance(ref.radiance)[inner].mean()
    shown = {m: luminance(page_frame(dish["page"], m)["rgb"])[inner].mean() / traced for m in ("hybrid", "grid")}
    print(f"\ndish open to the light, {inner.sum()} inner pixels: hybrid {shown['hybrid']:.2f}, grid {shown['grid']:.2f} "
          "of the traced luminance")
    assert inner.sum() >= 200, f"the camera should see the dish's inner side, sees {inner.sum()} pixels of it"
    assert DISH_SHOWN[0] <= shown["hybrid"] <= DISH_SHOWN[1], \
        f"the inner side shows {shown['hybrid']:.2f} of the traced luminance, expected {DISH_SHOWN} (its direct light)"
    assert shown["grid"] <= 0.05, f"grid mode should show the inner side dark, shows {shown['grid']:.2f} of the traced"
    assert not dish["errors"], f"console errors: {dish['errors']}"
