"""The at-rest estimator (`worker.rest`): K traced bounces, then the bake read as a cache."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from illumgrid.worker.closed_forms import SphericalCavity
from illumgrid.worker.rest import barycentric, shade_at_rest, walls_at_rest
from illumgrid.worker.scene import Material
from illumgrid.worker.shade import ShadeError
from illumgrid.worker.transport import TransportSettings, estimate_radiance

CAVITY = SphericalCavity(subdivisions=4)


def cavity_at_rest(bounces: int, cache_scale: float, samples: int = 512, seed: int = 0):
    """The at-rest indirect light at 64 wall points of the cavity with a uniform cache of
    `cache_scale` times the cavity's own closed-form indirect light."""
    geometry = CAVITY.geometry()
    x, n = CAVITY.wall_samples(64, np.random.default_rng(seed))
    truth = CAVITY.indirect(CAVITY.triangles())
    wall_row = geometry.materials.index("wall")

    def cache(_x, _n, prim):  # the indirect light leaving a wall point, zero off the wall
        on_wall = (prim >= 0) & (geometry.material.take(np.maximum(prim, 0)) == wall_row)
        return np.where(on_wall, cache_scale * truth[:, None], 0.0).astype(np.float32)

    est = estimate_radiance(geometry, x, n, Material(albedo=CAVITY.albedo), samples=samples,
                            rng=np.random.default_rng(seed + 1),
                            settings=TransportSettings(max_bounces=bounces), cache=cache)
    return est, truth


@pytest.mark.parametrize("bounces", [1, 2, 3])
def test_cavity_at_rest_keeps_rho_to_the_k_of_the_caches_error(bounces):
    # Inside a closed diffuse sphere the light after one bounce is uniform, so K bounces then a
    # cache of c times the truth give (1 - rho^K + c rho^K) times the truth, channel by channel.
    rho = np.asarray(CAVITY.albedo)
    for c in (0.0, 1.0, 2.0):
        est, truth = cavity_at_rest(bounces, c)
        expected = truth * (1 - rho ** bounces + c * rho ** bounces)
        mean = est.indirect.mean(axis=0)
        se = np.sqrt(np.mean(est.indirect_stderr ** 2, axis=0) / len(est.indirect))
        assert np.all(np.abs(mean - expected) < 4 * se + 0.005 * truth), (bounces, c, mean, expected, se)


def test_cavity_cache_error_shrinks_with_each_bounce():
    # A cache twice too bright: the error falls as rho^K (red 0.8, green 0.5, blue 0.25).
    errors = []
    for k in (1, 3):
        est, truth = cavity_at_rest(k, 2.0, samples=256)
        errors.append(est.indirect.mean(axis=0) / truth - 1)
    rho = np.asarray(CAVITY.albedo)
    assert np.allclose(errors[0], rho, atol=0.03), errors[0]
    assert np.allclose(errors[1], rho ** 3, atol=0.03), errors[1]


def test_barycentric_weights_rebuild_the_point():
    rng = np.random.default_rng(3)
    a, b, c = (rng.normal(size=(50, 3)) for _ in range(3))
    w = rng.dirichlet((1, 1, 1), 50)
    p = w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * c
    assert np.allclose(barycentric(p, a, b, c), w, atol=1e-9)
