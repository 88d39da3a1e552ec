"""The default bake of a demo volume, stage by stage, against raw Embree on the same scene.

Prints seconds per stage (isovalues, extraction, transport, grid, write), rays traced, the rays/s
the bake achieved on its processes against raw Embree rays/s measured in the same run on the same
scene with as many threads, and peak memory.

    .venv/bin/python benchmarks/bake.py [--demo head] [--size 100] [--processes 2] [--samples N]
"""
from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from illumgrid.service.demos import make_demo
from illumgrid.worker.bake import BakeSettings, bake, write_bake
from illumgrid.worker.levelset import extract_level_set
from illumgrid.worker.scene import scene_geometry
from illumgrid.worker.transport import _cosine_direction


def raw_embree_rate(volume, plan, threads: int, n: int = 1 << 19) -> float:
    """Mrays/s of bare closest-hit + shadow queries (1:1) from a mid level set's surface."""
    level_set = extract_level_set(volume, plan.isovalues[len(plan.isovalues) // 2])
    geometry = scene_geometry(plan.scene, level_set.vertices, level_set.faces)
    rays = geometry.ray_scene(threads)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(level_set.vertices), n)
    normals = level_set.normals[idx]
    o = (level_set.vertices[idx] + 1e-3 * normals).astype(np.float32)
    u = rng.random((n, 2), dtype=np.float32)
    d = np.ascontiguousarray(_cosine_direction(normals.T.copy(), u[:, 0], u[:, 1]).T)
    light = plan.scene.light
    target = np.asarray(light.corner) + rng.random((n, 1)) * light.u + rng.random((n, 1)) * light.v
    seg = (target - o).astype(np.float32)
    tmax = np.full(n, 1 - 1e-5, np.float32)
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        rays.intersect(o, d)
        rays.occluded(o, seg, tmax)
        best = min(best, time.perf_counter() - t)
    return 2 * n / best / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--demo", default="head")
    ap.add_argument("--size", type=int, default=100)
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--samples", type=int, help="paths per point (default: the bake's default)")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()

    t = time.perf_counter()
    volume = make_demo(args.demo, size=args.size)
    t_demo = time.perf_counter() - t
    settings = BakeSettings()
    if args.samples:
        settings = settings.model_copy(update={"transport": settings.transport.model_copy(
            update={"samples": args.samples})})
    plan, assembled = bake(volume, settings, processes=args.processes)
    m = assembled.meta
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        out = Path(tmp) / "grid.exr"
        write_bake(out, volume, plan, assembled)
        t_write = time.perf_counter() - t
        size_mb = out.stat().st_size / 1e6
    levels = m["levels"]
    extract = sum(s["seconds_extract"] for s in levels)
    transport = sum(s["seconds"] - s["seconds_extract"] for s in levels)
    wall_levels = m["seconds_wall_levels"]
    achieved = m["rays"] / wall_levels / 1e6
    raw = raw_embree_rate(volume, plan, threads=args.processes)
    rss_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rss_child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    total = m["seconds_total"] + t_write
    figures = {
        "volume": f"{args.demo} {'x'.join(map(str, volume.shape_xyz))}",
        "level_sets": len(plan.isovalues),
        "grid": "x".join(map(str, plan.grid.dims_xyz)),
        "points": m["points"],
        "samples_per_point": m["samples_per_point"],
        "seconds_isovalues": m["seconds_plan"],
        "seconds_levels_wall": wall_levels,
        "seconds_extraction_cpu": extract,
        "seconds_transport_cpu": transport,
        "seconds_grid": m["seconds_grid"],
        "seconds_write": t_write,
        "seconds_total": total,
        "rays_M": m["rays"] / 1e6,
        "achieved_Mrays_s": achieved,
        "raw_embree_Mrays_s": raw,
        "ratio_to_raw": achieved / raw,
        "peak_rss_MiB_main": rss_self,
        "peak_rss_MiB_worker": rss_child,
        "file_MB": size_mb,
    }
    print(f"demo volume made in {t_demo:.1f} s (not counted)")
    for k, v in figures.items():
        print(f"{k:>24}: {v:.3f}" if isinstance(v, float) else f"{k:>24}: {v}")
    print(f"bake total {total:.1f} s (goal <= 120 s now, 60 s next); "
          f"{achieved:.2f} Mrays/s achieved = {achieved / raw:.0%} of raw Embree {raw:.2f} Mrays/s "
          f"(goal >= 70 %)")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
