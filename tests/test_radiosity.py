"""The empty box's radiosity solver (worker/ruler/radiosity.py) on its own: its form factors are
reciprocal and, with the box's open side, sum to one; its solution conserves the light's power."""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from illumgrid.worker.ruler.closed_forms import gauss_legendre_rectangle, polygon_irradiance, rectangle_irradiance
from illumgrid.worker.ruler.radiosity import solve_box
from illumgrid.worker.scene import SceneSettings, build_scene


@lru_cache(maxsize=None)
def solved(order: int, patches: int = 5):
    """A box twice as wide as deep and high (patches of two sizes and shapes), solved on `patches`
    x `patches` patches a wall with `order` x `order` Gauss points per receiving patch; and the
    patches' areas."""
    scene = build_scene(SceneSettings(light_size=0.2), (0, 0, 0), (2, 1, 1))
    solution = solve_box(scene, patches=patches, order=order)
    c = solution.corners
    areas = np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 3] - c[:, 0]), axis=1)
    return scene, solution, areas


@pytest.fixture(scope="module")
def box():
    return solved(2)


def open_side(scene) -> np.ndarray:
    """The corners (4, 3) of the box's open side, facing the back wall."""
    back = scene.wall("back")
    depth = float(np.abs((np.subtract(scene.box_hi, scene.box_lo)) @ np.asarray(back.normal)))
    return back.corners() + depth * np.asarray(back.normal)


def to_open_side(scene, solution) -> np.ndarray:
    """Form factor (M,) from each patch to the open side, averaged over the patch's Gauss points
    as the solver averages its own."""
    opening = open_side(scene)
    out = np.zeros(len(solution.corners))
    for i, c in enumerate(solution.corners):
        nodes, weights = gauss_legendre_rectangle(c[0], c[1] - c[0], c[3] - c[0], 1, 2)
        normal = np.tile(scene.walls[solution.wall[i]].normal, (len(nodes), 1))
        out[i] = polygon_irradiance(nodes, normal, opening) @ weights / weights.sum() / np.pi
    return out


@pytest.mark.parametrize("order, worst, overall", [(2, 0.08, 1e-2), (4, 0.01, 1e-3)])
def test_form_factors_are_reciprocal(order, worst, overall):
    """A_i F_ij = A_j F_ji. The receiving patch's Gauss points leave most between patches that
    share an edge (measured on 5 x 5 patches a wall: 6.9 % with 2 x 2 points on the long thin
    patches, 0.55 % with 4 x 4; 0.69 % and 0.05 % of all the exchanged flux); on 10 x 10 patches
    4 x 4 points averaged with equal weights, not Gauss's, erred 10 % and 1.2 %."""
    scene, solution, areas = solved(order)
    flux = areas[:, None] * solution.F
    off = np.abs(flux - flux.T)
    rel = off[flux > 0] / np.maximum(flux, flux.T)[flux > 0]
    assert (solution.F >= 0).all() and np.all(np.diag(solution.F) == 0), "a patch sees no part of its own wall"
    assert rel.max() <= worst and np.median(rel) <= 1e-4, f"A_i F_ij and A_j F_ji differ by up to {rel.max():.2%}"
    assert off.sum() <= overall * flux.sum(), f"in all {off.sum() / flux.sum():.2e} of the exchanged flux"


def test_form_factors_with_the_open_side_sum_to_one(box):
    """Every patch sees the other walls (the light's black quad among them) and the open side,
    nothing else: at each of its points Lambert's polygons tile its hemisphere."""
    scene, solution, _ = box
    total = solution.F.sum(axis=1) + to_open_side(scene, solution)
    np.testing.assert_allclose(total, 1.0, atol=1e-9, err_msg="the enclosure's form factors should sum to one")


def test_radiosity_conserves_the_lights_power(box):
    """The light's power pi Le A reaches the walls and the open side; every watt is then absorbed
    by a wall (1 - albedo of what falls on it) or leaves through the open side."""
    scene, solution, areas = box
    light = scene.light
    Le = np.asarray(light.radiance, np.float64)
    power = np.pi * Le * light.area
    opening = open_side(scene)
    nodes, weights = gauss_legendre_rectangle(opening[0], opening[1] - opening[0], opening[3] - opening[0], 16, 4)
    inward = np.tile(-np.asarray(scene.wall("back").normal), (len(nodes), 1))  # facing the inside
    direct_out = Le * (rectangle_irradiance(nodes, inward, light.corner, light.u, light.v, light.normal) @ weights)
    direct_in = (areas[:, None] * solution.E).sum(axis=0)
    np.testing.assert_allclose(direct_in + direct_out, power, rtol=1e-4,
                               err_msg="the light's direct power should fall on the walls and the open side")
    E, B = solution.E, solution.B
    np.testing.assert_allclose(B, solution.albedo * (E + solution.F @ B), rtol=1e-9, atol=1e-12,
                               err_msg="B = albedo (E + F B)")
    absorbed = (areas[:, None] * (E + solution.F @ B - B)).sum(axis=0)
    escaped = direct_out + (areas[:, None] * B * to_open_side(scene, solution)[:, None]).sum(axis=0)
    np.testing.assert_allclose(absorbed + escaped, power, rtol=2e-4,
                               err_msg=f"absorbed {absorbed} + escaped {escaped} should be the light's {power}")
    assert (escaped > 0.1 * power).all() and (absorbed > 0.1 * power).all(), "both sinks should matter in this box"
