"""Where the at-rest estimator's ray query could fail, each measured against a traced reference.

The page and `worker.ruler.rest` query the extracted mesh itself (a BVH in the page, Embree here), so the
surface a path meets is the one drawn; what is left to fail is where paths start: on a sheet
thinner than a voxel (a start offset into the solid, or a normal turned into it, puts the path on
the far face, in the light) and in a crease of the mesh (half the hemisphere meets the neighbouring
faces at once). The offset moves a start off its surface into free space (1e-5 of the scene's
diagonal; 9e-3, 0.6 voxel here, measured the same underside). Figures measured when the bounds
were set are in the comments and in docs/accuracy.md ("At rest").
"""
from __future__ import annotations

import numpy as np
import pytest

from illumgrid.worker.ruler.accuracy import luminance, reference_level_set, shading_error
from illumgrid.worker.bake import BakeSettings, write_bake
from illumgrid.worker.driver import bake
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.ruler.rest import shade_at_rest
from illumgrid.worker.ruler.shade import shade_level_set
from illumgrid.worker.volume import Volume

N = 32
H = 1.0 / (N - 1)  # voxel size, world units (the volume spans [-0.5, 0.5]^3)


def unit_box(f: np.ndarray) -> Volume:
    return Volume(f.astype(np.float32), (H, H, H), (-0.5, -0.5, -0.5))


def grid_coords():
    x = np.arange(N) * H - 0.5
    return np.meshgrid(x, x, x, indexing="ij")  # z, y, x


def thin_sheet() -> Volume:
    """A level plate 0.75 voxel thick at z = 0 (value 1 - |z| / (0.75 h) there, at isovalue 0.5
    its two faces lie 0.375 voxel either side), 0.7 wide, in the middle of the box."""
    z, y, x = grid_coords()
    inside = (np.abs(x) < 0.35) & (np.abs(y) < 0.35)
    z0 = z[N // 2, 0, 0]
    return unit_box(np.where(inside, 1 - np.abs(z - z0) / (0.75 * H), -1.0))


def inner_corner() -> Volume:
    """A floor (z < -0.1) and a back wall (x > 0.2) as one solid: value 1 - the distance to it in
    voxels, its level set 0.5 a concave right-angled crease along y."""
    z, y, x = grid_coords()
    outside = np.minimum(z + 0.1, 0.2 - x)  # > 0 off the solid, distance to the nearer face
    return unit_box(np.clip(0.5 - outside / H, -3, 3))


def coarse_bake(volume: Volume, isovalues, tmp):
    settings = BakeSettings.model_validate({
        "grid": {"resolution": 8}, "transport": {"samples": 4}, "wall_samples": 4, "wall_resolution": 4,
        "isovalues": {"method": "explicit", "values": [float(c) for c in isovalues]}})
    plan, assembled = bake(volume, settings, processes=1)
    path = tmp / "grid.exr"
    write_bake(path, volume, plan, assembled)
    return plan, read_grid(path)


def at_rest_and_baked(volume, plan, gf, c, tmp):
    ref = reference_level_set(volume, plan.scene, c, points=256, target_stderr=0.01, pilot_samples=64,
                              max_samples=4096, cache_dir=tmp)
    rest = shade_at_rest(gf, volume, c, paths=256, bounces=3, rng=np.random.default_rng(1),
                         vertex_index=ref.vertex_index, direct_samples=256)
    hybrid = shade_level_set(gf, volume, c, "hybrid", direct_samples=256, rng=np.random.default_rng(2),
                             vertex_index=ref.vertex_index)
    return ref, rest, hybrid


def test_a_sheet_thinner_than_a_voxel_keeps_its_underside_dark(tmp_path):
    volume = thin_sheet()
    plan, gf = coarse_bake(volume, [0.3, 0.7], tmp_path)
    ref, rest, hybrid = at_rest_and_baked(volume, plan, gf, 0.5, tmp_path)
    under = ref.normals[:, 2] < -0.9  # the plate's lower face, lit only by what the floor returns
    assert under.sum() > 20, f"expected the plate's underside among the reference's vertices, got {under.sum()}"
    Y, Yref = luminance(rest.radiance), luminance(ref.radiance)
    leak = float(np.mean(Y[under] - Yref[under]) / np.mean(Yref[under]))
    err = shading_error(rest.radiance, ref).rms
    print(f"\nsheet 0.75 voxel thick: at rest {err:.1%} (baked {shading_error(hybrid.radiance, ref).rms:.1%}),"
          f" underside {leak:+.1%} of its own light")
    # measured: at rest 1.8 % (baked 6.8 %), underside -0.8 %; a path started on the wrong face
    # would see the light, and the underside would be many times too bright
    assert abs(leak) < 0.1, leak
    assert err < 0.08, err


def test_paths_starting_in_a_crease_see_the_faces_beside_them(tmp_path):
    volume = inner_corner()
    plan, gf = coarse_bake(volume, [0.2, 0.8], tmp_path)
    ref, rest, hybrid = at_rest_and_baked(volume, plan, gf, 0.5, tmp_path)
    # the crease's vertices: within a voxel of both faces
    crease = (np.abs(ref.points[:, 2] + 0.1) < 1.5 * H) & (np.abs(ref.points[:, 0] - 0.2) < 1.5 * H)
    Y, Yref = luminance(rest.radiance), luminance(ref.radiance)
    bias = float(np.mean(Y[crease] - Yref[crease]) / np.mean(Yref)) if crease.any() else float("nan")
    err = shading_error(rest.radiance, ref).rms
    print(f"\ninner corner: at rest {err:.1%} (baked {shading_error(hybrid.radiance, ref).rms:.1%}),"
          f" {crease.sum()} crease vertices off by {bias:+.1%} of the mean light")
    # measured: at rest 3.4 % (baked 6.5 %), 14 crease vertices -0.6 % of the mean light
    assert np.isfinite(Y).all() and Y.min() >= 0
    assert err < 0.08, err
    if crease.sum() >= 3:
        assert abs(bias) < 0.15, bias
