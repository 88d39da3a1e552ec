"""The traced image lights the side of a surface the eye sees, as the page does.

A flat sheet under the ceiling light, seen at a grazing angle, with vertex normals tilted away
from the eye (still toward the light): the face looks at the eye, the shading normal does not.
The page shades that face's outer side with its own normal; the tracer must do the same, and
with black walls its image holds at least the direct light, whose closed form is the rectangle's
irradiance at the tilted normal (`worker.ruler.closed_forms.rectangle_irradiance`).
"""
from __future__ import annotations

import numpy as np

from illumgrid.worker.ruler.camera import orbit_camera
from illumgrid.worker.ruler.closed_forms import rectangle_irradiance
from illumgrid.worker.ruler.image import first_drawn_hit, render_image, seen_side
from illumgrid.worker.levelset import LevelSet
from illumgrid.worker.scene import Material, SceneSettings, SurfaceMaterial, build_scene, scene_geometry
from illumgrid.worker.transport import estimate_radiance

BLACK = (0.0, 0.0, 0.0)
ALBEDO = 0.75
TILT_RAD = np.radians(45)  # the vertex normals' tilt from the sheet's own normal, away from the eye
ELEVATION_RAD, DISTANCE = 0.35, 1.5  # the eye inside the box, 23-33 degrees above the sheet
WIDTH, HEIGHT, SAMPLES = 64, 48, 16


def tilted_sheet(z: float = 0.3) -> LevelSet:
    """A square in the plane z (world xyz, the volume's box [0, 1]^3), wound to face +z, its vertex
    normals tilted toward +y (away from the camera, which looks along +y)."""
    v = np.array([[0.2, 0.2, z], [0.8, 0.2, z], [0.8, 0.8, z], [0.2, 0.8, z]], np.float32)
    n = np.tile(np.array([0.0, np.sin(TILT_RAD), np.cos(TILT_RAD)], np.float32), (4, 1))
    return LevelSet(isovalue=0.0, vertices=v, faces=np.array([[0, 1, 2], [0, 2, 3]], np.int32), normals=n,
                    grad_mag=np.ones(4, np.float32))


def test_seen_side_keeps_or_turns_the_normal_by_the_face_the_eye_sees():
    """Per case: the face toward or away from the eye, the shading normal on its side or not."""
    d = np.tile([0.0, 0.0, -1.0], (4, 1))             # rays looking down
    faces = np.array([[0, 0, 1], [0, 0, 1], [0, 0, -1], [0, 0, -1]], float)
    normals = np.array([[0, 0.6, -0.8], [0, 0.6, 0.8], [0, 0.6, 0.8], [0, 0.6, -0.8]])
    got = seen_side(normals, faces, d)
    # each normal ends on the side of its face the eye is on (here above): a normal below its
    # face's plane seen from the front is turned, one on the eye's side of a back face is kept
    np.testing.assert_allclose(got, [[0, -0.6, 0.8], [0, 0.6, 0.8], [0, 0.6, 0.8], [0, -0.6, 0.8]])


def test_a_face_seen_at_a_grazing_angle_is_lit_on_its_outer_side():
    """The sheet's traced pixels against the light leaving its outer side at the tilted normal n:
    at least albedo/pi Le E(x, n), E the closed form (the walls are black; the rest is the sheet's
    own light, which the tilted normal's hemisphere sees below the sheet's plane), and equal to
    `estimate_radiance` at the pixels' points with n, within 4 standard errors. Turning the
    shading normal itself toward the eye (the rule before) lit the sheet from below, where the
    light is not: 0."""
    settings = SceneSettings(wall_albedo=BLACK, left_albedo=BLACK, right_albedo=BLACK, albedo=(ALBEDO,) * 3)
    scene = build_scene(settings, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    sheet = tilted_sheet()
    camera = orbit_camera(scene.box_lo, scene.box_hi, scene.up, scene.forward, elevation=ELEVATION_RAD,
                          distance=DISTANCE)
    eye_side = np.einsum("j,ij->i", camera.eye, sheet.normals) - np.einsum("ij,ij->i", sheet.vertices, sheet.normals)
    assert np.all(eye_side < 0) and 0.3 < camera.eye[2] < scene.box_hi[2], "the eye must see the sheet's face behind its normals"
    image = render_image(scene, sheet, camera, WIDTH, HEIGHT, SAMPLES, np.random.default_rng(3))

    o, d = camera.rays(WIDTH, HEIGHT)
    geometry = scene_geometry(scene, sheet.vertices, sheet.faces)
    prim, x = first_drawn_hit(geometry, scene, o.reshape(-1, 3), d.reshape(-1, 3))
    table = geometry.materials
    on_sheet = np.flatnonzero((prim >= 0) & (geometry.material.take(np.maximum(prim, 0)) == table.index("object")))
    assert len(on_sheet) > 200, f"the sheet fills only {len(on_sheet)} pixels"
    got = image.radiance.reshape(-1, 3)[on_sheet, 0].astype(np.float64)
    se = image.stderr.reshape(-1, 3)[on_sheet, 0].astype(np.float64)
    n = sheet.normals[:1].repeat(len(on_sheet), 0)

    light = scene.light
    direct = ALBEDO / np.pi * light.radiance[0] * rectangle_irradiance(x[on_sheet], n, light.corner, light.u,
                                                                       light.v, light.normal)
    outer = estimate_radiance(geometry, x[on_sheet], n, SurfaceMaterial.of(Material(albedo=(ALBEDO,) * 3)),
                              samples=SAMPLES, rng=np.random.default_rng(4))
    want, want_se = outer.total[:, 0].astype(np.float64), np.hypot(outer.direct_stderr[:, 0], outer.indirect_stderr[:, 0])
    ratio = got.mean() / direct.mean()
    diff = (got.mean() - want.mean()) / want.mean()
    sigma = np.sqrt(np.sum(se ** 2 + want_se ** 2)) / len(se) / want.mean()
    print(f"\nsheet at a grazing angle: {len(on_sheet)} pixels, traced / closed-form direct {ratio:.3f}, "
          f"traced / outer side's estimate - 1 = {diff:+.2%} +- {sigma:.2%}")
    assert ratio >= 1 - 4 * sigma, f"the sheet shows {ratio:.2f} of its direct light's closed form"
    assert abs(diff) <= 4 * sigma, f"the sheet's traced light is {diff:+.1%} off its outer side's (+- {sigma:.1%})"
