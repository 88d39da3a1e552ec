"""The tracer's query log: it keeps the rays it was asked to keep, and replaying them bare gives the
same answers (the limit `benchmarks/bake.py` measures a bake against)."""
import numpy as np
import pytest
from skimage.measure import marching_cubes

from illumgrid.worker.rays import QUERY_KINDS, replay
from illumgrid.worker.scene import SceneSettings, build_scene, scene_geometry, wall_points
from illumgrid.worker.transport import TransportSettings, estimate_radiance

SIZE = 12


@pytest.fixture(scope="module")
def geometry_and_points():
    """A ball in a 12^3 volume (world units = voxels) in the default scene."""
    z, y, x = np.mgrid[0:SIZE, 0:SIZE, 0:SIZE] - (SIZE - 1) / 2
    verts, faces, normals, _ = marching_cubes(np.sqrt(x * x + y * y + z * z), 3.5)
    scene = build_scene(SceneSettings(), [0, 0, 0], [SIZE - 1] * 3)
    return scene, scene_geometry(scene, verts[:, ::-1], faces), verts[::7, ::-1], -normals[::7, ::-1]


def test_log_keeps_every_ray_traced_and_replay_gives_the_same_hits(geometry_and_points):
    scene, geometry, points, normals = geometry_and_points
    walls = wall_points(scene, 2)
    settings = TransportSettings(batch_paths=512)  # many batches, so the walls' paths bounce in several
    for where, (p, n, material) in {"object": (points, normals, scene.object_material()),
                                    "walls": (walls.points, walls.normals, walls.material())}.items():
        est = estimate_radiance(geometry, p, n, material, samples=8, rng=np.random.default_rng(3),
                                settings=settings, record_every=1)
        log = est.queries
        kept = {k: sum(len(q.answer) for q in log.kept if q.kind == k) for k in QUERY_KINDS}
        assert sum(kept.values()) == est.rays_traced, f"{where}: kept {kept}, traced {est.rays_traced}"
        assert kept == log.rays and log.batches["intersect"] > 1, f"{where}: {kept} against {log.rays}"
        assert all(log.seconds[k] > 0 for k in QUERY_KINDS)
        # bare, on two threads, every kind in one call: the answers the tracer got
        again = replay(log.kept, geometry.ray_scene(2), repeat=1)
        for kind in QUERY_KINDS:
            recorded = np.concatenate([q.answer for q in log.kept if q.kind == kind])
            assert again[kind].rays == len(recorded)
            assert np.array_equal(again[kind].answer, recorded), f"{where} {kind}: replay differs"
        hit = np.concatenate([q.answer for q in log.kept if q.kind == "intersect"])
        blocked = np.concatenate([q.answer for q in log.kept if q.kind == "occluded"])
        assert (hit >= 0).mean() > 0.5 and 0 < blocked.mean() < 1, f"{where}: a trivial scene"


def test_log_keeps_every_kth_batch_and_nothing_when_off(geometry_and_points):
    scene, geometry, points, normals = geometry_and_points
    settings = TransportSettings(batch_paths=64)
    run = lambda every: estimate_radiance(geometry, points, normals, scene.object_material(), samples=8,
                                          rng=np.random.default_rng(4), settings=settings, record_every=every)
    every3, off = run(3), run(0)
    assert off.queries.kept == [] and off.queries.rays == every3.queries.rays
    for kind in QUERY_KINDS:
        batches = every3.queries.batches[kind]
        assert sum(q.kind == kind for q in every3.queries.kept) == (batches + 2) // 3, kind
