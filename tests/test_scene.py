"""The scene: placement for every up axis, JSON round trip, validation, watertight walls."""
import pickle

import numpy as np
import pytest
from pydantic import ValidationError

from illumgrid.worker.rays import RayScene, offset
from illumgrid.worker.scene import (EmitterSettings, Scene, SceneError, SceneSettings, build_scene,
                          closed_box_triangles, scene_geometry, smooth_walls, wall_points)

LO, HI = np.array([10.0, -5.0, 2.0]), np.array([110.0, 75.0, 62.0])
AXES = ["+x", "-x", "+y", "-y", "+z", "-z"]


def test_json_round_trip_reproduces_geometry_and_hash():
    settings = SceneSettings(up="-y", transmission=(0.2, 0.1, 0.0),
                             emitter=EmitterSettings(center=(0.3, 0.6, 0.5), radius=0.04))
    scene = build_scene(settings, LO, HI)
    again = Scene.from_json(scene.to_json())
    assert again == scene and again.hash() == scene.hash()
    a, b = scene_geometry(scene, None, None), scene_geometry(again, None, None)
    assert np.array_equal(a.triangles, b.triangles) and np.array_equal(a.material, b.material)


def test_hash_changes_with_settings():
    assert build_scene(SceneSettings(), LO, HI).hash() != build_scene(SceneSettings(margin=0.2), LO, HI).hash()


@pytest.mark.parametrize("up", AXES)
def test_light_sits_above_the_volume_and_faces_down(up):
    scene = build_scene(SceneSettings(up=up), LO, HI)
    up_vec = np.asarray(scene.up)
    centre = (LO + HI) / 2
    light = scene.light
    light_centre = np.asarray(light.corner) + (np.asarray(light.u) + np.asarray(light.v)) / 2
    height = np.dot(light_centre - centre, up_vec)
    top = np.max(np.dot(np.stack([LO, HI]) - centre, up_vec))
    assert height > top, f"light at {height:.2f} along up, volume top at {top:.2f}"
    assert np.allclose(light.normal, -up_vec)
    assert np.allclose(np.cross(light.u, light.v) / light.area, light.normal)
    # the light lies in the ceiling, centred
    ceiling = scene.wall("ceiling")
    assert np.isclose(np.dot(np.asarray(ceiling.corner) - light_centre, up_vec), 0)
    assert np.allclose(np.cross(scene.forward, scene.up), scene.right)


@pytest.mark.parametrize("up", AXES)
def test_floor_sits_margin_below_the_volume_and_walls_face_inwards(up):
    settings = SceneSettings(up=up, margin=0.1)
    scene = build_scene(settings, LO, HI)
    up_vec = np.asarray(scene.up)
    extent = np.max(HI - LO)
    floor = scene.wall("floor")
    volume_bottom = np.min(np.dot(np.stack([LO, HI]), up_vec))
    assert np.isclose(volume_bottom - np.dot(floor.corner, up_vec), 0.1 * extent)
    centre = (np.asarray(scene.box_lo) + np.asarray(scene.box_hi)) / 2
    for w in scene.walls:
        w_centre = np.asarray(w.corner) + (np.asarray(w.u) + np.asarray(w.v)) / 2
        assert np.dot(centre - w_centre, w.normal) > 0, f"{w.name} normal points out of the box"
    assert scene.wall("left").albedo == settings.left_albedo
    # left is at -right, seen from the open front looking along +forward
    assert np.dot(np.asarray(scene.wall("left").corner) - centre, scene.right) < 0


@pytest.mark.parametrize("bad", [dict(albedo=(0.8, 0.8, 0.8), transmission=(0.3, 0.0, 0.0)),
                                 dict(up="z"), dict(up="+w"), dict(margin=-0.1),
                                 dict(albedo=(1.2, 0.5, 0.5)), dict(light_size=0.0),
                                 dict(light_radiance=(-1.0, 1.0, 1.0)), dict(colour=1)])
def test_invalid_settings_raise_validation_errors(bad):
    with pytest.raises(ValidationError):
        SceneSettings(**bad)


def test_emitter_in_box_units_scales_with_the_volume():
    scene = build_scene(SceneSettings(emitter=EmitterSettings(center=(0.25, 0.5, 1.0), radius=0.1)), LO, HI)
    assert np.allclose(scene.emitter.center, LO + np.array([0.25, 0.5, 1.0]) * (HI - LO))
    assert np.isclose(scene.emitter.radius, 0.1 * np.max(HI - LO))
    g = scene_geometry(scene, None, None)
    sphere = g.triangles[g.material == g.materials.index("emitter")]
    r = np.linalg.norm(sphere.reshape(-1, 3) - scene.emitter.center, axis=1)
    assert np.allclose(r, scene.emitter.radius, rtol=1e-5)
    assert np.allclose(g.materials.Le[g.materials.index("emitter")], scene.emitter.radiance)


def test_light_emission_is_left_to_next_event_estimation():
    g = scene_geometry(build_scene(SceneSettings(), LO, HI), None, None)
    k = g.materials.index("light")
    assert np.all(g.materials.Le[k] == 0) and np.all(g.materials.albedo[k] == 0)
    assert np.isclose(np.sum(np.linalg.norm(np.cross(*(g.triangles[g.material == k][:, 1:] -
                                                       g.triangles[g.material == k][:, :1]).transpose(1, 0, 2)),
                                            axis=1)) / 2, g.light.area)


def rays_from_inside(rng, lo, hi, n):
    origins = lo + (0.05 + 0.9 * rng.random((n, 3))) * (hi - lo)
    # aim at box edges and corners, where a seam between quads would leak
    edge_targets = np.where(rng.random((n, 3)) < 0.5, lo, hi)
    free = rng.integers(0, 3, n)
    edge_targets[np.arange(n), free] = lo[free] + rng.random(n) * (hi - lo)[free]
    return origins.astype(np.float32), (edge_targets - origins).astype(np.float32)


def test_closed_box_has_no_leaks_at_edges_and_corners():
    rng = np.random.default_rng(0)
    lo, hi = np.array([0.1, -0.3, 0.7]), np.array([1.3, 2.9, 1.9])
    rays = RayScene(closed_box_triangles(lo, hi))
    o, d = rays_from_inside(rng, lo, hi, 200_000)
    assert np.all(rays.intersect(o, d).prim >= 0), "a ray escaped a closed box"


def test_scene_walls_and_light_close_every_side_but_the_front():
    rng = np.random.default_rng(1)
    scene = build_scene(SceneSettings(up="-x"), LO, HI)
    g = scene_geometry(scene, None, None)
    lo, hi = np.asarray(scene.box_lo), np.asarray(scene.box_hi)
    o, d = rays_from_inside(rng, lo, hi, 200_000)
    hits = g.ray_scene().intersect(o, d)
    assert np.all(np.dot(d[hits.prim < 0], scene.forward) < 0), "only rays toward the open front escape"
    # the seam between the light and the hole in the ceiling around it
    corners = scene.light.corners()
    k = rng.integers(0, 4, len(o))
    s = rng.random((len(o), 1))
    target = corners[k] + s * (corners[(k + 1) % 4] - corners[k])
    assert np.all(g.ray_scene().intersect(o, (target - o).astype(np.float32)).prim >= 0), \
        "a ray slipped between the light and the ceiling"


def test_wall_points_tessellate_five_walls_with_inward_normals():
    scene = build_scene(SceneSettings(), LO, HI)
    walls = wall_points(scene, resolution=4)
    assert walls.vertices.shape == (5 * 25, 3) and walls.faces.shape == (5 * 32, 3)
    assert np.allclose(np.linalg.norm(walls.normals, axis=1), 1)
    centre = (np.asarray(scene.box_lo) + np.asarray(scene.box_hi)) / 2
    assert np.all(np.einsum("ij,ij->i", centre - walls.vertices, walls.normals) > 0)
    tri = walls.vertices[walls.faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.einsum("ij,ij->i", face_n, walls.normals[walls.faces[:, 0]]) > 0), \
        "faces should wind counter-clockwise seen from inside"
    left = walls.wall == walls.names.index("left")
    assert np.allclose(walls.albedo[left], SceneSettings().left_albedo)
    assert np.allclose(walls.material().albedo, walls.albedo)


def test_scene_geometry_pickles_without_its_embree_scene():
    g = scene_geometry(build_scene(SceneSettings(), LO, HI), None, None)
    g.ray_scene()
    back = pickle.loads(pickle.dumps(g))
    assert np.array_equal(back.triangles, g.triangles)
    assert back.ray_scene().intersect(np.array([[60.0, 35.0, 30.0]]), np.array([[0.0, 0.0, -1.0]])).prim[0] >= 0


def test_object_mesh_is_added_with_object_material():
    scene = build_scene(SceneSettings(albedo=(0.3, 0.4, 0.5)), LO, HI)
    vertices = np.array([[50.0, 30, 30], [60, 30, 30], [50, 40, 30]])
    g = scene_geometry(scene, vertices, np.array([[0, 1, 2]]))
    k = g.materials.index("object")
    assert np.sum(g.material == k) == 1 and np.allclose(g.materials.albedo[k], (0.3, 0.4, 0.5))


def test_offset_moves_origins_to_the_side_rays_leave_towards():
    p = np.zeros((2, 3))
    n = np.array([[0.0, 0, 1], [0.0, 0, 1]])
    d = np.array([[0.0, 0, 1], [0.0, 0, -1]])
    assert np.allclose(offset(p, n, 0.1, d)[:, 2], [0.1, -0.1])


def test_smooth_walls_averages_noise_within_each_wall_and_level_only():
    res, r1 = 16, 17
    rng = np.random.default_rng(0)
    noise = 1.0 + 0.1 * rng.standard_normal((3, 5 * r1 * r1, 3))
    smooth = smooth_walls(noise, res, 1.0)
    inner = np.zeros((5, r1, r1), bool)
    inner[:, 3:-3, 3:-3] = True
    inner = inner.ravel()
    # a 2D Gaussian of sigma 1 cell leaves 1 / (2 sqrt(pi)) of white noise's spread
    ratio = (smooth[:, inner] - 1).std() / (noise[:, inner] - 1).std()
    assert 0.2 < ratio < 0.36, f"noise spread kept: {ratio:.2f}, expected ~0.28"
    assert np.allclose(smooth_walls(np.full((2, 5 * r1 * r1, 3), 2.5), res, 1.0), 2.5), "a constant moves"
    spike = np.zeros((2, 5 * r1 * r1, 1))
    spike[1, 2 * r1 * r1 + 8 * r1 + 8] = 1.0  # the middle of wall 2, level 1
    out = smooth_walls(spike, res, 1.0).reshape(2, 5, r1, r1)
    assert out[0].max() == 0 and np.delete(out[1], 2, axis=0).max() == 0, "light crossed to another level or wall"
    assert abs(out[1, 2].sum() - 1) < 1e-9, "the wall's light is not conserved"
    assert np.array_equal(smooth_walls(noise, res, 0.0), noise)
    with pytest.raises(SceneError):
        smooth_walls(noise[:, :-1], res, 1.0)
