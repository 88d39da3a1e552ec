"""The walls as the page draws them against `worker.ruler.shade` (what the accuracy figures measure),
in headless Chromium."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import binary_dilation, binary_erosion

from tests.kit.servers import FakeService
from illumgrid.worker.ruler.accuracy import luminance
from illumgrid.worker.bake import BakeSettings
from illumgrid.worker.ruler.camera import default_camera, frame_offsets
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.ruler.image import first_drawn_hit, on_light
from illumgrid.worker.levelset import extract_level_set
from illumgrid.worker.scene import scene_geometry
from illumgrid.worker.ruler.shade import interpolate_walls, wall_colours_at
from illumgrid.worker.volume import Volume
from tests.kit.support import converged_frame, open_page, serve_bake, sphere_values

pytestmark = pytest.mark.browser

WIDTH, HEIGHT = 96, 72
FRAMES = 4
HELD_OUT = 5.3  # between the baked 4.0 and 6.5
SETTINGS = BakeSettings.model_validate({
    "isovalues": {"method": "uniform", "count": 3, "range": [4.0, 9.0]},
    "transport": {"samples": 4}, "grid": {"resolution": 8},
    "wall_resolution": 6, "wall_samples": 32, "seed": 3})
MAX_WALL_OFF = 0.01  # relative, per pixel: the frame's half floats and rasterisation at edges


def shown_on_walls(scene, level_set, grid_file, isovalue, camera) -> tuple[np.ndarray, np.ndarray]:
    """What `worker.ruler.shade` says grid mode shows on the walls at every pixel's frame sample points:
    `wall_colours_at` at `isovalue`, `interpolate_walls` at the wall point each sample point sees.

    Returns the pixels' mean radiance (H, W, 3) and a mask (H, W) of the pixels whose every
    sample point, and every neighbour's, sees the same wall (off the light)."""
    origins, directions = camera.rays(WIDTH, HEIGHT, frame_offsets(FRAMES))
    o, d = origins.reshape(-1, 3), directions.reshape(-1, 3)
    geometry = scene_geometry(scene, level_set.vertices, level_set.faces)
    prim, x = first_drawn_hit(geometry, scene, o, d)
    names = geometry.materials.names
    material = np.where(prim >= 0, geometry.material.take(np.maximum(prim, 0)), -1)
    wall = np.full(len(o), -1)
    for k, w in enumerate(scene.walls):
        wall[material == names.index(w.name)] = k
    wall[(wall == scene.walls.index(scene.wall("ceiling"))) & on_light(scene, x)] = -1
    colours = wall_colours_at(grid_file.walls.total, grid_file.isovalues, isovalue)
    radiance = np.zeros((len(o), 3))
    st = np.zeros((len(o), 2))
    for k, w in enumerate(scene.walls):
        st[wall == k] = w.coordinates(x[wall == k])
    seen = wall >= 0
    radiance[seen] = interpolate_walls(colours, wall[seen], st[seen])
    wall = wall.reshape(HEIGHT, WIDTH, FRAMES)
    same = (wall[..., :1] == wall).all(axis=2) & (wall[..., 0] >= 0)
    # A pixel beside another wall, the light or the object may be drawn with a neighbour's sample.
    return radiance.reshape(HEIGHT, WIDTH, FRAMES, 3).mean(axis=2), binary_erosion(same, np.ones((3, 3)))


def grid_frame(browser, tmp_path, volume, name: str, size: tuple[int, int], frames: int):
    """The page's converged linear frame in grid mode at `HELD_OUT`, `size` (width, height) CSS
    pixels, of `volume` baked with `SETTINGS`: (plan, grid file path, rgb (height, width, 3), the
    frame as read, console errors)."""
    width, height = size
    service, plan, path = serve_bake(tmp_path, volume, SETTINGS, name)
    with service:
        page, errors = open_page(browser, f"{service.url}/view/{name}?frames={frames}")
        page.add_style_tag(content=f"#view {{ width: {width}px !important; height: {height}px !important; }}")
        f = converged_frame(page, HELD_OUT, "grid")
        page.close()
    return plan, path, np.asarray(f["rgb"], np.float64).reshape(height, width, 3), f, errors


def test_page_draws_the_walls_that_worker_shade_measures(browser, tmp_path):
    """Grid mode at a held-out isovalue: every wall pixel of the page's linear frame equals the
    baked wall colours mixed in value (`wall_colours_at`) and read at the pixel's wall points
    (`interpolate_walls`): no smoothing or blend of the page's own on top of the bake's (the
    page's former step of neighbour averaging at weight 0.5 put them up to 6 % apart, median 1.2 %)."""
    volume = Volume(12 - sphere_values(16), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    plan, path, rgb, f, errors = grid_frame(browser, tmp_path, volume, "walls", (WIDTH, HEIGHT), FRAMES)
    assert (f["width"], f["height"]) == (WIDTH, HEIGHT), f"the frame is {f['width']} x {f['height']}"
    want, walls = shown_on_walls(plan.scene, extract_level_set(volume, HELD_OUT), read_grid(path),
                                 HELD_OUT, default_camera(plan.scene))
    assert walls.sum() > 0.15 * walls.size, f"the view should show the walls, shows {walls.sum()} wall pixels"
    off = np.abs(rgb[walls] - want[walls]) / want[walls].max(axis=1, keepdims=True)
    print(f"\nwalls in grid mode at {HELD_OUT}: {walls.sum()} pixels, page off worker.ruler.shade by "
          f"median {np.median(off):.2e}, max {off.max():.2e}")
    assert off.max() <= MAX_WALL_OFF, \
        f"the page's walls differ from worker.ruler.shade's by up to {off.max():.2%} (median {np.median(off):.2%})"
    assert not errors, f"console errors: {errors}"


MIX = """async ([levels, n, isovalues, isos]) => {
      const m = await import('/web/draw/render.js');
      return isos.map((c) => Array.from(m.wallColoursAt(Float32Array.from(levels), n, isovalues, c)));
    }"""


def test_page_mixes_wall_levels_in_value_as_the_shading_code_does(browser):
    """The walls' colours between baked levels: the page's monotone cubic equals
    `worker.ruler.shade.wall_colours_at` (what the accuracy figures measure), passes through every baked
    level, stays within the two levels around it, and is clamped outside their range."""
    rng = np.random.default_rng(7)
    isovalues = np.array([1.3, 12.6, 20.0, 91.6, 102.9, 160.0])
    n = 40
    steps = rng.uniform(-0.2, 1.0, (len(isovalues), n))  # rising mostly, some turning points
    levels = np.cumsum(steps, axis=0).astype(np.float32)
    isos = [0.0, 1.3, 5.0, 12.6, 15.0, 50.0, 91.6, 95.0, 130.0, 160.0, 400.0]
    with FakeService() as service:
        page, _ = open_page(browser, service.url + "/view/none")
        got = np.asarray(page.evaluate(MIX, [levels.ravel().tolist(), n, isovalues.tolist(), isos]))
        page.close()
    want = np.array([wall_colours_at(levels[:, :, None], isovalues, c)[:, 0] for c in isos])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    for c, row in zip(isos, want):
        l = int(np.clip(np.searchsorted(isovalues, c) - 1, 0, len(isovalues) - 2))
        lo, hi = np.minimum(levels[l], levels[l + 1]), np.maximum(levels[l], levels[l + 1])
        assert np.all(row >= lo - 1e-6) and np.all(row <= hi + 1e-6), f"overshoots between levels at {c}"
        if c in isovalues:
            np.testing.assert_allclose(row, levels[list(isovalues).index(c)], atol=1e-6)
    np.testing.assert_allclose(want[0], levels[0], atol=1e-6)  # clamped below and above
    np.testing.assert_allclose(want[-1], levels[-1], atol=1e-6)
    linear = levels[3] + (95.0 - 91.6) / (102.9 - 91.6) * (levels[4] - levels[3])
    assert np.abs(want[7] - linear).max() > 1e-3, "a cubic, not the linear mix"


OUTLINE_SIZE = (320, 240)  # as the image measure's pictures: the outline moved by a fraction of a pixel
OUTLINE_FRAMES = 16
# sample points on the light, page against tracer, at any pixel: SwiftShader's rasteriser places
# the outline to within 1/16 pixel (measured here: the two long edges one sample off along their
# length, both the same way), so an outline pixel may gain or lose one
MAX_POINTS_OFF = 1


def points_on_light(Y: np.ndarray, traced: np.ndarray, Le: float, frames: int) -> np.ndarray:
    """How many of a pixel's `frames` sample points show the light, from the page's luminance Y
    (H, W): the pixel mixes Le with the wall behind, read as the median of the pixels within two
    of it where the tracer finds no light; 0 far from the light (H, W)."""
    shown = np.zeros(Y.shape)
    near = binary_dilation(traced > 0, np.ones((5, 5)))
    for i, j in zip(*np.nonzero(near)):
        window = (slice(max(i - 2, 0), i + 3), slice(max(j - 2, 0), j + 3))
        wall = Y[window][traced[window] == 0]
        W = float(np.median(wall)) if len(wall) else 0.0
        shown[i, j] = np.rint((Y[i, j] - W) / (Le - W) * frames)
    return shown


def test_page_draws_the_light_where_the_tracer_sees_it(browser, tmp_path):
    """Grid mode: at every pixel the page's frame shows the light quad at as many of its sample
    points as `first_drawn_hit` with `on_light` finds there (what the image measure leaves out),
    to within the rasteriser's one point at the outline. The page's quad, moved 1e-3 of its edge
    off the ceiling against depth fighting, drew its outline 0.04 pixel lower at 320x240: two
    points off along the far edge (the folded demo's picture showed the same)."""
    width, height = OUTLINE_SIZE
    volume = Volume(12 - sphere_values(16), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    plan, _, rgb, _, errors = grid_frame(browser, tmp_path, volume, "light", OUTLINE_SIZE, OUTLINE_FRAMES)
    scene = plan.scene
    camera = default_camera(scene)
    origins, directions = camera.rays(width, height, frame_offsets(OUTLINE_FRAMES))
    level_set = extract_level_set(volume, HELD_OUT)
    geometry = scene_geometry(scene, level_set.vertices, level_set.faces)
    prim, x = first_drawn_hit(geometry, scene, origins.reshape(-1, 3), directions.reshape(-1, 3))
    material = np.where(prim >= 0, geometry.material.take(np.maximum(prim, 0)), -1)
    names = geometry.materials.names
    traced = (material == names.index("light")) | ((material == names.index("ceiling")) & on_light(scene, x))
    traced = traced.reshape(height, width, OUTLINE_FRAMES).sum(axis=2)
    edge = (traced > 0) & (traced < OUTLINE_FRAMES)
    shown = points_on_light(luminance(rgb), traced, float(luminance(np.asarray(scene.light.radiance))),
                            OUTLINE_FRAMES)
    off = np.abs(shown - traced)
    print(f"\nlight: {int((traced > 0).sum())} pixels, {int(edge.sum())} on its outline; the page's count of sample "
          f"points on it differs at {int((off > 0).sum())} pixels, by at most {off.max():.0f}")
    assert edge.sum() > 20, f"the view should show the light's outline, shows {edge.sum()} pixels of it"
    assert off.max() <= MAX_POINTS_OFF, \
        f"the page's light covers {off.max():.0f} sample points more or fewer than the tracer's at a pixel"
    assert not errors, f"console errors: {errors}"
