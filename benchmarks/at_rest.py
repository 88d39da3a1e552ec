"""The viewer at rest: held-out error against paths per vertex, beside the baked view.

    .venv/bin/python benchmarks/at_rest.py [--demos head,folded] [--size 100] [--paths 1,4,16,64,256,1024]
                                           [--bounces 3] [--wall-paths 16] [--out docs/at_rest]

The chart's measure (`benchmarks/speed_accuracy.py`: noise-corrected relative RMS of luminance at
area-drawn vertices of the held-out isovalues, the walls at their own reference points), on the
default bake. The baked point is the hybrid view as the page shows it while the slider moves; the
at-rest points are what it shows after N passes (`worker.ruler.rest`: K bounces traced from the vertex,
then the bake read as a cache), each pass one path per surface vertex and `--wall-paths` per
wall vertex. Both take the same direct light (256 light samples, its noise subtracted: the page's
live shadows converge on their own); the at-rest estimate's own noise after N passes counts as
error, as the user sees it. Writes PREFIX.csv (one row per demo, walls or object, and N) and
PREFIX.png (error against N, one panel per demo).
"""
from __future__ import annotations

import argparse
import csv
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from illumgrid.worker.demos import make_demo
from illumgrid.worker.ruler.accuracy import combined_rms, held_out_isovalues, reference_level_set, reference_walls, shading_error
from illumgrid.worker.bake import BakeSettings, assemble, illuminate_all, plan_bake, write_bake
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.ruler.rest import shade_at_rest, walls_at_rest
from illumgrid.worker.ruler.shade import interpolate_walls, shade_level_set, shade_walls, wall_colours_at

ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / "build" / "accuracy"
DIRECT_SAMPLES = 256


def measure(name: str, size: int, paths: list[int], bounces: int, wall_paths: int, points: int,
            wall_points: int, settings: dict, log) -> list[dict]:
    """The rows of one demo: the baked view (paths 0) and at rest after each N in `paths`."""
    volume = make_demo(name, size)
    plan = plan_bake(volume, BakeSettings.model_validate(settings))
    lo, hi = plan.report["range"]
    refs = [r for c in held_out_isovalues(lo, hi)
            if (r := reference_level_set(volume, plan.scene, float(c), points=points,
                                         cache_dir=CACHE / "references")) is not None]
    wall_refs = [reference_walls(volume, plan.scene, r.isovalue, points=wall_points, cache_dir=CACHE / "references")
                 for r in refs]
    t0 = time.perf_counter()
    results = illuminate_all(volume, plan, processes=2, cache_dir=CACHE / "levels")
    seconds = plan.report.get("seconds", 0.0) + sum(r.stats["seconds"] for r in results) / 2
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "grid.exr"
        write_bake(f, volume, plan, assemble(volume, plan, results))
        gf = read_grid(f)
    log(f"{name} {size}^3: {len(plan.isovalues)} level sets, bake {seconds:.1f} s of 2 processes "
        f"(traced now {time.perf_counter() - t0:.0f} s)")
    baked, direct, wall_direct, wall_baked = [], [], [], []
    for r, w in zip(refs, wall_refs):
        s = shade_level_set(gf, volume, r.isovalue, "hybrid", direct_samples=DIRECT_SAMPLES,
                            rng=np.random.default_rng(2), vertex_index=r.vertex_index)
        baked.append(shading_error(s.radiance, r, s.radiance_stderr))
        direct.append(s)
        L, se = shade_walls(gf, volume, r.isovalue, w, "hybrid", direct_samples=DIRECT_SAMPLES,
                            rng=np.random.default_rng(3))
        shown = interpolate_walls(wall_colours_at(gf.walls.indirect, gf.isovalues, r.isovalue),
                                  np.asarray(w.meta["wall"]), np.asarray(w.meta["st"]))
        wall_baked.append(shading_error(L, w, se))
        wall_direct.append((L - shown, se))
    rows = []

    def row(part, n, errors, seconds_now):
        e, low, high = combined_rms(errors)
        rows.append(dict(demo=name, size=size, part=part, paths=n, bounces=bounces if n else 0,
                         wall_paths_per_pass=wall_paths if part == "walls" and n else "", error=e,
                         error_low=low, error_high=high, bake_seconds=round(seconds, 1),
                         per_isovalue=" ".join(f"{r.isovalue:.4g}:{x.rms:.4f}" for r, x in zip(refs, errors)),
                         python_seconds=round(seconds_now, 1), load=round(os.getloadavg()[0], 1)))
        log(f"  {part:<7} {'baked' if n == 0 else f'{n} paths':>11}  {e:6.2%} [{low:.2%}, {high:.2%}]  "
            + " ".join(f"{x.rms:.2%}" for x in errors))

    row("object", 0, baked, 0.0)
    row("walls", 0, wall_baked, 0.0)
    for n in paths:
        t1 = time.perf_counter()
        errs = []
        for k, (r, s) in enumerate(zip(refs, direct)):
            rest = shade_at_rest(gf, volume, r.isovalue, paths=n, bounces=bounces, direct_samples=1,
                                 rng=np.random.default_rng(1000 * n + k), vertex_index=r.vertex_index)
            # the live direct light as in the baked view, noise subtracted; the estimate's counts
            errs.append(shading_error(s.radiance_direct + rest.radiance_indirect, r, s.radiance_stderr))
        row("object", n, errs, time.perf_counter() - t1)
        t1 = time.perf_counter()
        errs = []
        for k, (w, (d, se)) in enumerate(zip(wall_refs, wall_direct)):
            ind, _ = walls_at_rest(gf, volume, w.isovalue, paths=n * wall_paths, bounces=bounces,
                                   rng=np.random.default_rng(7000 * n + k), points=w.points, normals=w.normals,
                                   wall=np.asarray(w.meta["wall"]))
            errs.append(shading_error(d + ind, w, se))
        row("walls", n, errs, time.perf_counter() - t1)
    return rows


def chart(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    demos = list(dict.fromkeys(r["demo"] for r in rows))
    fig, axes = plt.subplots(1, len(demos), figsize=(4.6 * len(demos), 3.8), squeeze=False, sharey=True)
    for ax, demo in zip(axes[0], demos):
        for part, colour in (("object", "tab:blue"), ("walls", "tab:green")):
            sel = sorted((r for r in rows if r["demo"] == demo and r["part"] == part), key=lambda r: int(r["paths"]))
            at_rest = [r for r in sel if int(r["paths"]) > 0]
            n = [int(r["paths"]) for r in at_rest]
            e = np.array([float(r["error"]) for r in at_rest])
            lo = np.array([float(r["error_low"]) for r in at_rest])
            hi = np.array([float(r["error_high"]) for r in at_rest])
            ax.errorbar(n, 100 * e, yerr=100 * np.abs(np.stack([e - lo, hi - e])), color=colour, marker="o",
                        capsize=2, label=f"{part} at rest (K={at_rest[0]['bounces'] if at_rest else '?'})")
            for r in sel:
                if int(r["paths"]) == 0:
                    ax.axhline(100 * float(r["error"]), color=colour, ls=":", label=f"{part} baked (sliding)")
        ax.axhline(2.0, color="k", lw=0.8, ls="--", label="goal 2 %")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("paths per vertex (passes at rest)")
        ax.set_title(f"{demo} {rows[0]['size']}^3, default bake")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("held-out error, relative RMS luminance (%)")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", default="head,folded")
    ap.add_argument("--size", type=int, default=100)
    ap.add_argument("--paths", default="1,4,16,64,256,1024")
    ap.add_argument("--bounces", type=int, default=3)
    ap.add_argument("--wall-paths", type=int, default=16, help="paths per wall vertex per pass")
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--wall-points", type=int, default=512)
    ap.add_argument("--settings", default="{}", help="bake settings JSON (default: the default bake)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "at_rest"))
    args = ap.parse_args()
    import json

    log = lambda s: print(s, flush=True)
    rows = []
    for demo in args.demos.split(","):
        rows += measure(demo, args.size, [int(n) for n in args.paths.split(",")], args.bounces, args.wall_paths,
                        args.points, args.wall_points, json.loads(args.settings), log)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    chart(rows, out.with_suffix(".png"))
    print(f"wrote {out.with_suffix('.csv')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
