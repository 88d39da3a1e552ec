"""Floors of models of the indirect light: oracles on the calibrated references, no page needed.

    .venv/bin/python benchmarks/indirect_floors.py [--demo head] [--size 100] [--quick]

Every figure is the held-out error of `benchmarks/speed_accuracy.py` (noise-corrected relative RMS
of luminance at 1024 area-drawn vertices per held-out isovalue), with the direct light taken from
the reference itself, so that what is left is the indirect model's own error. Candidates:

- ``cubes``: the shipped per-level ambient cubes (`worker.levelcubes`), and variants of their fit;
- ``surface kNN``: the bracketing baked levels' own samples (one per grid cell, 16 paths), looked
  up at the held-out vertex by a Gaussian-weighted k-nearest average that weights normals by
  ``max(0, n . n_i)^2``, with or without first moving the vertex onto the baked level set by
  Newton steps ``x' = x + (c_k - c) grad f / |grad f|^2`` (a representation at the surface's
  own resolution);
- ``dense``: every vertex of the bracketing levels traced (8 paths), then the same lookup;
- ``own level``: the held-out level set itself baked (its representative points traced with 16,
  64 or 256 paths) and looked up the same way: a perfect interpolation in value, so the floor of
  any model fed the bake's spatial sampling;
- ``AO-modulated``: the own-level samples divided by their local ambient occlusion (rays of 1-2
  grid cells against the level set), smoothed, multiplied back by the vertex's own occlusion;
- ``near field``: the indirect light split in two: the object's near field (first bounces that
  meet the object within R of the point, the direct light there reflected once, traced) and the
  rest. The rest is fitted and looked up as the shipped cubes (or the own level's samples), the
  near field traced exactly at the held-out vertex: the floor of any model that computes the
  near field live where the surface is (the page would have to trace it);
- ``at rest``: the viewer at rest (`worker.ruler.rest`): K bounces traced from the held-out vertex
  with the direct light at every hit, then the shipped bake read as a cache where the path ends,
  after N paths per vertex; the estimator's own noise counts as error here (it is what the page
  shows after N paths), and the walls the same;
- walls: the baked colour vectors raw and smoothed (`worker.scene.smooth_walls`), and the floor
  of the wall mesh itself (the held-out isovalue's walls traced with 2048 paths per vertex).

Writes docs/indirect_floors.csv (one row per candidate) and prints the table. With
``--families near,walls`` only those families run, and their rows replace the same demo's and
size's rows of those families in the CSV.
"""
from __future__ import annotations

import argparse
import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from illumgrid.worker.demos import make_demo
from illumgrid.worker.ruler.accuracy import (_cosine_direction, held_out_isovalues, luminance, reference_level_set,
                                       reference_walls, shading_error)
from illumgrid.worker.bake import (BakeSettings, assemble, extraction_volume, illuminate_all, level_cubes,
                                   plan_bake, write_bake)
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.ruler.rest import walls_at_rest, shade_at_rest
from illumgrid.worker.grid import grid_spec_for
from illumgrid.worker.levelcubes import LevelCubes, bracket_levels, sample_level_cubes, splat_level_cubes
from illumgrid.worker.levelset import extract_level_set, representative_points
from illumgrid.worker.rays import RayScene, offset
from illumgrid.worker.scene import scene_geometry, smooth_walls, wall_points
from illumgrid.worker.ruler.shade import interpolate_walls, wall_colours_at
from illumgrid.worker.transport import TransportSettings, estimate_radiance

ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / "build" / "accuracy"
# --families keys and the CSV family names each one writes
FAMILY_NAMES = {"cubes": ("cubes",), "knn": ("surface kNN",), "dense": ("dense",),
                "own": ("own level", "AO-modulated"), "near": ("near field",), "walls": ("walls",),
                "rest": ("at rest", "walls at rest")}


class Field:
    """The volume's value and gradient (world units), trilinear, for Newton steps onto a level."""

    def __init__(self, volume):
        self.volume = volume
        sp = np.asarray(volume.spacing)
        v = volume.values.astype(np.float64)
        self.values = v
        gz, gy, gx = np.gradient(v, sp[2], sp[1], sp[0])
        self.gradient = (gx, gy, gz)

    def project(self, points: np.ndarray, isovalue: float, steps: int = 3) -> np.ndarray:
        p = np.asarray(points, np.float64).copy()
        for _ in range(steps):
            kji = self.volume.world_to_index(p).T
            f = map_coordinates(self.values, kji, order=1, mode="nearest")
            g = np.stack([map_coordinates(a, kji, order=1, mode="nearest") for a in self.gradient], 1)
            p += ((isovalue - f) / np.maximum((g * g).sum(1), 1e-12))[:, None] * g
        return p


def knn_lookup(points, normals, values, x, n, *, k: int, h: float) -> np.ndarray:
    """Gaussian (width h, world units) and normal-weighted mean of the k nearest samples at x."""
    k = min(k, len(points))
    d, j = cKDTree(points).query(x, k=k)
    d, j = d.reshape(len(x), k), j.reshape(len(x), k)
    w = np.exp(-0.5 * (d / h) ** 2) * np.clip(np.einsum("nc,nkc->nk", n, normals[j]), 0, None) ** 2 + 1e-12
    return np.einsum("nk,nkc->nc", w, values[j]) / w.sum(1, keepdims=True)


def occlusion(level_set, index, rays: int, reach: float, rng) -> np.ndarray:
    """Unoccluded fraction of the cosine-weighted hemisphere within `reach` (world units)."""
    scene = RayScene(level_set.vertices[level_set.faces])
    p = np.repeat(level_set.vertices[index], rays, 0)
    n = np.repeat(level_set.normals[index], rays, 0)
    u = rng.random((2, len(p)), dtype=np.float32)
    d = np.ascontiguousarray(_cosine_direction(np.ascontiguousarray(n.T), u[0], u[1]).T)
    blocked = scene.occluded(offset(p, n, 1e-3), d, np.full(len(p), np.float32(reach)))
    return 1.0 - blocked.reshape(-1, rays).mean(1)


def near_field(geometry, scene, points, normals, reach: float, rays: int, rng) -> np.ndarray:
    """The object's near field at `points` (n, 3), W/(sr m^2) RGB: rho times the mean over
    cosine-weighted directions of the direct light leaving the object where a ray first meets it
    within `reach` (world units; zero where it meets nothing or a wall first), one light sample a
    hit. The hit's normal is its face's, turned to the ray."""
    obj = geometry.materials.index("object")
    scene_rays = geometry.ray_scene(threads=2)
    p = np.repeat(points, rays, 0).astype(np.float32)
    n = np.repeat(normals, rays, 0).astype(np.float32)
    u = rng.random((2, len(p)), dtype=np.float32)
    d = np.ascontiguousarray(_cosine_direction(np.ascontiguousarray(n.T), u[0], u[1]).T)
    o = offset(p, n, np.float32(1e-5 * geometry.diagonal))
    hits = scene_rays.intersect(o, d)
    near = np.isfinite(hits.t) & (hits.t < reach)
    near[near] = geometry.material[hits.prim[near]] == obj
    light = np.zeros((len(p), 3), np.float32)
    if near.any():
        tri = geometry.triangles[hits.prim[near]]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn /= np.linalg.norm(fn, axis=1, keepdims=True)
        fn *= -np.sign(np.einsum("nc,nc->n", fn, d[near]))[:, None]
        at = o[near] + d[near] * hits.t[near][:, None]
        light[near] = estimate_radiance(geometry, at, fn, scene.object_material(), samples=1, rng=rng,
                                        settings=TransportSettings(max_bounces=1)).direct
    rho = np.asarray(scene.object_material().albedo, np.float32)
    return rho * light.reshape(len(points), rays, 3).mean(1)


def tail_shares(refs, predict, share: float = 0.01) -> list[float]:
    """Per held-out isovalue, the fraction of the (area-weighted) squared luminance error that the
    `share` of its vertices with the largest errors carry."""
    out = []
    for r in refs:
        sq = r.weight * (luminance(r.direct + predict(r)) - luminance(r.radiance)) ** 2
        top = np.sort(sq)[::-1][:max(1, int(share * len(sq)))]
        out.append(float(top.sum() / max(sq.sum(), 1e-30)))
    return out


def error(refs, predict) -> tuple[float, list[float]]:
    """RMS over the held-out isovalues of the error of reference direct + predicted indirect."""
    e = [shading_error(r.direct + predict(r), r).rms for r in refs]
    return float(np.sqrt(np.mean(np.square(e)))), e


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", default="head")
    ap.add_argument("--size", type=int, default=100)
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--quick", action="store_true", help="skip the dense and 256-path oracles")
    ap.add_argument("--families", default="all",
                    help="comma-separated: cubes,knn,dense,own,near,walls,rest (default all)")
    ap.add_argument("--bounces", default="1,2,3,4", help="rest: the K values")
    ap.add_argument("--paths", default="16,64,256,1024", help="rest: paths per vertex")
    ap.add_argument("--out", default=str(ROOT / "docs" / "indirect_floors.csv"))
    args = ap.parse_args()
    families = set(FAMILY_NAMES) if args.families == "all" else set(args.families.split(","))
    if families - set(FAMILY_NAMES):
        ap.error(f"unknown families {sorted(families - set(FAMILY_NAMES))}; use {','.join(FAMILY_NAMES)}")
    volume = make_demo(args.demo, args.size)
    plan = plan_bake(volume, BakeSettings())
    results = sorted(illuminate_all(volume, plan, processes=2, cache_dir=CACHE / "levels"), key=lambda r: r.index)
    lo, hi = plan.report["range"]
    refs = [r for c in held_out_isovalues(lo, hi)
            if (r := reference_level_set(volume, plan.scene, float(c), points=args.points,
                                         cache_dir=CACHE / "references")) is not None]
    iso = np.asarray(plan.isovalues)
    counts = np.array([len(r.points) for r in results])
    cell = float(np.min(plan.grid.spacing))
    voxel = float(np.min(volume.spacing))
    field = Field(volume)
    rows = []

    def report(family, name, value):
        total, per = value
        rows.append({"demo": args.demo, "size": args.size, "family": family, "candidate": name, "error": total,
                     "per_isovalue": " ".join(f"{r.isovalue:.4g}:{e:.4f}" for r, e in zip(refs, per))})
        print(f"{family:<12} {name:<44} {total:7.2%}   " + " ".join(f"{e:.2%}" for e in per), flush=True)

    def bracketed(r, lookup, newton: bool):
        l0, l1, t = bracket_levels(iso, counts, r.isovalue)
        at = lambda l: lookup(l, field.project(r.points, iso[l]) if newton else r.points, r.normals)
        return at(l0) if t == 0 or l0 == l1 else (1 - t) * at(l0) + t * at(l1)

    def own_level(samples: int) -> dict:
        """The held-out level sets themselves baked with `samples` paths, by isovalue."""
        s = BakeSettings.model_validate({"isovalues": {"method": "explicit", "values": [r.isovalue for r in refs],
                                                       "min_count": 1}, "transport": {"samples": samples}})
        own = sorted(illuminate_all(volume, plan_bake(volume, s), processes=2, cache_dir=CACHE / "levels"),
                     key=lambda x: x.index)
        return {r.isovalue: x for r, x in zip(refs, own)}

    if "cubes" in families:  # the shipped model and its fit's parameters
        shipped = assemble(volume, plan, results).levels
        report("cubes", "shipped (32 points, k 32, h 1 cell)",
               error(refs, lambda r: sample_level_cubes(shipped, r.isovalue, r.points, r.normals)))
        print("  the 1 % of vertices with the largest errors carry "
              + " / ".join(f"{t:.0%}" for t in tail_shares(
                  refs, lambda r: sample_level_cubes(shipped, r.isovalue, r.points, r.normals)))
              + " of the squared error", flush=True)
        for res, k, h, reach in [(32, 64, 1.5, 4.0), (48, 64, 1.5, 4.0), (24, 32, 1.0, 3.0)]:
            spec = grid_spec_for(volume, res)
            values = np.stack([splat_level_cubes(x.points, x.normals, x.indirect, spec, k=k, smoothing=h * spec.cell,
                                                 radius=reach * spec.cell) for x in results])
            cubes = LevelCubes(values=values, spec=spec, isovalues=iso, samples=counts)
            report("cubes", f"{res} points, k {k}, h {h} cells, reach {reach}",
                   error(refs, lambda r: sample_level_cubes(cubes, r.isovalue, r.points, r.normals)))

    if "knn" in families:
        # the baked samples at the surface's own resolution
        for K, h in [(32, 1.0), (64, 2.0)]:
            for newton in (False, True):
                look = lambda l, x, n: knn_lookup(results[l].points, results[l].normals, results[l].indirect, x, n,
                                                  k=K, h=h * cell)
                report("surface kNN", f"k {K}, h {h} cells{', Newton steps' if newton else ''}",
                       error(refs, lambda r: bracketed(r, look, newton)))

    if "dense" in families and not args.quick:  # every vertex of the bracketing levels traced
        dense = {}

        def dense_level(l):
            if l not in dense:
                ls = extract_level_set(volume, float(iso[l]))
                est = estimate_radiance(scene_geometry(plan.scene, ls.vertices, ls.faces), ls.vertices, ls.normals,
                                        plan.scene.object_material(), samples=8, rng=np.random.default_rng(l))
                dense[l] = (ls.vertices, ls.normals, est.indirect)
            return dense[l]
        for K, h in [(64, 1.5), (256, 3.0)]:
            for newton in (False, True):
                look = lambda l, x, n: knn_lookup(*dense_level(l), x, n, k=K, h=h * voxel)
                report("dense", f"every vertex, 8 paths, k {K}, h {h} voxels{', Newton' if newton else ''}",
                       error(refs, lambda r: bracketed(r, look, newton)))

    if "own" in families:
        # the held-out level set itself baked: the floor of the bake's spatial sampling
        for samples in (16, 64) if args.quick else (16, 64, 256):
            look = own_level(samples)
            for K, h in [(1, 1e-6), (16, 1.0), (64, 2.0)]:
                report("own level", f"{samples} paths, k {K}, h {h:g} cells",
                       error(refs, lambda r: knn_lookup(look[r.isovalue].points, look[r.isovalue].normals,
                                                        look[r.isovalue].indirect, r.points, r.normals,
                                                        k=K, h=h * cell)))
            if samples == 64:  # local occlusion as the fine-scale factor
                for reach in (1.0, 2.0):
                    def modulated(r):
                        x = look[r.isovalue]
                        ls = extract_level_set(volume, r.isovalue)
                        baked = extraction_volume(volume, plan).extract(r.isovalue)  # where the samples lie
                        rng = np.random.default_rng(5)
                        a_samples = occlusion(baked, representative_points(baked, plan.grid), 64, reach * cell, rng)
                        a_vertex = occlusion(ls, r.vertex_index, 64, reach * cell, rng)
                        ratio = x.indirect / np.maximum(a_samples, 0.05)[:, None]
                        return knn_lookup(x.points, x.normals, ratio, r.points, r.normals, k=16, h=cell) * a_vertex[:, None]
                    report("AO-modulated", f"own level, 64 paths, occlusion within {reach:g} cells", error(refs, modulated))

    if "near" in families:  # the object's near field traced at the held-out vertex, the rest modelled
        ev = extraction_volume(volume, plan)
        rng = np.random.default_rng(11)
        def geometry_of(ls):
            return None if ls is None else scene_geometry(plan.scene, ls.vertices, ls.faces)

        def near(geometry, x, reach, rays):
            if geometry is None or len(x.points) == 0:
                return np.zeros_like(x.indirect)
            return near_field(geometry, plan.scene, x.points, x.normals, reach, rays, rng)

        held = {r.isovalue: geometry_of(extract_level_set(volume, r.isovalue)) for r in refs}
        baked = [geometry_of(ev.extract(float(x.isovalue))) for x in results]
        owns = {samples: own_level(samples) for samples in ((64,) if args.quick else (64, 256))}
        for reach in (0.5, 1.0, 2.0):
            target = {r.isovalue: near_field(held[r.isovalue], plan.scene, r.points, r.normals, reach * cell, 512, rng)
                      for r in refs}
            rest = [replace(x, indirect=x.indirect - near(g, x, reach * cell, 64)) for g, x in zip(baked, results)]
            cubes = level_cubes(volume, plan, rest)
            report("near field", f"shipped cubes of the rest, near field within {reach:g} cells",
                   error(refs, lambda r: sample_level_cubes(cubes, r.isovalue, r.points, r.normals) + target[r.isovalue]))
            for samples, look in owns.items():  # the rest of the held-out level itself
                # the samples lie on the held-out level's own mesh
                rest = {c: x.indirect - near(held[c], x, reach * cell, 128) for c, x in look.items()}
                report("near field", f"own level's rest, {samples} paths, k 16, near field within {reach:g} cells",
                       error(refs, lambda r: knn_lookup(look[r.isovalue].points, look[r.isovalue].normals,
                                                        rest[r.isovalue], r.points, r.normals, k=16, h=cell)
                             + target[r.isovalue]))
    if "rest" in families:  # the viewer at rest: K bounces traced, then the bake as the cache
        baked_file = CACHE / f"{args.demo}_{args.size}_{volume.content_hash()[:12]}_default.exr"
        if not baked_file.exists():
            baked_file.parent.mkdir(parents=True, exist_ok=True)
            write_bake(baked_file, volume, plan, assemble(volume, plan, results))
        gf = read_grid(baked_file)
        wall_refs = [reference_walls(volume, plan.scene, r.isovalue, points=512, cache_dir=CACHE / "references")
                     for r in refs]
        for K in map(int, args.bounces.split(",")):
            for N in map(int, args.paths.split(",")):
                rng = np.random.default_rng(K * 7919 + N)
                rest = {r.isovalue: shade_at_rest(gf, volume, r.isovalue, paths=N, bounces=K, rng=rng,
                                                  vertex_index=r.vertex_index, direct_samples=1).radiance_indirect
                        for r in refs}
                report("at rest", f"{K} bounces, then the cache, {N} paths", error(refs, lambda r: rest[r.isovalue]))
                e = []
                for w in wall_refs:
                    ind, _ = walls_at_rest(gf, volume, w.isovalue, paths=N, bounces=K, rng=rng, points=w.points,
                                           normals=w.normals, wall=np.asarray(w.meta["wall"]))
                    e.append(shading_error(ind + w.direct, w).rms)
                report("walls at rest", f"{K} bounces, then the cache, {N} paths",
                       (float(np.sqrt(np.mean(np.square(e)))), e))

    if "walls" in families:
        # the walls
        wall_refs = [reference_walls(volume, plan.scene, r.isovalue, points=512, cache_dir=CACHE / "references")
                     for r in refs]
        res = plan.settings.wall_resolution

        def wall_error(colours_at):
            e = []
            for w in wall_refs:
                shown = interpolate_walls(colours_at(w.isovalue), np.asarray(w.meta["wall"]), np.asarray(w.meta["st"]))
                e.append(shading_error(shown + w.direct, w).rms)
            return float(np.sqrt(np.mean(np.square(e)))), e

        raw = np.stack([x.wall_indirect for x in results])
        for sigma in (0.0, 0.7, 1.0, 1.5):
            smooth = smooth_walls(raw, res, sigma)
            report("walls", f"baked, {plan.settings.wall_samples} paths, smoothed {sigma:g} cells",
                   wall_error(lambda c: wall_colours_at(smooth, iso, c)))
        if not args.quick:
            for mesh, paths in ((16, 2048), (32, 2048)):
                own = {}
                for w in wall_refs:
                    ls = extract_level_set(volume, w.isovalue)
                    wp = wall_points(plan.scene, mesh)
                    own[w.isovalue] = estimate_radiance(scene_geometry(plan.scene, ls.vertices, ls.faces), wp.points,
                                                        wp.normals, wp.material(), samples=paths,
                                                        rng=np.random.default_rng(0)).indirect
                for sigma in (0.0, 1.0):
                    report("walls", f"own isovalue, mesh {mesh}, {paths} paths, smoothed {sigma:g}",
                           wall_error(lambda c: smooth_walls(own[c], mesh, sigma)))

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.families != "all" and out.exists():  # keep the rows of the families not run
        names = {n for key in families for n in FAMILY_NAMES[key]}
        with open(out, newline="") as f:
            kept = [row for row in csv.DictReader(f)
                    if not (row["demo"] == args.demo and int(row["size"]) == args.size and row["family"] in names)]
        rows = kept + rows
    with open(out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
