"""The bake's own error estimate against the measured held-out error, on the four demos.

For each demo at the sizes of `benchmarks/speed_accuracy.py`, the default bake (its level
results cached under build/accuracy/levels, shared with that benchmark) gets its error estimate
(`worker.crossval`), and the hybrid view's error is measured at the held-out isovalues against the
traced references (cached under build/accuracy/references), exactly as speed_accuracy measures it.
Prints both per isovalue and overall, and draws docs/error_estimate.png: estimated against
measured, with the y = x and factor-1.5 lines.

    .venv/bin/python -m benchmarks.error_estimate [--demos head,fluid,neuron,pasta] [--points 256]
                                                  [--tolerance 5% | head=5%,fluid=6% --budget 600s]

With --tolerance (one for all, or one per demo), each demo is also baked to that tolerance
(`worker.driver.bake_to_tolerance`, from the default bake's level sets) and its measured error
shown as its own point; the tolerance bakes also go into docs/speed_accuracy.csv as their own
rows (mode ``tolerance``: bake time from the level sets' own seconds over 2 processes, as that
chart counts it) and the chart is redrawn.
"""
from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.speed_accuracy import (DEFAULT_CONFIG, FULL_SIZE, LIGHT_FULL, PROCESSES, ROOT, demo_volume,
                                       light_plan, read_rows)
from benchmarks.speed_accuracy import write as write_speed_chart
from illumgrid.worker.ruler.accuracy import (ShadingError, combined_rms, held_out_isovalues, reference_level_set,
                                       shading_error)
from illumgrid.worker.bake import BakeSettings, assemble, illuminate_all, plan_bake, write_bake
from illumgrid.worker.crossval import estimate_bake_error
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.rounds import Budget, parse_tolerance
from illumgrid.worker.driver import bake_to_tolerance
from illumgrid.worker.ruler.shade import shade_level_set

LIGHT = DEFAULT_CONFIG.rsplit(" bracket", 1)[0]  # "uniform24 r64 s16"


def held_out_errors(volume, scene, plan, assembled, isovalues, points: int, cache: Path) -> list[tuple[float, ShadingError]]:
    """(isovalue, measured hybrid error) at the held-out isovalues, as speed_accuracy measures it."""
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "grid.exr"
        write_bake(f, volume, plan, assembled)
        gf = read_grid(f)
        for c in isovalues:
            ref = reference_level_set(volume, scene, float(c), points=points, cache_dir=cache / "references")
            if ref is None:
                continue
            s = shade_level_set(gf, volume, ref.isovalue, "hybrid", direct_samples=256,
                                rng=np.random.default_rng(2), vertex_index=ref.vertex_index)
            out.append((ref.isovalue, shading_error(s.radiance, ref, s.radiance_stderr)))
    return out


def measure_demo(name: str, size: int, points: int, cache: Path, log, tolerance: float | None = None,
                 budget: Budget = Budget()) -> dict:
    """Estimated and measured error of the default bake of one demo (and of a bake to `tolerance`)."""
    volume = demo_volume(name, size)
    default_plan = plan_bake(volume, BakeSettings())
    plan, canon = light_plan(volume, LIGHT_FULL[LIGHT])
    results = illuminate_all(volume, canon, processes=PROCESSES, cache_dir=cache / "levels")
    assembled = assemble(volume, plan, results)
    est = estimate_bake_error(volume, plan, results, assembled.levels)
    held = held_out_isovalues(*default_plan.report["range"])
    measured = held_out_errors(volume, default_plan.scene, plan, assembled, held, points, cache)
    rows = [(c, m.rms, est.at(c)) for c, m in measured]
    for c, m, e in rows:
        log(f"  {name} c={c:<9.4g} measured {m:6.2%}  estimated {e:6.2%}")
    rms = lambda xs: float(np.sqrt(np.mean(np.square(xs))))
    out = {"name": name, "rows": rows, "measured": rms([m for _, m, _ in rows]), "estimated": est.overall}
    log(f"  {name} overall: measured {out['measured']:.2%} (RMS of the held-out isovalues), estimated "
        f"{est.overall:.2%} (exponent {est.exponent:.2f})")
    if tolerance is not None:
        t = bake_to_tolerance(volume, canon.settings, tolerance=tolerance, budget=budget, processes=PROCESSES,
                              cache_dir=cache / "levels")
        per = held_out_errors(volume, default_plan.scene, t.plan, t.assembled, held, points, cache)
        m, low, high = combined_rms([e for _, e in per])
        levels = t.assembled.meta["levels"]
        seconds = sum(x.get("seconds", 0.0) for x in levels) / PROCESSES + t.assembled.meta["seconds_grid"]
        out["tolerance"] = {"measured": m, "low": low, "high": high, "estimated": t.estimate.overall, "stopped": t.stopped,
                            "levels": len(t.plan.isovalues), "rays": t.rounds[-1]["rays"], "asked": tolerance,
                            "rounds": len(t.rounds), "seconds": seconds, "size": size,
                            "per_isovalue": " ".join(f"{c:.4g}:{e.rms:.3f}" for c, e in per),
                            "points": int(t.assembled.meta["points"])}
        log(f"  {name} to {tolerance:.1%}: {t.stopped} after {len(t.rounds)} rounds, {len(t.plan.isovalues)} level sets,"
            f" {t.rounds[-1]['rays'] / 1e6:.0f} M rays: estimated {t.estimate.overall:.2%}, measured {m:.2%}"
            f" ({'meets' if m <= tolerance else 'misses'} it)")
    return out


def chart(demos: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 5.0), dpi=120)
    top = 1.3 * max(max(max(m, e) for _, m, e in d["rows"]) for d in demos)
    top = max([top] + [1.2 * max(d["tolerance"]["measured"], d["tolerance"]["estimated"]) for d in demos if "tolerance" in d])
    x = np.array([0.0, 100 * top])  # percent
    ax.plot(x, x, "k-", lw=1, label="estimated = measured")
    ax.plot(x, 1.5 * x, "k--", lw=0.8, label="factor 1.5")
    ax.plot(x, x / 1.5, "k--", lw=0.8)
    for d, colour in zip(demos, ("tab:blue", "tab:orange", "tab:green", "tab:red")):
        m, e = np.array([r[1] for r in d["rows"]]), np.array([r[2] for r in d["rows"]])
        ax.scatter(100 * m, 100 * e, s=22, color=colour, alpha=0.8, label=f"{d['name']} (held-out isovalues)")
        ax.scatter(100 * d["measured"], 100 * d["estimated"], s=110, marker="*", color=colour,
                   edgecolor="k", linewidth=0.6)
        if "tolerance" in d:
            t = d["tolerance"]
            ax.scatter(100 * t["measured"], 100 * t["estimated"], s=60, marker="^", color=colour,
                       edgecolor="k", linewidth=0.6)
    ax.set_xlim(0, 100 * top)
    ax.set_ylim(0, 100 * top)
    ax.set_xlabel("measured held-out error, hybrid (% relative RMS luminance)")
    ax.set_ylabel("the bake's own estimate (%)")
    tolerance = any("tolerance" in d for d in demos)
    ax.set_title("Estimated against measured error: dots per held-out isovalue,\nstars the default bakes overall"
                 + (", triangles baked to a tolerance" if tolerance else ""), fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)


def tolerances(text: str | None, demos: list[str]) -> dict[str, float]:
    """``"5%"`` for every demo, or ``"head=5%,fluid=6%"`` for those named."""
    if not text:
        return {}
    if "=" not in text:
        return {d: parse_tolerance(text) for d in demos}
    pairs = dict(part.split("=", 1) for part in text.split(","))
    return {d: parse_tolerance(t) for d, t in pairs.items() if d in demos}


def add_to_speed_chart(demos: list[dict], prefix: Path) -> None:
    """The tolerance bakes as rows of mode ``tolerance`` in `prefix`.csv (replacing the demos'
    earlier ones) and the chart `prefix`.png redrawn."""
    rows = read_rows(prefix.with_suffix(".csv"))
    fields = list(rows[0].keys())
    done = {d["name"] for d in demos if "tolerance" in d}
    rows = [r for r in rows if not (r["mode"] == "tolerance" and r["demo"] in done)]
    for d in demos:
        if "tolerance" not in d:
            continue
        t = d["tolerance"]
        like = next((r for r in rows if r["demo"] == d["name"] and r["config"] == DEFAULT_CONFIG), None)
        if like is None:
            print(f"  {prefix}.csv has no {DEFAULT_CONFIG!r} row of {d['name']}: its tolerance bake is not charted")
            continue
        rows.append(dict({k: "" for k in fields}, demo=d["name"], size=t["size"], mode="tolerance",
                         config=f"to {t['asked']:.0%} ({t['rounds']} rounds, stopped: {t['stopped']})",
                         seconds=t["seconds"], error=t["measured"], error_low=t["low"], error_high=t["high"],
                         per_isovalue=t["per_isovalue"],
                         reference_stderr=like["reference_stderr"], load=round(os.getloadavg()[0], 1),
                         levels=t["levels"], points=t["points"]))
    write_speed_chart(rows, prefix)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--demos", default="head,fluid,neuron,pasta")
    ap.add_argument("--head-size", type=int, default=100)
    ap.add_argument("--size", type=int, default=48, help="size of the other demos")
    ap.add_argument("--points", type=int, default=256, help="reference vertices per level set (the head: 1024)")
    ap.add_argument("--tolerance", help="also bake each demo to this tolerance: 5%% for all, or "
                                        "head=5%%,fluid=6%% per demo; measured as its own point")
    ap.add_argument("--budget", help="of each bake to the tolerance (seconds or rays, as `illumgrid bake`)")
    ap.add_argument("--cache", default=str(ROOT / "build" / "accuracy"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "error_estimate.png"))
    ap.add_argument("--speed-accuracy", default=str(ROOT / "docs" / "speed_accuracy"),
                    help="path prefix of the speed-accuracy CSV and chart the tolerance bakes join")
    args = ap.parse_args()
    log = lambda s: print(s, flush=True)
    log(f"load average {os.getloadavg()}")
    names = args.demos.split(",")
    asked = tolerances(args.tolerance, names)
    chart_csv = Path(args.speed_accuracy + ".csv")
    if asked and not chart_csv.exists():  # the tolerance rows join the demos' rows there
        ap.error(f"{chart_csv} does not exist: run benchmarks/speed_accuracy.py with --out {args.speed_accuracy} first")
    demos = [measure_demo(n, args.head_size if n in FULL_SIZE else args.size,
                          1024 if n.startswith("head") else args.points, Path(args.cache), log, asked.get(n),
                          Budget.parse(args.budget))
             for n in names]
    chart(demos, Path(args.out))
    if asked:
        add_to_speed_chart(demos, Path(args.speed_accuracy))
    log(f"load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
