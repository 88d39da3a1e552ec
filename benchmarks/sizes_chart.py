"""The head at 100^3 and 256^3 at the same held-out isovalues, as a picture.

Reads the rows of `benchmarks/speed_accuracy.py --demos head-2mm --held-out-from FROM` for the
sizes and held-out sets run (docs/sizes_same_isovalues.csv) and draws, per held-out set, the
default bake's hybrid error at each size with its 5-95 % interval, and each held-out isovalue's
own error beside it.

    .venv/bin/python benchmarks/sizes_chart.py [--csv docs/sizes_same_isovalues.csv] [--out docs/sizes_same_isovalues.png]
"""
from __future__ import annotations

import argparse
import csv
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--csv", default=str(ROOT / "docs" / "sizes_same_isovalues.csv"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "sizes_same_isovalues.png"))
    ap.add_argument("--config", default="uniform24 r64 s16 bracket k16")
    args = ap.parse_args()
    with open(args.csv) as f:
        rows = [r for r in csv.DictReader(f) if r["config"] == args.config and r["mode"] == "hybrid"]
    if not rows:
        raise SystemExit(f"{args.csv}: no hybrid rows of {args.config!r}")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = sorted({int(r["held_out_from"]) for r in rows})
    sizes = sorted({int(r["size"]) for r in rows})
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    colours = dict(zip(sizes, ("tab:blue", "tab:orange", "tab:green", "tab:red")))
    width = 0.8 / len(sizes)
    for i, held in enumerate(sets):
        for j, size in enumerate(sizes):
            r = next((r for r in rows if int(r["held_out_from"]) == held and int(r["size"]) == size), None)
            if r is None:
                continue
            x = i + (j - (len(sizes) - 1) / 2) * width
            e, lo, hi = (100 * float(r[k]) for k in ("error", "error_low", "error_high"))
            ax.bar(x, e, width * 0.9, color=colours[size], alpha=0.8,
                   label=f"{r['demo']} {size}^3" if i == 0 else None)
            ax.errorbar([x], [e], yerr=[[e - lo], [hi - e]], fmt="none", ecolor="k", capsize=3, lw=0.8)
            per = [p.split(":") for p in r["per_isovalue"].split()]
            ax.scatter([x] * len(per), [100 * float(v) for _, v in per], s=10, c="k", marker="_", zorder=3)
            ax.annotate(f"{e:.2f} %", (x, hi), xytext=(0, 3), textcoords="offset points", ha="center", fontsize=7)
        isovalues = next(r for r in rows if int(r["held_out_from"]) == held)["per_isovalue"]
        label = " / ".join(p.split(":")[0] for p in isovalues.split())
        ax.text(i, -0.12, f"held out as at {held}^3\nc = {label}", transform=ax.get_xaxis_transform(),
                ha="center", va="top", fontsize=8)
    ax.set_xticks([])
    ax.set_ylabel("held-out relative RMS error of luminance (%)\nbar: all four, 5-95 % interval; ticks: each isovalue")
    ax.set_title("Default bake, hybrid: the same head at 100^3 and 256^3, at the same held-out isovalues", fontsize=9)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
