"""The bake's own error estimate (worker.crossval) against cases with a known answer: light exactly
linear in the isovalue (no error), quadratic (the analytic interpolation error), pure noise (no
error once the samples' standard errors are subtracted); the leave-out shortcut against a rebuild
of the model; the estimate in the grid file's header."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from illumgrid.worker.bake import BakeSettings, LevelResult, level_cubes, plan_bake
from illumgrid.worker.crossval import SHAPE, estimate_bake_error, predict_held_out, without_levels
from illumgrid.worker.volume import Volume
from tests.kit.support import sphere_values

DIRECT = 10.0  # W/(sr m^2), every sample's direct light


@pytest.fixture(scope="module")
def setup():
    volume = Volume(sphere_values(16), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    settings = BakeSettings.model_validate({"isovalues": {"method": "explicit", "values": [float(c) for c in range(1, 10)]},
                                            "grid": {"resolution": 8, "level_resolution": 8}})
    return volume, plan_bake(volume, settings)


def synthetic_results(plan, light, *, stderr=0.0, n=400, seed=0):
    """Level results with points spread over the volume, random normals, grey indirect radiance
    `light(c)` the same everywhere on level c, plus noise of standard error `stderr`."""
    rng = np.random.default_rng(seed)
    out = []
    for k, c in enumerate(plan.isovalues):
        p = rng.uniform(0.5, 14.5, (n, 3))
        nrm = rng.normal(size=(n, 3))
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        ind = np.full((n, 3), light(c)) + stderr * rng.normal(size=(n, 1)) * np.ones(3)
        z = np.zeros((1, 3), np.float32)
        out.append(LevelResult(index=k, isovalue=c, points=p.astype(np.float32), normals=nrm.astype(np.float32),
                               emitted=np.zeros((n, 3), np.float32), direct=np.full((n, 3), DIRECT, np.float32),
                               indirect=ind.astype(np.float32), direct_stderr=np.zeros((n, 3), np.float32),
                               indirect_stderr=np.full((n, 3), stderr, np.float32),
                               wall_emitted=z, wall_direct=z, wall_indirect=z))
    return out


def test_light_linear_in_isovalue_has_no_estimated_error(setup):
    volume, plan = setup
    est = estimate_bake_error(volume, plan, synthetic_results(plan, lambda c: 2.0 + 0.5 * c))
    assert est.overall < 1e-4 and np.nanmax(est.loo) < 1e-4, est.to_dict()


def test_quadratic_light_gives_the_analytic_interpolation_error(setup):
    volume, plan = setup
    q, h = 0.05, 1.0
    est = estimate_bake_error(volume, plan, synthetic_results(plan, lambda c: q * c * c))
    c = np.asarray(plan.isovalues)
    total = DIRECT + q * c * c
    # leave-one-out over 2h at its middle: q h^2; over 4h: 4 q h^2
    np.testing.assert_allclose(est.loo[1:-1], q * h * h / total[1:-1], rtol=0.02)
    np.testing.assert_allclose(est.loo_wide[2:-2], 4 * q * h * h / total[2:-2], rtol=0.02)
    assert est.exponent == pytest.approx(2.0, abs=0.02)
    # the viewer over a gap h, at an isovalue uniform in it: RMS of q h^2 t(1-t) = q h^2 sqrt(1/30)
    np.testing.assert_allclose(est.per_level[2:-2], q * h * h * math.sqrt(1 / 30) / total[2:-2], rtol=0.03)
    assert SHAPE == pytest.approx(math.sqrt(1 / 30) * 4)


def test_pure_noise_is_subtracted_leaving_the_models_own_noise(setup):
    volume, plan = setup
    sigma = 1.5  # 15 % of the total radiance per sample
    results = synthetic_results(plan, lambda c: 5.0 + 0.0 * c, stderr=sigma, n=2000, seed=3)
    est = estimate_bake_error(volume, plan, results)
    raw = sigma / (DIRECT + 5.0)
    assert np.nanmax(est.noise) == pytest.approx(raw, rel=0.01)
    # The truth: the model (fitted to noisy samples) against the noise-free light, at fresh points.
    from illumgrid.worker.levelcubes import sample_level_cubes

    model = level_cubes(volume, plan, results)
    fresh = synthetic_results(plan, lambda c: 5.0 + 0.0 * c, seed=11)[0]
    held_out = np.random.default_rng(12).uniform(plan.isovalues[0], plan.isovalues[-1], 40)
    true = np.sqrt(np.mean([np.mean((sample_level_cubes(model, c, fresh.points, fresh.normals)[:, 1] - 5.0) ** 2)
                            for c in held_out])) / (DIRECT + 5.0)
    assert est.overall < 0.5 * raw, f"noise-corrected estimate {est.overall:.4f} against sample noise {raw:.3f}"
    assert true / 1.5 < est.overall < 1.5 * true, f"estimate {est.overall:.4f}, the model's true error {true:.4f}"


def test_leaving_levels_out_is_rebuilding_the_model_without_them(setup):
    volume, plan = setup
    results = synthetic_results(plan, lambda c: 1.0 + math.sin(c), stderr=0.2, seed=5)
    model = level_cubes(volume, plan, results)
    k = 4
    kept = [j for j in range(len(results)) if j != k]
    sub_plan = dataclasses.replace(plan, isovalues=tuple(plan.isovalues[j] for j in kept))
    rebuilt = level_cubes(volume, sub_plan, [dataclasses.replace(results[j], index=i) for i, j in enumerate(kept)])
    from illumgrid.worker.levelcubes import sample_level_cubes

    r = results[k]
    expected = sample_level_cubes(rebuilt, r.isovalue, r.points, r.normals)
    np.testing.assert_allclose(predict_held_out(model, results, k), expected, rtol=1e-5, atol=1e-6)
    assert without_levels(model, [k]).samples[k] == 0 and model.samples[k] > 0


def test_estimate_round_trips_through_the_grid_file_header(tmp_path, setup):
    import OpenEXR

    from illumgrid.worker.gridfile import read_grid, write_grid
    from tests.kit.support import sample_bake

    volume, plan = setup
    est = estimate_bake_error(volume, plan, synthetic_results(plan, lambda c: 0.05 * c * c)).to_dict()
    est["per_level"] = est["per_level"][:2] + [None]  # a level without samples
    est["isovalues"] = est["isovalues"][:3]
    grid, walls, meta = sample_bake(np.random.default_rng(3), levels=3)
    old = read_grid(write_grid(tmp_path / "old.exr", grid, walls, meta))
    assert old.error_per_level is None and old.error_overall is None and old.preview_version is None
    meta["bake"] = dict(meta["bake"], error_estimate=est, preview_version=2)
    path = write_grid(tmp_path / "new.exr", grid, walls, meta)
    gf = read_grid(path)
    np.testing.assert_allclose(gf.error_per_level[:2], est["per_level"][:2], rtol=1e-6)
    assert np.isnan(gf.error_per_level[2]) and gf.error_overall == pytest.approx(est["overall"], rel=1e-6)
    assert gf.preview_version == 2 and gf.bake_meta["error_estimate"]["exponent"] == est["exponent"]
    with OpenEXR.File(str(path)) as f:  # what another reader of the format sees
        header = f.parts[0].header
        assert header["errorEstimate"][2] == -1.0 and header["previewVersion"] == 2
