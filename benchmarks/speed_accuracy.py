"""Speed against accuracy: held-out error of what the viewer shows against bake time, per method.

For each demo volume, references are traced at held-out isovalues (`worker.ruler.accuracy`, cached on
disk); every configuration is baked (level results cached too), written to and read back from
the grid file, shaded as the viewer does (`worker.ruler.shade`) and compared. Bake time is the time on
2 processes: isovalue choice + (sum of the level sets' illumination seconds) / 2 + assembly,
taken from the level results' own timings so that cached re-runs report the same figures.

    .venv/bin/python benchmarks/speed_accuracy.py [--quick] [--demos head,fluid,...] [--out PREFIX]

writes docs/speed_accuracy.png (error against time, log-log, Pareto front per panel) and
docs/speed_accuracy.csv (one row per configuration and mode), or PREFIX.png / PREFIX.csv; the
rows of demos not run this time are kept from the CSV already there.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from illumgrid.worker.demos import make_demo, make_head
from illumgrid.worker.ruler.accuracy import (ambient_occlusion, combined_rms, fit_scale, headlight, held_out_isovalues,
                             luminance, reference_level_set, reference_walls, shading_error)
from illumgrid.worker.bake import BakeSettings, assemble, illuminate_all, plan_bake, write_bake
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.levelset import extract_level_set
from illumgrid.worker.ruler.shade import shade_level_set, shade_walls

ROOT = Path(__file__).resolve().parent.parent
PROCESSES = 2

# Illumination configurations (what the level sets' tracing depends on) ...
LIGHT_FULL = {
    # every configuration states its isovalues, grid and paths: the bake's defaults move
    "adaptive r64 s32": {"isovalues": {"method": "adaptive"}, "grid": {"resolution": 64},
                         "transport": {"samples": 32}},
    "adaptive r32 s16": {"isovalues": {"method": "adaptive"}, "grid": {"resolution": 32},
                         "transport": {"samples": 16}},
    "adaptive r64 s8": {"isovalues": {"method": "adaptive"}, "grid": {"resolution": 64},
                        "transport": {"samples": 8}},
    "uniform24 r64 s16": {"isovalues": {"method": "uniform", "count": 24}, "grid": {"resolution": 64},
                          "transport": {"samples": 16}},
    "adaptive15-50 r64 s32": {"isovalues": {"method": "adaptive", "min_count": 15, "max_count": 50}, "grid": {"resolution": 64},
                              "transport": {"samples": 32}},
    "uniform48 r64 s16": {"isovalues": {"method": "uniform", "count": 48}, "grid": {"resolution": 64},
                          "transport": {"samples": 16}},
    # the default's rays spread over more level sets
    "uniform48 r64 s8": {"isovalues": {"method": "uniform", "count": 48}, "grid": {"resolution": 64},
                         "transport": {"samples": 8}},
    "uniform32 r64 s12": {"isovalues": {"method": "uniform", "count": 32}, "grid": {"resolution": 64},
                          "transport": {"samples": 12}},
    "uniform24 r64 s32": {"isovalues": {"method": "uniform", "count": 24}, "grid": {"resolution": 64},
                          "transport": {"samples": 32}},
    "uniform24 r64 s64": {"isovalues": {"method": "uniform", "count": 24}, "grid": {"resolution": 64},
                          "transport": {"samples": 64}},
    "uniform24 r128 s32": {"isovalues": {"method": "uniform", "count": 24}, "grid": {"resolution": 128},
                           "transport": {"samples": 32}},
    "uniform24 r128 s16": {"isovalues": {"method": "uniform", "count": 24}, "grid": {"resolution": 128},
                           "transport": {"samples": 16}},
    # 24 level sets, half of them placed as uniform, half by the gradient (sampling.IsovalueSettings.mix)
    "mixed24 r64 s16": {"isovalues": {"method": "mixed", "count": 24, "mix": 0.5}, "grid": {"resolution": 64},
                        "transport": {"samples": 16}},
    "mixed24 m0.25 r64 s16": {"isovalues": {"method": "mixed", "count": 24, "mix": 0.25}, "grid": {"resolution": 64},
                              "transport": {"samples": 16}},
}
LIGHT_HIRES = {"adaptive r128 s4": {"isovalues": {"method": "adaptive"}, "grid": {"resolution": 128}, "transport": {"samples": 4}}}
LIGHT_SMALL = {k: LIGHT_FULL[k] for k in ("adaptive r64 s32", "adaptive r32 s16", "adaptive r64 s8",
                                          "uniform24 r64 s16", "uniform24 r64 s32")}
LIGHT_QUICK = {"adaptive r32 s16": LIGHT_FULL["adaptive r32 s16"],
               "adaptive r32 s4": {"isovalues": {"method": "adaptive"}, "grid": {"resolution": 32}, "transport": {"samples": 4}}}
# ... and ways of turning one illumination into a grid and looking it up (cheap: no tracing);
# hybrid rows take their indirect light from the per-level cubes (level_resolution, default 32)
# unless the assembly turns them off.
ASSEMBLY = {
    "bracket k16": ({"method": "bracket", "neighbours": 16, "smoothing_cells": 1.0}, "linear"),
    "shepard k16": ({"method": "shepard", "neighbours": 16, "smoothing_cells": 1.0}, "linear"),
    # the paper's Shepard: plain inverse distance, the nearest sample dominates
    "shepard k16 h0": ({"method": "shepard", "neighbours": 16, "smoothing_cells": 0.0}, "linear"),
}
ASSEMBLY_EXTRA = {  # on the default illumination only
    "bracket k16 no level cubes": ({"method": "bracket", "neighbours": 16, "smoothing_cells": 1.0,
                                    "level_resolution": 0}, "linear"),
    "bracket k16 level cubes 16": ({"method": "bracket", "neighbours": 16, "smoothing_cells": 1.0,
                                    "level_resolution": 16}, "linear"),
    "bracket k16 level cubes 64": ({"method": "bracket", "neighbours": 16, "smoothing_cells": 1.0,
                                    "level_resolution": 64}, "linear"),
    "bracket k4": ({"method": "bracket", "neighbours": 4, "smoothing_cells": 1.0}, "linear"),
    "bracket k16 h0": ({"method": "bracket", "neighbours": 16, "smoothing_cells": 0.0}, "linear"),
    "bracket k32 h2": ({"method": "bracket", "neighbours": 32, "smoothing_cells": 2.0}, "linear"),
    "shepard k32 p1": ({"method": "shepard", "neighbours": 32, "power": 1.0, "smoothing_cells": 1.0}, "linear"),
    "bracket k16 nearest": ({"method": "bracket", "neighbours": 16, "smoothing_cells": 1.0}, "nearest"),
}
COLOURS = {"grid": "tab:blue", "hybrid": "tab:orange", "local": "tab:gray", "ao": "tab:green",
           "tolerance": "tab:purple"}  # tolerance: hybrid bakes to a tolerance (benchmarks/error_estimate.py)


def merged(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = merged(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def light_plan(volume, overrides: dict):
    """The plan of a configuration, and the canonical plan its level sets are traced with.

    The canonical plan lists the isovalues explicitly and fixes the grid's interpolation fields,
    so configurations that trace the same level sets share the cached level results.
    """
    settings = BakeSettings.model_validate(overrides)
    plan = plan_bake(volume, settings)
    canon = settings.model_copy(update={
        "isovalues": settings.isovalues.model_copy(update={"method": "explicit", "values": list(plan.isovalues),
                                                           "min_count": 1}),
        "grid": settings.grid.model_copy(update={"method": "bracket", "neighbours": 16, "power": 2.0,
                                                 "smoothing_cells": 1.0})})  # level_resolution: not in light_hash
    return plan, dataclasses.replace(plan, settings=canon)


def bake_seconds(plan, results, seconds_grid: float) -> float:
    """Bake time on PROCESSES processes from the recorded per-level timings."""
    return plan.report.get("seconds", 0.0) + sum(r.stats["seconds"] for r in results) / PROCESSES + seconds_grid


def demo_volume(name: str, size: int):
    """A demo by name; ``head-2mm`` is the head with its blur and noise fixed at 2 mm in world
    units (`make_head`), the same object at every size (the head itself at 100^3)."""
    return make_head(size, noise_mm=2.0) if name == "head-2mm" else make_demo(name, size)


def run_demo(name: str, size: int, light: dict, extra: bool, cache: Path, points: int,
             log, wall_points: int = 512, held_out_size: int | None = None,
             only_assemblies: tuple[str, ...] = (), preset: str = "cornell") -> list[dict]:
    """The rows of one demo; held out at fixed fractions of its value range, or of the range the
    same demo has at `held_out_size` (the same isovalues at every size of one object). Every
    bake and reference is in the scene `preset` (`worker.scene.PRESETS`)."""
    volume = demo_volume(name, size)
    scene = {"scene": {"preset": preset}}
    light = {k: merged(v, scene) for k, v in light.items()}
    default_plan = plan_bake(volume, BakeSettings.model_validate(scene))
    lo, hi = default_plan.report["range"]
    if held_out_size is not None and held_out_size != size:
        lo, hi = plan_bake(demo_volume(name, held_out_size), BakeSettings()).report["range"]
    refs = []
    for c in held_out_isovalues(lo, hi):
        ref = reference_level_set(volume, default_plan.scene, float(c), points=points,
                                  cache_dir=cache / "references")
        if ref is not None:
            refs.append(ref)
            log(f"  reference c={c:.4g}: {ref.samples} paths/vertex, stderr {ref.relative_stderr:.2%}")
    wall_refs = {r.isovalue: reference_walls(volume, default_plan.scene, r.isovalue, points=wall_points,
                                             cache_dir=cache / "references") for r in refs}
    level_sets = {r.isovalue: extract_level_set(volume, r.isovalue) for r in refs}
    ref_stderr = float(np.sqrt(np.mean([r.relative_stderr ** 2 for r in refs])))
    rows = []

    def row(config, mode, seconds, errors, wall_errors=(), **kw):
        e = np.array([x.rms for x in errors])
        w = np.array([x.rms for x in wall_errors])
        kw["wall_error"] = float(np.sqrt(np.mean(w ** 2))) if len(w) else ""
        kw["wall_bias"] = float(np.mean([x.bias for x in wall_errors])) if len(w) else ""
        kw["wall_per_isovalue"] = " ".join(f"{r.isovalue:.4g}:{x.rms:.3f}" for r, x in zip(refs, wall_errors))
        error, low, high = combined_rms(errors)
        rows.append(dict(demo=name, size=size, held_out_from=held_out_size or size, preset=preset, config=config, mode=mode, seconds=seconds,
                         error=error, error_low=low, error_high=high,
                         error_max=float(e.max()),
                         p95=float(np.mean([x.p95 for x in errors])),
                         bias=float(np.mean([x.bias for x in errors])),
                         per_isovalue=" ".join(f"{r.isovalue:.4g}:{x.rms:.3f}" for r, x in zip(refs, errors)),
                         reference_stderr=ref_stderr, load=round(os.getloadavg()[0], 1), **kw))
        walls = f", walls {rows[-1]['wall_error']:.2%}" if len(w) else ""
        log(f"  {config:<34} {mode:<7} {seconds:8.1f} s  error {rows[-1]['error']:.2%} [{low:.2%}, {high:.2%}]"
            f" (max {rows[-1]['error_max']:.2%}){walls}")

    # baselines: local lighting (headlight along the camera's forward axis) and vicinity shading
    forward = np.asarray(default_plan.scene.forward)
    albedo = default_plan.scene.object.albedo
    pred = [luminance(headlight(r.normals, forward, albedo)) for r in refs]
    a = fit_scale(pred, refs)
    errs = [shading_error(a * headlight(r.normals, forward, albedo), r) for r in refs]
    row("headlight (fitted scale)", "local", 0.1, errs, levels=0, points=0, samples=0)
    t0, ao_rays, ao = time.perf_counter(), 64, []
    for r in refs:
        ao.append(ambient_occlusion(level_sets[r.isovalue], r.vertex_index, ao_rays,
                                    np.random.default_rng(1)))
    per_vertex = (time.perf_counter() - t0) / sum(len(r.vertex_index) for r in refs)
    vertices = np.mean([r.meta["vertices"] for r in refs])
    a = fit_scale(ao, refs)
    tint = np.asarray(albedo) / luminance(np.asarray(albedo))
    errs = [shading_error(a * o[:, None] * tint[None], r) for o, r in zip(ao, refs)]
    # AO time: every vertex of as many level sets as the default bake has
    row(f"ambient occlusion {ao_rays} rays (fitted)", "ao", per_vertex * vertices * len(default_plan.isovalues),
        errs, levels=len(default_plan.isovalues), points=int(vertices), samples=ao_rays)

    with tempfile.TemporaryDirectory() as tmp:
        for lname, over in light.items():
            plan, canon = light_plan(volume, over)
            t0 = time.perf_counter()
            results = illuminate_all(volume, canon, processes=PROCESSES, cache_dir=cache / "levels")
            traced = time.perf_counter() - t0
            assemblies = dict(ASSEMBLY, **(ASSEMBLY_EXTRA if extra and lname == "uniform24 r64 s16" else {}))
            if " r128 " in lname:  # the grid's samples at its own resolution in the cubes too
                assemblies["bracket k16 level cubes 128"] = ({"method": "bracket", "neighbours": 16,
                                                              "smoothing_cells": 1.0, "level_resolution": 128}, "linear")
            if lname.startswith("adaptive15-50"):
                assemblies = {"shepard k16 h0": ASSEMBLY["shepard k16 h0"]}  # the paper's own method
            if only_assemblies:
                assemblies = {k: v for k, v in assemblies.items() if k in only_assemblies}
            for aname, (grid_over, lookup) in assemblies.items():
                settings = plan.settings.model_copy(update={"grid": plan.settings.grid.model_copy(update=grid_over)})
                p = dataclasses.replace(canon, settings=settings)
                t1 = time.perf_counter()
                assembled = assemble(volume, p, results)
                seconds = bake_seconds(plan, results, time.perf_counter() - t1)
                f = Path(tmp) / "grid.exr"
                write_bake(f, volume, p, assembled)
                gf = read_grid(f)
                for mode in ("grid", "hybrid"):
                    errs, wall_errs = [], []
                    for r in refs:
                        s = shade_level_set(gf, volume, r.isovalue, mode, direct_samples=256,
                                            rng=np.random.default_rng(2), vertex_index=r.vertex_index,
                                            lookup=lookup)
                        errs.append(shading_error(s.radiance, r, s.radiance_stderr))
                        wref = wall_refs[r.isovalue]
                        L, se = shade_walls(gf, volume, r.isovalue, wref, mode, direct_samples=256,
                                            rng=np.random.default_rng(3))
                        wall_errs.append(shading_error(L, wref, se))
                    row(f"{lname} {aname}", mode, seconds, errs, wall_errs, levels=len(plan.isovalues),
                        points=assembled.meta["points"], samples=plan.settings.transport.samples,
                        traced_now_s=traced)
    return rows


def pareto(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point beats in both time and error, by time."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], np.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


DEFAULT_CONFIG = "uniform24 r64 s16 bracket k16"  # what BakeSettings() bakes
FULL_SIZE = ("head", "head-2mm", "folded")  # demos run at --head-size, the others at --size


def _interval(row: dict) -> tuple[float, float] | None:
    """The row's 5-95 % interval of its error, where it has one."""
    try:
        low, high = float(row.get("error_low", "")), float(row.get("error_high", ""))
    except (TypeError, ValueError):
        return None
    return (low, high) if np.isfinite(low) and np.isfinite(high) else None


def chart(rows: list[dict], path: Path) -> None:
    """Error against bake time, one panel per demo (2 columns), Pareto front dashed.

    The hybrid front's points are numbered on the plot and named in a box beside them; the
    default configuration is ringed. Rows with an interval (`error_low`, `error_high`) get it as
    an error bar.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    demos = list(dict.fromkeys(r["demo"] for r in rows))
    ncol = min(2, len(demos))
    nrow = -(-len(demos) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(7.2 * ncol, 5.2 * nrow), squeeze=False)
    for ax in axes.flat[len(demos):]:
        ax.set_visible(False)
    for ax, demo in zip(axes.flat, demos):
        mine = [r for r in rows if r["demo"] == demo]
        for mode in COLOURS:
            sel = [r for r in mine if r["mode"] == mode]
            if sel:
                tol = mode == "tolerance"
                ax.scatter([r["seconds"] for r in sel], [max(r["error"], 1e-4) for r in sel],
                           c=COLOURS[mode], label="hybrid, baked to a tolerance" if tol else mode,
                           s=60 if tol else 28, marker="^" if tol else "o", edgecolors="k", linewidths=0.4)
                for r in sel if tol else ():
                    ax.annotate(r["config"], (r["seconds"], r["error"]), fontsize=6, color=COLOURS[mode],
                                xytext=(4, -9), textcoords="offset points")
                spread = [(r, _interval(r)) for r in sel]
                spread = [(r, iv) for r, iv in spread if iv]
                if spread:  # the measure's 5-95 % interval over the reference's vertices
                    ax.errorbar([r["seconds"] for r, _ in spread], [r["error"] for r, _ in spread],
                                yerr=np.array([[r["error"] - lo, hi - r["error"]]
                                               for r, (lo, hi) in spread]).T.clip(0, None),
                                fmt="none", ecolor=COLOURS[mode], elinewidth=0.7, capsize=2, alpha=0.7)
        walls = [r for r in mine if r["mode"] in ("grid", "hybrid") and r.get("wall_error") not in ("", None)]
        if walls:
            ax.scatter([r["seconds"] for r in walls], [max(float(r["wall_error"]), 1e-4) for r in walls],
                       facecolors="none", edgecolors=[COLOURS[r["mode"]] for r in walls], marker="s", s=22,
                       linewidths=0.8, label="walls (grid, hybrid)")
        pts = [(r["seconds"], max(r["error"], 1e-4)) for r in mine]
        front = pareto(pts)
        ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], "k--", lw=0.8, label="Pareto front")
        default = [i for i, r in enumerate(mine) if r["config"] == DEFAULT_CONFIG and r["mode"] == "hybrid"]
        if default:
            ax.scatter([pts[default[0]][0]], [pts[default[0]][1]], s=160, facecolors="none",
                       edgecolors="r", linewidths=1.2, label="default (hybrid)")
        hybrid = [i for i, r in enumerate(mine) if r["mode"] == "hybrid"]
        names = []
        for n, j in enumerate(pareto([pts[i] for i in hybrid]), start=1):
            i = hybrid[j]
            ax.annotate(str(n), pts[i], fontsize=7, xytext=(3, 3), textcoords="offset points",
                        color="k")
            names.append(f"{n}: {mine[i]['config']}  {pts[i][0]:.0f} s  {pts[i][1]:.1%}")
        ax.text(0.16, 0.98, "hybrid front\n" + "\n".join(names), transform=ax.transAxes, fontsize=6,
                va="top", ha="left", family="monospace",
                bbox=dict(facecolor="white", alpha=0.8, edgecolor="0.8"))
        for goal in (0.05, 0.02):
            ax.axhline(goal, color="r", lw=0.5, ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("bake time on 2 processes (s)")
        ax.set_ylabel("held-out relative RMS error of luminance\n(object: filled; walls: open squares)")
        ax.set_title(f"{demo} {mine[0]['size']}^3 (ref. stderr {mine[0]['reference_stderr']:.2%}; goals 5 %, 2 % dotted)",
                     fontsize=9)
        ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="small volumes, few configurations (minutes)")
    ap.add_argument("--demos", default="head,fluid,neuron,pasta,folded")
    ap.add_argument("--head-size", type=int, default=100,
                    help="size of the head and folded demos (the folded one's sulci close below 100)")
    ap.add_argument("--size", type=int, default=48, help="size of the other demos")
    ap.add_argument("--points", type=int, default=256, help="reference vertices per level set")
    ap.add_argument("--hires", action="store_true", help="also the 128-point grid on the head (slow)")
    ap.add_argument("--held-out-from", type=int, default=None, metavar="SIZE",
                    help="hold out the isovalues the demo has at this size (default: its own range's)")
    ap.add_argument("--assemblies", default="", help="only these assemblies (comma list, e.g. 'bracket k16')")
    ap.add_argument("--configs", default="", help="only these illumination configurations (comma list of names)")
    ap.add_argument("--preset", default="cornell", help="the scene preset of every bake (cornell, studio)")
    ap.add_argument("--chart-only", action="store_true", help="redraw the chart from the CSV")
    ap.add_argument("--cache", default=str(ROOT / "build" / "accuracy"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "speed_accuracy"),
                    help="path prefix of the CSV and the chart")
    args = ap.parse_args()
    log = lambda s: print(s, flush=True)
    if args.chart_only:
        return chart(read_rows(Path(args.out + ".csv")), Path(args.out + ".png"))
    log(f"load average {os.getloadavg()}")
    demos = args.demos.split(",")
    previous = Path(args.out + ("_quick" if args.quick else "") + ".csv")
    rows, kept = [], []  # other demos' rows of an earlier run stay in the chart (and, with
    if previous.exists():  # --configs, the run demos' rows of the configurations not run)
        earlier = read_rows(previous)
        rows = [r for r in earlier if r["demo"] not in demos]
        kept = [r for r in earlier if r["demo"] in demos and args.configs and r["mode"] in ("grid", "hybrid", "tolerance")
                and not any(r["config"].startswith(c + " ") for c in args.configs.split(","))]
    for name in demos:
        size = (48 if args.quick else args.head_size) if name in FULL_SIZE else (32 if args.quick else args.size)
        light = LIGHT_QUICK if args.quick else (dict(LIGHT_FULL, **(LIGHT_HIRES if args.hires else {})) if name in ("head", "head-2mm") else LIGHT_SMALL)
        if args.configs:
            light = {k: v for k, v in light.items() if k in args.configs.split(",")}
        log(f"{name} {size}^3")
        rows += [r for r in kept if r["demo"] == name]
        rows += run_demo(name, size, light, extra=not args.quick, cache=Path(args.cache),
                         points=min(args.points, 128) if args.quick else args.points, log=log,
                         held_out_size=args.held_out_from, preset=args.preset,
                         only_assemblies=tuple(a for a in args.assemblies.split(",") if a))
        write(rows, Path(args.out + ("_quick" if args.quick else "")))
    log(f"load average {os.getloadavg()}")


def read_rows(path: Path) -> list[dict]:
    """The rows of a CSV `write` wrote, with the figures the chart reads as numbers."""
    with open(path) as f:
        return [dict(r, seconds=float(r["seconds"]), error=float(r["error"]),
                     reference_stderr=float(r["reference_stderr"])) for r in csv.DictReader(f)]


def write(rows: list[dict], out: Path) -> None:
    """The CSV `out`.csv and the chart `out`.png of the rows so far."""
    with open(f"{out}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        w.writeheader()
        w.writerows(rows)
    chart(rows, Path(f"{out}.png"))


if __name__ == "__main__":
    main()
