"""Bake time against volume size: the `head` demo at 64^3, 128^3, 256^3 (512^3 with --full) and the
512 x 512 x 600 `ct` demo, each with the default settings on 2 processes.

Each bake runs in a child process of its own (`--one NAME SIZE`), so its memory and CPU time are
its own. Per size it prints: samples, the extraction step, wall seconds of `bake()`, CPU seconds of
the bake's process and its pool processes (`cpu_s`), rays, the cores the pool kept busy while it
illuminated the level sets (`pool_cores_busy`: the pool processes' own CPU seconds, read once they
have been joined, over the level sets' wall time; 2.0 is all of a 2-process pool),
peak RSS of the main process and of the largest pool process (VmHWM: a pool process's
`ru_maxrss` counts its parent's memory at the fork), the per-level stages summed over
level sets (extraction, tracing, walls; CPU seconds in the pool), the longest level set, and the
load average of the machine before and after (the machine may be shared: a load above the core
count inflates the wall times; CPU seconds over 2 are what an idle 2-core machine would take). It
writes the figures to docs/bake_sizes.csv and draws docs/bake_sizes.png: wall time and CPU time
per core against samples, log-log, with the slopes fitted to the head sizes.

    .venv/bin/python benchmarks/bake_sizes.py [--sizes 64,128,256] [--full] [--no-ct]
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DOCS = Path(__file__).resolve().parent.parent / "docs"
FIELDS = ("demo", "size", "voxels", "step", "levels", "seconds", "cpu_s", "mrays", "pool_cores_busy", "rss_main_mb",
          "rss_pool_mb", "extract_s", "trace_s", "walls_s", "longest_level_s", "load_before", "load_after")


def one(name: str, size: int) -> dict:
    """Bake one demo in this process (2 pool processes) and return its figures."""
    from illumgrid.worker.demos import make_demo
    from illumgrid.worker.bake import peak_rss_mb
    from illumgrid.worker.driver import bake

    volume = make_demo(name, size=size)
    load_before = os.getloadavg()[0]
    cpu_s = lambda who: (lambda u: u.ru_utime + u.ru_stime)(resource.getrusage(who))
    self0, pool0 = cpu_s(resource.RUSAGE_SELF), cpu_s(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    plan, assembled = bake(volume, processes=2)
    wall = time.perf_counter() - t0
    pool = cpu_s(resource.RUSAGE_CHILDREN) - pool0  # the pool's processes only, joined by now
    cpu = cpu_s(resource.RUSAGE_SELF) - self0 + pool
    levels = assembled.meta["levels"]
    return {
        "demo": name, "size": size, "voxels": int(volume.values.size),
        "step": "x".join(map(str, plan.extraction_step)), "levels": len(levels),
        "seconds": round(wall, 2), "cpu_s": round(cpu, 1), "mrays": round(assembled.meta["rays"] / 1e6, 2),
        "pool_cores_busy": round(pool / assembled.meta["seconds_wall_levels"], 2),
        "rss_main_mb": round(peak_rss_mb()), "rss_pool_mb": round(max(s["peak_rss_mb"] for s in levels)),
        "extract_s": round(sum(s["seconds_extract"] for s in levels), 2),
        "trace_s": round(sum(s["seconds_trace"] for s in levels), 2),
        "walls_s": round(sum(s["seconds_walls"] for s in levels), 2),
        "longest_level_s": round(max(s["seconds"] for s in levels), 2),
        "load_before": round(load_before, 2), "load_after": round(os.getloadavg()[0], 2),
    }


def run_child(name: str, size: int) -> dict:
    out = subprocess.run([sys.executable, __file__, "--one", name, str(size)], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def fitted_slope(rows: list[dict], key: str = "seconds") -> float:
    """Slope of log(key) against log(voxels) over the head sizes."""
    head = [r for r in rows if r["demo"] == "head"]
    if len(head) < 2:
        return float("nan")
    return float(np.polyfit(np.log([r["voxels"] for r in head]), np.log([r[key] for r in head]), 1)[0])


def draw(rows: list[dict], path: Path) -> None:
    """Wall time and CPU time per core (the wall time of an idle 2-core machine) against samples."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.8, 4.6))
    head = [r for r in rows if r["demo"] == "head"]
    ct = [r for r in rows if r["demo"] == "ct"]
    for key, scale, label, colour in (("seconds", 1.0, "wall time", "C0"),
                                      ("cpu_s", 0.5, "CPU time / 2 cores", "C2")):
        if head:
            v = np.array([r["voxels"] for r in head], float)
            t = np.array([float(r[key]) * scale for r in head])
            ax.loglog(v, t, "o-", color=colour, label=f"head, {label}: slope {fitted_slope(rows, key):.2f}")
        for r in ct:
            ax.loglog([r["voxels"]], [float(r[key]) * scale], "s", color=colour, markeredgecolor="k",
                      label=f"CT 512x512x600, {label}")
    for r in head + ct:
        ax.annotate(f"{r['demo']} {int(r['size'])}, step {r['step']}", (r["voxels"], float(r["seconds"])),
                    textcoords="offset points", xytext=(6, 4), fontsize=7)
    loads = [float(r["load_before"]) for r in rows] + [float(r["load_after"]) for r in rows]
    ax.set_xlabel("volume samples")
    ax.set_ylabel("seconds (default bake, 2 processes, 64^3 grid)")
    ax.set_title(f"Bake time against volume size; load average {min(loads):.1f}-{max(loads):.1f} on 2 cores",
                 fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="64,128,256", help="head demo sizes (default 64,128,256)")
    ap.add_argument("--full", action="store_true", help="also the head at 512^3")
    ap.add_argument("--no-ct", action="store_true", help="leave out the 512 x 512 x 600 CT")
    ap.add_argument("--one", nargs=2, metavar=("NAME", "SIZE"), help=argparse.SUPPRESS)
    ap.add_argument("--replot", action="store_true", help="only redraw the PNG from the CSV")
    ap.add_argument("--csv", default=str(DOCS / "bake_sizes.csv"))
    ap.add_argument("--png", default=str(DOCS / "bake_sizes.png"))
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one(args.one[0], int(args.one[1]))))
        return
    if args.replot:
        with open(args.csv) as fh:
            rows = [{k: (v if k in ("demo", "step") else float(v)) for k, v in r.items()} for r in csv.DictReader(fh)]
        draw(rows, Path(args.png))
        print(f"wrote {args.png}")
        return
    runs = [("head", int(s)) for s in args.sizes.split(",") if s]
    runs += [("head", 512)] if args.full else []
    runs += [] if args.no_ct else [("ct", 600)]
    rows = []
    print(" | ".join(FIELDS))
    for name, size in runs:
        rows.append(run_child(name, size))
        print(" | ".join(str(rows[-1][f]) for f in FIELDS), flush=True)
    print(f"fitted slopes over the head sizes: wall ~ voxels^{fitted_slope(rows):.2f}, "
          f"CPU ~ voxels^{fitted_slope(rows, 'cpu_s'):.2f}")
    with open(args.csv, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    draw(rows, Path(args.png))
    print(f"wrote {args.csv} and {args.png}")


if __name__ == "__main__":
    main()
