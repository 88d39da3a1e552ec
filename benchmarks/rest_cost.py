"""What one at-rest pass costs: rays per path, BVH nodes per ray, texel fetches per path.

    .venv/bin/python benchmarks/rest_cost.py [--demo head] [--size 100] [--starts 2000] [--paths 16]
                                             [--bounces 3]

The counts behind docs/viewer.md's cost per frame. Rays per path come from the Python twin
(`worker.transport.estimate_radiance` with the at-rest settings: K bounces, no roulette, a cache
at the end), less the start's own shadow ray, which the page does not trace (its direct light is
the live one). The walk's work per ray comes from the page's own BVH (web/light/bvh.js, built and walked
in node as the shader walks it, `closestHit` counting): nodes visited and triangles tested for the
first bounce's closest-hit rays (cosine-weighted from surface and wall starts) and for shadow rays
from the surface to uniform points on the light. Counts, not times: no GPU is needed.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from illumgrid.worker.demos import make_demo
from illumgrid.worker.ruler.accuracy import held_out_isovalues
from illumgrid.worker.bake import BakeSettings, plan_bake
from illumgrid.worker.levelset import extract_level_set
from illumgrid.worker.scene import SurfaceMaterial, scene_geometry, wall_points
from illumgrid.worker.transport import TransportSettings, _cosine_direction, estimate_radiance

ROOT = Path(__file__).resolve().parent.parent

WALK = """
import { readFileSync } from 'node:fs';
const { flattenBvh, closestHit } = await import(process.argv[1] + '/web/light/bvh.js');
// A Buffer may sit inside a larger ArrayBuffer: copy out exactly its bytes.
const bytes = (name) => { const b = readFileSync(process.argv[2] + '/' + name + '.bin'); return b.buffer.slice(b.byteOffset, b.byteOffset + b.byteLength); };
const f32 = (name) => new Float32Array(bytes(name));
const positions = f32('positions'), indices = new Uint32Array(bytes('indices'));
const flat = flattenBvh(positions, new Float32Array(positions.length), indices);
const walk = (name, anyHit) => {
  const o = f32(name + '_o'), d = f32(name + '_d'), tMax = f32(name + '_t');
  const counts = { nodes: 0, triangles: 0 };
  let hits = 0;
  for (let r = 0; r < tMax.length; r++) {
    const h = closestHit(flat, Array.from(o.subarray(3 * r, 3 * r + 3)), Array.from(d.subarray(3 * r, 3 * r + 3)),
                         tMax[r], { anyHit, counts });
    if (h) hits++;
  }
  return { rays: tMax.length, nodes: counts.nodes / tMax.length, triangles: counts.triangles / tMax.length, hits: hits / tMax.length };
};
console.log(JSON.stringify({ nodeCount: flat.nodeCount, depth: flat.depth, triangles: flat.triangleCount,
  surface: walk('surface', false), walls: walk('walls', false), shadow: walk('shadow', true) }));
"""


def cosine_directions(normals: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Cosine-weighted unit directions (m, 3) around unit normals (m, 3), as the tracer draws them."""
    u = rng.random((2, len(normals)))
    return _cosine_direction(np.ascontiguousarray(normals.T), u[0], u[1]).T


def rays_per_path(geometry, points, normals, material, paths: int, bounces: int, rng) -> tuple[float, float]:
    """Closest-hit and shadow rays the twin traces per at-rest path (the start's own shadow ray,
    which the page does not trace, left out): (all rays, closest hits alone)."""
    zero = lambda x, n, prim: np.zeros((3, len(prim)), np.float32)
    settings = TransportSettings()
    run = lambda g, k: estimate_radiance(g, points, normals, material, samples=paths, rng=rng, cache=zero,
                                         settings=settings.model_copy(update={"max_bounces": k})).rays_traced
    # A dark light is not sampled: what is traced then is the closest hits alone.
    dark = dataclasses.replace(geometry, light=geometry.light.model_copy(update={"radiance": (0.0, 0.0, 0.0)}))
    n = len(points) * paths
    return (run(geometry, bounces) - run(geometry, 0)) / n, run(dark, bounces) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--demo", default="head")
    ap.add_argument("--size", type=int, default=100)
    ap.add_argument("--starts", type=int, default=2000, help="surface starts sampled (and as many rays)")
    ap.add_argument("--paths", type=int, default=16, help="paths per start in the twin's ray count")
    ap.add_argument("--bounces", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(5)
    volume = make_demo(args.demo, args.size)
    plan = plan_bake(volume, BakeSettings())
    lo, hi = plan.report["range"]
    iso = float(held_out_isovalues(lo, hi)[1])
    ls = extract_level_set(volume, iso, solid=plan.scene.settings.solid)
    geometry = scene_geometry(plan.scene, ls.vertices, ls.faces)
    pick = rng.choice(len(ls.vertices), min(args.starts, len(ls.vertices)), replace=False)
    points, normals = ls.vertices[pick].astype(np.float64), ls.normals[pick].astype(np.float64)
    walls = wall_points(plan.scene, 32)
    wpick = rng.choice(len(walls.points), min(args.starts, len(walls.points)), replace=False)
    wp, wn = walls.points[wpick].astype(np.float64), walls.normals[wpick].astype(np.float64)
    wall_albedo = np.asarray([plan.scene.walls[k].albedo for k in walls.wall[wpick]], np.float32)
    zero3 = np.zeros(3, np.float32)
    surface_rays = rays_per_path(geometry, points, normals, plan.scene.object_material(), args.paths,
                                 args.bounces, rng)
    wall_rays = rays_per_path(geometry, wp, wn, SurfaceMaterial(albedo=wall_albedo, transmission=zero3, Le=zero3),
                              max(1, args.paths // 4), args.bounces, rng)

    eps = 1e-5 * geometry.diagonal
    light = plan.scene.light
    corner, lu, lv = (np.asarray(a, np.float64) for a in (light.corner, light.u, light.v))
    y = corner + rng.random((len(points), 1)) * lu + rng.random((len(points), 1)) * lv
    o_shadow = points + eps * normals
    lit = np.einsum("mc,mc->m", y - points, normals) > 0
    with tempfile.TemporaryDirectory() as tmp:
        save = lambda name, a, dtype=np.float32: np.ascontiguousarray(a, dtype).tofile(Path(tmp) / f"{name}.bin")
        save("positions", ls.vertices)
        save("indices", ls.faces, np.uint32)
        for name, o, d, t in (("surface", points + eps * normals, cosine_directions(normals, rng), np.full(len(points), 3.4e38)),
                              ("walls", wp + eps * wn, cosine_directions(wn, rng), np.full(len(wp), 3.4e38)),
                              ("shadow", o_shadow[lit], (y - o_shadow)[lit], np.full(lit.sum(), 1 - 1e-5))):
            save(f"{name}_o", o)
            save(f"{name}_d", d)
            save(f"{name}_t", t)
        out = subprocess.run(["node", "--input-type=module", "-e", WALK, str(ROOT), tmp], capture_output=True,
                             text=True, check=True, timeout=900)
    walk = json.loads(out.stdout)
    print(f"{args.demo} {args.size}^3, isovalue {iso:.4g}: {len(ls.vertices)} vertices, {walk['triangles']} triangles, "
          f"BVH {walk['nodeCount']} nodes, depth {walk['depth']}; K = {args.bounces}")
    print(f"rays per path (closest hits + shadow rays, the twin): surface start {surface_rays[0]:.2f} "
          f"({surface_rays[1]:.2f} + {surface_rays[0] - surface_rays[1]:.2f}), wall start {wall_rays[0]:.2f} "
          f"({wall_rays[1]:.2f} + {wall_rays[0] - wall_rays[1]:.2f}); at most {args.bounces} + {args.bounces}")
    for name in ("surface", "walls", "shadow"):
        w = walk[name]
        print(f"{name:8s} rays: {w['nodes']:.1f} nodes visited, {w['triangles']:.1f} triangles tested per ray, "
              f"{100 * w['hits']:.0f} % hit the object ({w['rays']} rays)")


if __name__ == "__main__":
    main()
