"""The page's scene (web/light/scene.js `readScene` over web/page/loader.js) against `worker.scene.Scene`,
the one schema, for a baked file; a scene the page cannot read is an error on its screen."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tests.kit.servers import FakeJob, fake_job
from illumgrid.worker.bake import BakeSettings
from illumgrid.worker.gridfile import read_grid, write_grid
from illumgrid.worker.scene import Scene
from illumgrid.worker.volume import Volume
from tests.kit.support import npy_bytes, open_page, serve_bake, sphere_values

pytestmark = pytest.mark.browser

# Off every default, and up along +y, so a default or a guessed field would show.
SETTINGS = BakeSettings.model_validate({
    "isovalues": {"method": "uniform", "count": 2, "range": [4.0, 7.0]},
    "transport": {"samples": 2}, "grid": {"resolution": 6}, "wall_resolution": 2, "wall_samples": 8,
    "scene": {"up": "+y", "light_size": 0.4, "light_radiance": [12.0, 9.0, 6.0],
              "albedo": [0.6, 0.5, 0.4], "transmission": [0.1, 0.2, 0.3]}})

READ = """async (id) => {
      const { loadJobData } = await import('/web/page/loader.js');
      const { readScene } = await import('/web/light/scene.js');
      return readScene((await loadJobData(id, () => {})).scene);
    }"""


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    volume = Volume(12 - sphere_values(12), (1.0, 0.5, 2.0), (-3.0, 1.0, 0.5))
    folder = tmp_path_factory.mktemp("scene")
    service, plan, path = serve_bake(folder, volume, SETTINGS, "baked")
    with service:
        yield {"service": service, "path": path, "volume": volume}


def test_page_reads_every_scene_field_it_uses_as_the_bake_wrote_it(browser, baked):
    scene = Scene.from_json(read_grid(baked["path"]).scene_json)
    page, errors = open_page(browser, f"{baked['service'].url}/view/baked")
    got = page.evaluate(READ, "baked")
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    shown = page.evaluate("window.illumgrid.state()")
    page.close()
    light = scene.light
    want = {
        "up": scene.up, "depth": scene.forward,
        "light": {"corner": light.corner, "edgeU": light.u, "edgeV": light.v, "normal": light.normal,
                  "area": light.area, "radiance": light.radiance,
                  "centre": tuple(np.add(light.corner, np.add(light.u, light.v) / 2))},
        "material": {"albedo": scene.object.albedo, "transmission": scene.object.transmission},
    }
    assert set(got) == {"up", "depth", "light", "material", "solidSign"}, f"the page's scene has fields {sorted(got)}"
    assert got["solidSign"] == 1, "the object above the isovalue (scene.solid 'above')"
    assert set(got["light"]) == set(want["light"]), f"the page's light has fields {sorted(got['light'])}"
    for key in ("up", "depth"):
        np.testing.assert_allclose(got[key], want[key], rtol=1e-12, err_msg=f"scene {key}")
    for group in ("light", "material"):
        for key, value in want[group].items():
            np.testing.assert_allclose(got[group][key], value, rtol=1e-12, err_msg=f"scene {group}.{key}")
            np.testing.assert_allclose(shown[group][key], value, rtol=1e-12, err_msg=f"the viewer's {group}.{key}")
    np.testing.assert_allclose(got["light"]["radiance"], (12.0, 9.0, 6.0),
                               err_msg="the bake's own light, not a default")
    assert not errors, f"console errors: {errors}"


@pytest.mark.parametrize("scene_json, says", [
    ('{"up": [0, 0, 1', "scene attribute is not JSON"),
    ("without light", "has no light"),
    ("light without radiance", "has no light.radiance"),
    ("object without albedo", "has no object.albedo"),
])
def test_a_scene_the_page_cannot_read_is_an_error_on_screen(browser, baked, tmp_path, scene_json, says):
    """No alias, no fallback light: the viewer stops with a message naming what it could not read."""
    gf = read_grid(baked["path"])
    broken = json.loads(gf.scene_json)
    if scene_json == "without light":
        del broken["light"]
    elif scene_json == "light without radiance":
        del broken["light"]["radiance"]
    elif scene_json == "object without albedo":
        broken["object"] = {"reflectance": [0.5, 0.5, 0.5], "transmission": [0, 0, 0]}
    text = scene_json if scene_json.startswith("{") else json.dumps(broken)
    path = write_grid(tmp_path / "broken.exr", gf.grid, gf.walls, dict(gf.bake_meta), isovalues=gf.isovalues,
                      scene_json=text, volume=baked["volume"], levels=gf.levels)
    service = baked["service"]
    service.jobs["broken"] = FakeJob(fake_job("broken", isovalues=list(gf.isovalues)),
                                     {"grid.exr": path.read_bytes(), "volume": npy_bytes(baked["volume"].values)})
    page, _ = open_page(browser, f"{service.url}/view/broken")
    page.wait_for_selector("body[data-state='error']", timeout=60_000)
    shown = page.inner_text("#status")
    page.close()
    assert says in shown, f"the page should say the scene {says}, says {shown!r}"
