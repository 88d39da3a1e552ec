"""The viewer's live direct light against the bake's ray-traced direct light, in headless Chromium.

The same scene (a ball shading a bigger ball below it, a two-sided material that reflects and
transmits) is rendered per vertex by `worker.bake.render_level_set` and loaded in the page; the
page's `readDirectAt` at the tracer's vertices must agree with the tracer's `radiance_direct`: the
area light reflected (or transmitted) once, soft shadows included, `albedo/pi * E_front +
transmission/pi * E_back`.
"""
from __future__ import annotations

import io

import numpy as np
import pytest

from tests.kit.servers import FakeJob, FakeService, fake_job
from tests.kit.support import open_page
from illumgrid.worker.bake import BakeSettings, render_level_set
from illumgrid.worker.grid import GridSpec, IlluminationGrid
from illumgrid.worker.gridfile import WallSamples, write_grid
from illumgrid.worker.scene import SceneSettings, build_scene, wall_points
from illumgrid.worker.transport import TransportSettings
from illumgrid.worker.volume import Volume

pytestmark = pytest.mark.browser

ISO = 0.5
SAMPLES = 512          # light samples per vertex in each of the two reference runs
MAX_REL_RMS = 0.03     # area-weighted relative RMS error, the reference's own noise removed
SPACING = (1.0, 1.0, 1.0)
ORIGIN = (-10.0, -10.0, 0.0)
DIMS_ZYX = (30, 21, 21)


def two_balls() -> np.ndarray:
    """C-order (z, y, x) float32: f = 1 - r/R of the nearer of two balls (max of the two fields),
    a small ball hovering over a big one so the big one's top lies in its soft shadow."""
    z, y, x = np.meshgrid(*(np.arange(n) * s + o for n, s, o in zip(DIMS_ZYX, SPACING[::-1], ORIGIN[::-1])),
                          indexing="ij")
    ball = lambda cz, radius: 1 - np.sqrt(x ** 2 + y ** 2 + (z - cz) ** 2) / (2 * radius)
    return np.maximum(ball(9.0, 7.0), ball(22.0, 3.5)).astype(np.float32)


SETTINGS = BakeSettings(
    scene=SceneSettings(albedo=(0.7, 0.7, 0.7), transmission=(0.25, 0.25, 0.25), light_radiance=(12.0, 12.0, 12.0)),
    transport=TransportSettings(max_bounces=1),  # only the direct part is compared: keep paths short
)


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """A third of the area of every triangle around each vertex (world units squared)."""
    v = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    return np.bincount(faces.ravel(), np.repeat(area / 3, 3), minlength=len(vertices))


def serve_balls(browser, tmp, values, origin=ORIGIN, query=""):
    """The tracer's two runs at every vertex of `values`' level set at ISO (world origin `origin`)
    and the page on the same scene, surface drawn: (runs, page, errors, service)."""
    volume = Volume(values, SPACING, origin)
    runs = [render_level_set(volume, ISO, SETTINGS, samples=SAMPLES, rng=np.random.default_rng(seed))
            for seed in (1, 2)]
    scene = build_scene(SETTINGS.scene, *volume.bounds())
    mesh = wall_points(scene, 4)
    lo, hi = (np.asarray(b) for b in volume.bounds())
    dims = (6, 6, 8)
    spec = GridSpec(dims_xyz=dims, origin=tuple(lo), spacing=tuple((hi - lo) / (np.asarray(dims) - 1)))
    zero = np.zeros(dims[::-1] + (3,))
    isovalues = np.array([ISO - 0.1, ISO, ISO + 0.1], np.float32)
    walls = WallSamples(vertices=mesh.vertices, normals=mesh.normals, albedo=mesh.albedo, faces=mesh.faces,
                        total=np.zeros((3,) + mesh.vertices.shape), indirect=np.zeros((3,) + mesh.vertices.shape))
    write_grid(tmp / "grid.exr", IlluminationGrid.from_rgb(zero, zero, np.ones(dims[::-1]), spec), walls,
               {"method": "test"}, isovalues=isovalues, scene_json=scene.to_json(), volume=volume)
    buf = io.BytesIO()
    np.save(buf, volume.values)
    service = FakeService([FakeJob(fake_job("balls", isovalues=isovalues.tolist()),
                                   {"grid.exr": (tmp / "grid.exr").read_bytes(), "volume": buf.getvalue()})])
    page, errors = open_page(browser, f"{service.url}/view/balls{query}")
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    page.evaluate(f"window.illumgrid.setIsovalue({ISO})")
    return runs, page, errors, service


@pytest.fixture(scope="module")
def scene_page(browser, tmp_path_factory):
    """The tracer's reference at every vertex and the page on the same scene, surface drawn."""
    runs, page, errors, service = serve_balls(browser, tmp_path_factory.mktemp("direct"), two_balls())
    yield runs, page, errors
    page.close()
    service.close()


def page_direct(page, vertices, normals, **options) -> np.ndarray:
    got = page.evaluate("([p, n, o]) => Array.from(window.illumgrid.readDirectAt(p, n, null, o))",
                        [vertices.ravel().tolist(), normals.ravel().tolist(), options])
    return np.asarray(got, np.float64).reshape(-1, 3)


def relative_rms(got, reference, noise_var, weights) -> float:
    """sqrt(weighted mean squared error minus the reference's noise variance) / weighted RMS of
    the reference."""
    w = weights[:, None] / weights.sum()
    mse = (w * (got - reference) ** 2).sum() - (w * noise_var).sum()
    return float(np.sqrt(max(mse, 0.0) / (w * reference ** 2).sum()))


def test_live_direct_light_matches_ray_traced_direct_light(scene_page):
    (a, b), page, _ = scene_page
    assert np.array_equal(a.vertices, b.vertices)
    reference = 0.5 * (a.radiance_direct + b.radiance_direct).astype(np.float64)
    noise_var = (a.radiance_direct - b.radiance_direct).astype(np.float64) ** 2 / 4  # of the mean of two
    got = page_direct(page, a.vertices, a.normals)
    weights = vertex_areas(a.vertices, a.faces)
    err = relative_rms(got, reference, noise_var, weights)
    err_plain = relative_rms(got, reference, noise_var, np.ones(len(weights)))
    noise = np.sqrt((weights[:, None] * noise_var).sum() / (weights[:, None] * reference ** 2).sum())
    bias = (weights[:, None] * (got - reference)).sum() / (weights[:, None] * reference).sum()
    lit = reference.max(1) > 0.01 * reference.max()
    light = page.evaluate("window.illumgrid.state().light")
    # Vertices that see the light's centre only from behind: their direct light is transmitted.
    behind = ((np.asarray(light["centre"]) - a.vertices) * a.normals).sum(1) < 0
    tb = behind & lit
    err_behind = relative_rms(got[tb], reference[tb], noise_var[tb], weights[tb])
    bias_behind = (weights[tb, None] * (got[tb] - reference[tb])).sum() / (weights[tb, None] * reference[tb]).sum()
    print(f"\nlive vs traced direct light on {len(weights)} vertices: relative RMS error {err:.4f} "
          f"area-weighted, {err_plain:.4f} plain; reference noise {noise:.4f}; mean bias {bias:+.4f}; "
          f"transmitted only ({tb.sum()} vertices) {err_behind:.4f}, bias {bias_behind:+.4f}")
    assert lit.mean() > 0.2 and (~lit).mean() > 0.2, "the scene should have lit and unlit vertices"
    assert tb.sum() > 20, "the scene should have vertices lit through the surface"
    assert err <= MAX_REL_RMS, f"live direct light is {err:.2%} RMS off the tracer's (area-weighted)"
    assert err_plain <= MAX_REL_RMS, f"live direct light is {err_plain:.2%} RMS off the tracer's (per vertex)"
    # Few vertices, near the terminator: check the meaning (transmission/pi * E_back), not the noise.
    assert abs(bias_behind) <= 0.1, f"transmitted direct light is {bias_behind:+.1%} off the tracer's on average"


# --- at rest: the direct light's visibility traced through the mesh's BVH ---------------------------

SLIT_DIMS_ZYX = (21, 15, 21)
SLIT_ORIGIN = (-10.0, -7.0, 0.0)
BLOCK_TOP = 12.0                 # z of the block's top
SLIT_BOTTOM = 4.0                # the slit's floor
SLIT_HALF_WIDTH = 0.15           # the slit, a sample row wide, is 0.3 units across (a voxel is 1)
MAX_CREASE_REL_RMS = 0.08        # traced visibility on the slit's walls (measured 5.1 %; the maps 15.4 %)
LIGHT_SETS = 32                  # light sets the probes average (512 light points)
REST_QUERY = "?frames=1&workers=1&paths=1&restShownFrom=1"


def slit_block() -> np.ndarray:
    """C-order (z, y, x) float32: a block filling the volume's floor, cut from its top by a slit
    narrower than a voxel (f falls below 0.5 on the sample row x = 0 only, from z = SLIT_BOTTOM
    up; f falls by 1/12 per unit out of the solid). Seen from the slit's walls, the light is hidden
    by the opposite wall, 0.3 units away: within the shadow maps' acne bias."""
    z, y, x = np.meshgrid(*(np.arange(n) * s + o for n, s, o in zip(SLIT_DIMS_ZYX, SPACING[::-1], SLIT_ORIGIN[::-1])),
                          indexing="ij")
    block = 0.5 + (BLOCK_TOP - z) / 12.0
    slit = 0.5 + np.maximum(np.abs(x) - SLIT_HALF_WIDTH, SLIT_BOTTOM - z) / 12.0
    return np.minimum(block, slit).astype(np.float32)


@pytest.fixture(scope="module")
def crease_page(browser, tmp_path_factory):
    """The tracer's reference on the slit block and the page on it, at rest with its estimate
    shown (so its BVH is on the GPU)."""
    runs, page, errors, service = serve_balls(browser, tmp_path_factory.mktemp("crease"), slit_block(),
                                              SLIT_ORIGIN, REST_QUERY)
    page.wait_for_function("window.illumgrid.state().rest?.shownPasses >= 1", timeout=120_000, polling=200)
    yield runs, page, errors
    page.close()
    service.close()


def test_traced_visibility_shades_a_slit_as_the_tracer_does(crease_page):
    """On the walls of a slit narrower than a voxel the shadow maps misjudge how much of the light
    the opposite wall hides (their texels and acne guards are as wide as the slit); the same direct
    light with visibility traced through the page's BVH agrees with the tracer there and elsewhere."""
    (a, b), page, errors = crease_page
    reference = 0.5 * (a.radiance_direct + b.radiance_direct).astype(np.float64)
    noise_var = (a.radiance_direct - b.radiance_direct).astype(np.float64) ** 2 / 4
    weights = vertex_areas(a.vertices, a.faces)
    maps = page_direct(page, a.vertices, a.normals, sets=LIGHT_SETS)
    traced = page_direct(page, a.vertices, a.normals, sets=LIGHT_SETS, traced=True)
    # The slit's walls below its mouth (where the light is partly hidden), not its floor's corners.
    z = a.vertices[:, 2]
    crease = (np.abs(a.vertices[:, 0]) < 2 * SLIT_HALF_WIDTH) & (z > SLIT_BOTTOM + 0.5) & (z < BLOCK_TOP - 1.0)
    err = {name: (relative_rms(got, reference, noise_var, weights),
                  relative_rms(got[crease], reference[crease], noise_var[crease], weights[crease]))
           for name, got in (("maps", maps), ("traced", traced))}
    excess = {name: (weights[crease, None] * (got[crease] - reference[crease])).sum()
              / (weights[crease, None] * reference[crease]).sum() for name, got in (("maps", maps), ("traced", traced))}
    print(f"\ndirect light against the tracer's on {len(weights)} vertices ({crease.sum()} in the slit): "
          + "; ".join(f"{k} {v[0]:.4f} all, {v[1]:.4f} slit (mean excess {excess[k]:+.4f})" for k, v in err.items()))
    assert crease.sum() > 20, "the scene should have a slit"
    assert err["traced"][0] <= MAX_REL_RMS, f"traced direct light is {err['traced'][0]:.2%} RMS off the tracer's"
    assert err["traced"][1] <= MAX_CREASE_REL_RMS, f"traced direct light is {err['traced'][1]:.2%} RMS off in the slit"
    assert err["maps"][1] > 1.5 * MAX_CREASE_REL_RMS, f"the shadow maps should err in the slit ({err['maps'][1]:.2%})"
    assert not errors, errors


def test_direct_light_is_traced_only_while_the_view_rests(crease_page):
    """At rest with the estimate shown the frame traces its visibility; an orbit's frames and a new
    isovalue's use the shadow maps (sliding stays as fast as the baked view), and the view at rest
    traces again."""
    _, page, errors = crease_page
    state = lambda: page.evaluate("window.illumgrid.state().directVisibility")
    page.evaluate("window.illumgrid.converged()")
    assert state() == "traced", "the view at rest should trace its direct light"
    page.evaluate("window.illumgrid.setCamera({azimuth: 0.4}, {until: 'drawn'})")
    assert state() == "shadow maps", "an orbit's frame should use the shadow maps"
    page.evaluate("window.illumgrid.converged()")
    assert state() == "traced", "the view at rest after an orbit should trace again"
    page.evaluate(f"window.illumgrid.setIsovalue({ISO + 0.02}, {{until: 'drawn'}})")
    assert state() == "shadow maps", "a new isovalue's frame should use the shadow maps"
    assert not errors, errors
