"""Throughput of the radiance estimator against raw Embree on the same scene.

Prints Mrays/s of closest-hit and occlusion queries of bare `RayScene` calls (cosine-weighted rays
leaving the object's surface) and of `estimate_radiance` (all its rays, ray generation and
bookkeeping included), for 1 and 2 threads.

    .venv/bin/python benchmarks/rays.py [--size 100] [--points 15000] [--samples 32]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from skimage.measure import marching_cubes

from illumgrid.worker.rays import QUERY_KINDS
from illumgrid.worker.scene import SceneSettings, build_scene, scene_geometry, wall_points
from illumgrid.worker.transport import TransportSettings, _cosine_direction, estimate_radiance


def blobby_object(size: int):
    """A ~100k-triangle wobbly sphere in a size^3 volume (world units = voxels)."""
    z, y, x = (np.mgrid[0:size, 0:size, 0:size] / (size - 1) * 2 - 1).astype(np.float32)
    f = np.sqrt(x * x + y * y + z * z) + 0.08 * np.sin(9 * x) * np.cos(8 * y) * np.sin(7 * z)
    verts, faces, normals, _ = marching_cubes(f, 0.7)
    return verts[:, ::-1].astype(np.float32), faces, -normals[:, ::-1].astype(np.float32)


def rate(fn, rays: int, repeat: int = 3) -> float:
    best = min(_timed(fn) for _ in range(repeat))
    return rays / best / 1e6


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=100)
    ap.add_argument("--points", type=int, default=15000)
    ap.add_argument("--samples", type=int, default=32)
    args = ap.parse_args()
    verts, faces, normals = blobby_object(args.size)
    scene = build_scene(SceneSettings(), [0, 0, 0], [args.size - 1] * 3)
    geometry = scene_geometry(scene, verts, faces)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(verts), args.points, replace=False)
    points, point_normals = verts[pick], normals[pick]
    print(f"scene: {len(geometry.triangles)} triangles; {args.points} points x {args.samples} samples")
    n = 1 << 18
    idx = rng.integers(0, len(verts), n)
    o = (verts[idx] + 1e-3 * normals[idx]).astype(np.float32)
    u = rng.random((n, 2), dtype=np.float32)
    d = np.ascontiguousarray(_cosine_direction(normals[idx].T.copy(), u[:, 0], u[:, 1]).T)
    light = scene.light
    target = (np.asarray(light.corner) + rng.random((n, 1)) * light.u + rng.random((n, 1)) * light.v)
    seg = (target - o).astype(np.float32)
    tmax = np.full(n, 1 - 1e-5, np.float32)
    for threads in (1, 2):
        rays = geometry.ray_scene(threads)
        hit = rate(lambda: rays.intersect(o, d), n)
        occ = rate(lambda: rays.occluded(o, seg, tmax), n)
        settings = TransportSettings(threads=threads)
        walls = wall_points(scene, 16)
        t = time.perf_counter()
        est = estimate_radiance(geometry, points, point_normals, scene.object_material(),
                                samples=args.samples, rng=np.random.default_rng(1), settings=settings)
        t_obj = time.perf_counter() - t
        t = time.perf_counter()
        est_w = estimate_radiance(geometry, walls.vertices, walls.normals, walls.material(),
                                  samples=args.samples, rng=np.random.default_rng(2), settings=settings)
        t_wall = time.perf_counter() - t
        calls = {k: [est.queries.rays[k] + est_w.queries.rays[k], est.queries.seconds[k] + est_w.queries.seconds[k]]
                 for k in QUERY_KINDS}
        traced = est.rays_traced + est_w.rays_traced
        ours = traced / (t_obj + t_wall) / 1e6
        # raw Embree time for the same numbers of closest-hit and shadow rays
        t_raw = calls["intersect"][0] / hit / 1e6 + calls["occluded"][0] / occ / 1e6
        in_embree = calls["intersect"][1] + calls["occluded"][1]
        print(f"threads={threads}: raw intersect {hit:.2f}, occluded {occ:.2f} Mrays/s; "
              f"estimator {ours:.2f} Mrays/s ({traced / 1e6:.2f} M rays: "
              f"{calls['intersect'][0] / 1e6:.2f} M closest-hit, {calls['occluded'][0] / 1e6:.2f} M shadow; "
              f"{t_obj:.2f} s object + {t_wall:.2f} s walls); "
              f"raw Embree on the same rays {t_raw:.2f} s = {t_raw / (t_obj + t_wall):.0%} of the estimator's time; "
              f"time inside Embree calls {in_embree / (t_obj + t_wall):.0%}")


if __name__ == "__main__":
    main()
