"""Which side of the isovalue is the object, and the scene presets: a distance field (low inside a
ball) baked as it comes is lit from inside and says so, `scene.solid = "below"` lights it as the
negated field is lit; the warning reaches the job's status over HTTP; the `studio` preset's name
and walls reach the grid file (read back with OpenEXR)."""
from __future__ import annotations

import json

import numpy as np
import OpenEXR
import pytest

from illumgrid.cli.main import main
from illumgrid.worker.ruler.accuracy import luminance
from illumgrid.worker.bake import BakeSettings, assemble, illuminate_all, plan_bake
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.scene import GREY, RED, AreaLight, SceneSettings
from illumgrid.worker.unlit import UNLIT_FRACTION, facing_light_radiance
from illumgrid.worker.volume import Volume
from tests.kit.support import TINY_SETTINGS, done, submit, sphere_values, wait_until

# Closed spheres of radius 4 to 9 voxels in a 24^3 volume, paths enough for a mean within ~2 %.
BALL = {"isovalues": {"method": "explicit", "values": [4.5, 6.5, 8.5]}, "transport": {"samples": 16},
        "grid": {"resolution": 12}, "wall_resolution": 4, "wall_samples": 16, "seed": 3}


def baked(values: np.ndarray, settings: dict):
    """Level results and assembled metadata of `values` (unit spacing) baked with `settings`."""
    volume = Volume(values)
    plan = plan_bake(volume, BakeSettings.model_validate(settings))
    results = illuminate_all(volume, plan, processes=1)
    return results, assemble(volume, plan, results).meta


def mean_luminance(results) -> float:
    return float(np.mean(luminance(np.concatenate([r.total for r in results]))))


def test_facing_light_radiance_matches_quadrature_over_the_light():
    light = AreaLight.rect((0.2, 0.1, 3.0), (0.0, 0.8, 0.0), (1.5, 0.0, 0.0), (2.0, 3.0, 4.0))
    assert light.normal[2] < 0  # emits downwards
    points = np.random.default_rng(0).uniform((-1.0, -1.0, 0.5), (3.0, 2.0, 2.9), (40, 3))
    s = (np.arange(400) + 0.5) / 400
    ss, tt = np.meshgrid(s, s, indexing="ij")
    y = np.asarray(light.corner) + ss.reshape(-1, 1) * light.u + tt.reshape(-1, 1) * light.v
    d = y[None] - points[:, None]  # point -> light, the point's normal +z, the light's -z
    r2 = np.sum(d * d, axis=2)
    cos = d[..., 2] / np.sqrt(r2)
    F = np.sum(cos * cos / r2, axis=1) * light.area / s.size ** 2 / np.pi
    want = F[:, None] * np.asarray(light.radiance) * 0.5
    got = facing_light_radiance(light, points, (0.5, 0.5, 0.5))
    np.testing.assert_allclose(got, want, rtol=1e-4, err_msg="closed form against a 400^2 midpoint rule")
    below_huge = AreaLight.rect((-1e4, -1e4, 1.0), (0, 2e4, 0), (2e4, 0, 0), (1.0, 1.0, 1.0))
    np.testing.assert_allclose(facing_light_radiance(below_huge, [[0.0, 0.0, 0.0]], 0.7), 0.7, rtol=1e-3,
                               err_msg="under an infinite light the surface reflects albedo * Le")


def test_distance_field_warns_as_baked_and_solid_below_lights_it_as_the_negated_field():
    d = sphere_values(24)
    inside, meta = baked(d, BALL)
    assert len(meta["warnings"]) == 1, meta["warnings"]
    assert "scene.solid = 'below'" in meta["warnings"][0]
    assert all(f < UNLIT_FRACTION for f in meta["lit_fractions"]), meta["lit_fractions"]

    below, meta_below = baked(d, {**BALL, "scene": {"solid": "below"}})
    negated, meta_negated = baked(-d, {**BALL, "isovalues": {"method": "explicit", "values": [-8.5, -6.5, -4.5]}})
    assert meta_below["warnings"] == [] and meta_negated["warnings"] == []
    lit, reference, dark = mean_luminance(below), mean_luminance(negated), mean_luminance(inside)
    assert abs(lit / reference - 1) < 0.05, f"solid below {lit:.4g} against the negated field {reference:.4g}"
    assert dark < 0.2 * lit, f"lit from inside {dark:.4g} should be far under the outside's {lit:.4g}"


def test_studio_preset_and_solid_side_round_trip_through_the_grid_file(tmp_path, capsys):
    np.save(tmp_path / "ball.npy", sphere_values(16))
    (tmp_path / "tiny.json").write_text(json.dumps(TINY_SETTINGS))
    args = ["bake", str(tmp_path / "ball.npy"), "--settings", str(tmp_path / "tiny.json"), "--processes", "1"]
    assert main(args + ["-o", str(tmp_path / "studio.exr"), "--preset", "studio", "--solid", "below"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert main(args + ["-o", str(tmp_path / "cornell.exr")]) == 0
    assert "scene.solid = 'below'" in capsys.readouterr().err, "the distance field's bake warns on the CLI"

    header = OpenEXR.File(str(tmp_path / "studio.exr")).parts[0].header
    assert (header["scenePreset"], header["solid"]) == ("studio", "below")
    assert json.loads(header["scene"])["settings"]["preset"] == "studio"
    walls = read_grid(tmp_path / "studio.exr").walls
    assert np.allclose(np.ptp(walls.albedo, axis=1), 0), "the studio's walls are all neutral"
    assert np.isclose(walls.albedo.min(), GREY[0])
    cornell = read_grid(tmp_path / "cornell.exr")
    assert (cornell.scene_preset, cornell.solid) == ("cornell", "above")
    assert np.any(np.all(np.isclose(cornell.walls.albedo, RED), axis=1)), "the paper's red wall"


def test_preset_fills_only_the_walls_not_given():
    studio = SceneSettings(preset="studio", right_albedo=(0.1, 0.2, 0.3))
    assert studio.left_albedo == GREY and studio.right_albedo == (0.1, 0.2, 0.3)
    assert SceneSettings.model_validate(studio.model_dump()) == studio
    with pytest.raises(ValueError, match="preset"):
        SceneSettings(preset="gallery")


def test_unlit_warning_reaches_the_job_status_over_http(shared_server):
    client = shared_server.client()
    inside = submit(client, sphere_values(16), TINY_SETTINGS)["id"]
    outside = submit(client, sphere_values(16), {**TINY_SETTINGS, "scene": {"solid": "below"}})["id"]
    job = wait_until(client, inside, done)
    assert len(job["warnings"]) == 1 and "scene.solid = 'below'" in job["warnings"][0], job["warnings"]
    job = wait_until(client, outside, done)
    assert job["warnings"] == [] and job["settings"]["scene"]["solid"] == "below"


def test_python_bake_warns_and_takes_the_side_in_its_settings():
    import warnings

    import illumgrid

    with pytest.warns(UserWarning, match=r"scene\.solid = 'below'"):
        inside = illumgrid.bake(sphere_values(16), settings=TINY_SETTINGS, processes=1, progress=False)
    assert len(inside.warnings) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning for the shape's own side
        outside = illumgrid.bake(sphere_values(16), settings={**TINY_SETTINGS, "scene": {"solid": "below"}},
                                 processes=1, progress=False)
    assert outside.warnings == [] and outside.grid_file.solid == "below"
    shaded = outside.shade(5.0).radiance.mean()
    assert shaded > 5 * inside.shade(5.0).radiance.mean(), "the shade follows the bake's side"
