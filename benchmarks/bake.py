"""The default bake of a demo volume, stage by stage, against the limit: raw Embree on its own rays.

Prints seconds per stage (isovalues, extraction, transport, grid, write), rays traced, and the
bake's rays per second against the limit measured in the same run: a sample of the bake's own rays
(every `--every`-th batch of each query kind of the middle level set's object paths and of the walls'
paths, recorded in its pool process) traced again bare through Embree on as many threads as the
bake has processes, each kind's rate weighted by the bake's count of rays of that kind. Then where
the pool's core-seconds went (extraction, Embree's BVH, Embree queries, numpy ray generation and
bookkeeping, idle), the main process's assembly (KD-tree splats, level cubes), and peak memory.

    .venv/bin/python benchmarks/bake.py [--demo head] [--size 100] [--processes 2] [--samples N]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
from pathlib import Path

from illumgrid.worker.demos import make_demo
from illumgrid.worker.bake import BakeSettings, extraction_volume, plan_bake, write_bake
from illumgrid.worker.driver import bake
from illumgrid.worker.rays import QUERY_KINDS, replay
from illumgrid.worker.scene import scene_geometry

SOURCES = ("object", "walls")


def replay_limit(volume, plan, level, threads: int) -> dict:
    """Rays per second of raw Embree on the recorded rays of `level` (a `LevelResult` with
    `queries`), per source and query kind, on `threads` threads; checks the answers are the same."""
    level_set = extraction_volume(volume, plan).extract(plan.isovalues[level.index], solid=plan.scene.settings.solid)
    geometry = scene_geometry(plan.scene, level_set.vertices, level_set.faces)
    scene = geometry.ray_scene(threads)
    rates = {}
    for source in SOURCES:
        kept = level.queries[source].kept
        for kind, r in replay(kept, scene).items():
            recorded = [q.answer for q in kept if q.kind == kind]
            same = sum(int((a == b).sum()) for a, b in zip(_split(r.answer, recorded), recorded))
            rates[source, kind] = {"rays": r.rays, "seconds": r.seconds, "Mrays_s": r.rays / r.seconds / 1e6,
                                   "Mrays_cpu_s": r.rays / r.cpu_seconds / 1e6, "same_answers": same / r.rays}
    return rates


def _split(a, like):
    out, i = [], 0
    for b in like:
        out.append(a[i:i + len(b)])
        i += len(b)
    return out


def _cpu(usage) -> float:
    return usage.ru_utime + usage.ru_stime


def bake_queries(levels: list[dict]) -> dict:
    """The bake's Embree rays, seconds and CPU seconds per (source, kind), summed over its level sets."""
    out = {(s, k): {"rays": 0, "seconds": 0.0, "cpu_seconds": 0.0} for s in SOURCES for k in QUERY_KINDS}
    for stats in levels:
        for (s, k), acc in out.items():
            for name in acc:
                acc[name] += stats["queries"][s][k][name]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", default="head")
    ap.add_argument("--size", type=int, default=100)
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--samples", type=int, help="paths per point (default: the bake's default)")
    ap.add_argument("--every", type=int, default=8, help="record every N-th batch of rays of each kind")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()

    t = time.perf_counter()
    volume = make_demo(args.demo, size=args.size)
    t_demo = time.perf_counter() - t
    settings = BakeSettings()
    if args.samples:
        settings = settings.model_copy(update={"transport": settings.transport.model_copy(
            update={"samples": args.samples})})
    record_level = len(plan_bake(volume, settings).isovalues) // 2  # the plan is a pure function
    load_before = os.getloadavg()[0]
    results = []
    children0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    plan, assembled = bake(volume, settings, processes=args.processes, record_level=record_level,
                           record_every=args.every, results_out=results)
    pool_cpu = _cpu(resource.getrusage(resource.RUSAGE_CHILDREN)) - _cpu(children0)  # joined by now
    load_after = os.getloadavg()[0]
    m = assembled.meta
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        out = Path(tmp) / "grid.exr"
        write_bake(out, volume, plan, assembled)
        t_write = time.perf_counter() - t
        size_mb = out.stat().st_size / 1e6
    levels = m["levels"]
    wall_levels = m["seconds_wall_levels"]
    achieved = m["rays"] / wall_levels / 1e6

    # the limit: each (source, kind) of the bake's rays at the bare replay's rate of that kind
    rates = replay_limit(volume, plan, results[record_level], threads=args.processes)
    queries = bake_queries(levels)
    limit_s = sum(q["rays"] / (rates[key]["Mrays_s"] * 1e6) for key, q in queries.items() if q["rays"])
    limit = m["rays"] / limit_s / 1e6
    # the same per CPU-second (the pool's CPU time, all of it, against the replay's): the figure a
    # shared machine's load leaves nearly alone
    limit_cpu_s = sum(q["rays"] / (rates[key]["Mrays_cpu_s"] * 1e6) for key, q in queries.items() if q["rays"])
    in_embree = sum(q["seconds"] for q in queries.values())
    in_embree_cpu = sum(q["cpu_seconds"] for q in queries.values())

    # where the pool's core-seconds went
    core_s = args.processes * wall_levels
    extract = sum(s["seconds_extract"] for s in levels)
    scene = sum(s["seconds_scene"] for s in levels)
    transport = sum(s["seconds_trace"] + s["seconds_walls"] for s in levels)
    busy = sum(s["seconds"] for s in levels)
    shares = {"extraction": extract, "scene_bvh_points": scene, "embree_queries": in_embree,
              "numpy_rays_bookkeeping": transport - in_embree, "idle_pool_start_transfer": core_s - busy}
    level_cpu = sum(s["cpu_seconds"] for s in levels)
    setup_cpu = sum(s["cpu_seconds_extract_scene"] for s in levels)
    cpu_shares = {"extraction_scene_bvh_points": setup_cpu, "embree_queries": in_embree_cpu,
                  "numpy_rays_bookkeeping": level_cpu - setup_cpu - in_embree_cpu,
                  "pool_start_transfer": pool_cpu - level_cpu}
    rss_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    total = m["seconds_total"] + t_write
    figures = {
        "volume": f"{args.demo} {'x'.join(map(str, volume.shape_xyz))}",
        "level_sets": len(plan.isovalues),
        "grid": "x".join(map(str, plan.grid.dims_xyz)),
        "points": m["points"],
        "samples_per_point": m["samples_per_point"],
        "seconds_isovalues": m["seconds_plan"],
        "seconds_levels_wall": wall_levels,
        "seconds_grid": m["seconds_grid"],
        "seconds_write": t_write,
        "seconds_total": total,
        "rays_M": m["rays"] / 1e6,
        "walls_share_of_rays": sum(queries["walls", k]["rays"] for k in QUERY_KINDS) / m["rays"],
        "occluded_share_of_rays": sum(queries[s, "occluded"]["rays"] for s in SOURCES) / m["rays"],
        "achieved_Mrays_s": achieved,
        "limit_Mrays_s": limit,
        "fraction_of_limit": achieved / limit,
        "pool_cpu_s": pool_cpu,
        "pool_cores_busy": pool_cpu / wall_levels,
        "fraction_of_limit_per_cpu_s": limit_cpu_s / pool_cpu,
        "embree_in_bake_Mrays_per_cpu_s": m["rays"] / in_embree_cpu / 1e6,
        "replay_rays_M": sum(r["rays"] for r in rates.values()) / 1e6,
        "replay_same_answers": min(r["same_answers"] for r in rates.values()),
        **{f"replay_{s}_{k}_Mrays_s": rates[s, k]["Mrays_s"] for s, k in rates},
        **{f"pool_core_s_{k}": v for k, v in shares.items()},
        "pool_core_s": core_s,
        **{f"pool_cpu_s_{k}": v for k, v in cpu_shares.items()},
        "peak_rss_MiB_main": rss_self,
        "peak_rss_MiB_worker": max(s["peak_rss_mb"] for s in levels),
        "file_MB": size_mb,
        "load_before": load_before,
        "load_after": load_after,
        "cores": os.cpu_count(),
    }
    print(f"demo volume made in {t_demo:.1f} s (not counted)")
    for k, v in figures.items():
        print(f"{k:>40}: {v:.3f}" if isinstance(v, float) else f"{k:>40}: {v}")
    print(f"bake total {total:.1f} s (goal <= 120 s now, 60 s next); {achieved:.2f} Mrays/s over the "
          f"level sets' {wall_levels:.1f} s = {achieved / limit:.0%} of the limit {limit:.2f} Mrays/s "
          f"(raw Embree on a sample of its own rays, {args.processes} threads; goal >= 70 %)")
    print("pool core-seconds: " + ", ".join(f"{k} {v:.1f} s ({v / core_s:.0%})" for k, v in shares.items())
          + f"; then in the main process: grid and level cubes {m['seconds_grid']:.1f} s, "
          f"isovalues {m['seconds_plan']:.1f} s, write {t_write:.1f} s")
    print(f"per CPU-second: the bake's {m['rays'] / pool_cpu / 1e6:.2f} Mrays against the replay's "
          f"{m['rays'] / limit_cpu_s / 1e6:.2f} = {limit_cpu_s / pool_cpu:.0%}; "
          f"the pool kept {pool_cpu / wall_levels:.2f} cores busy; its CPU-seconds: "
          + ", ".join(f"{k} {v:.1f} s ({v / pool_cpu:.0%})" for k, v in cpu_shares.items())
          + f"; Embree inside the bake {m['rays'] / in_embree_cpu / 1e6:.2f} Mrays per CPU-second")
    print(f"load average {load_before:.2f} before, {load_after:.2f} after, on {os.cpu_count()} cores")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
