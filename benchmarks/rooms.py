"""docs/rooms.png: the package's rooms and the imports between them, read from the source.

    python -m benchmarks.rooms [--out docs/rooms.png]

Each box is a room (tests/kit/rooms.py), left to right in the one-way order; each arrow an
import from one room into another, labelled with how many import statements make it (module
level and inside functions alike). An arrow pointing right would be an import against the order:
tests/test_rooms.py fails on one.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from tests.kit.rooms import ORDER, ROOMS, backward_edges, room_edges

WHAT = {"bake": "worker/\nthe bake: volume, level sets,\nscene, rays, transport, grid,\ngrid file, bake, rounds",
        "formats": "worker/formats/\nvolumes in, the normalised file,\nthe page's encodings, export",
        "demos": "worker/demos/\ndemo volumes",
        "ruler": "worker/ruler/\nreferences, the measure,\nclosed forms, radiosity,\nshade, at rest, images",
        "api": "api/\nillumgrid.bake, .open,\nwidget, web server",
        "service": "service/\nHTTP face, models,\nthe job queue, runners",
        "cli": "cli/\nthe command line, client,\npublish, movie, snapshot"}


def draw(out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import numpy as np

    edges = room_edges()
    x = {room: 1.6 * i for i, room in enumerate(ORDER)}
    fig, ax = plt.subplots(figsize=(15, 6))
    for room, xi in x.items():
        ax.text(xi, 0, WHAT[room], ha="center", va="center", fontsize=8.5,
                bbox=dict(boxstyle="round,pad=0.5", fc="#eef3fb" if room != "bake" else "#fdf1dc", ec="#345"))
    # Each import from room a into room b: an arc above the boxes from a's top to b's top, its
    # height growing with the span; a neighbour's import a short straight arrow between the boxes.
    out_slot = {room: 0 for room in ORDER}
    for (a, b), n in sorted(edges.items(), key=lambda e: (x[e[0][0]] - x[e[0][1]], e[0])):
        xa, xb = x[a], x[b]
        span = abs(xa - xb) / 1.6
        lw = 0.7 + 0.08 * min(n, 30)
        colour = "#c33" if xa < xb else "#456"
        if span == 1:
            ax.annotate("", xy=(xb + 0.55, -0.02), xytext=(xa - 0.55, -0.02),
                        arrowprops=dict(arrowstyle="-|>", color=colour, lw=lw, shrinkA=0, shrinkB=0))
            ax.text((xa + xb) / 2, 0.05, str(n), fontsize=8, ha="center", color="#234")
            continue
        out_slot[a] += 1
        sa = xa - 0.1 * out_slot[a]
        sb = xb + 0.05 * (span % 3)
        h = 0.35 + 0.22 * span
        s = np.linspace(0, 1, 60)
        px = (1 - s) ** 2 * sa + 2 * s * (1 - s) * (sa + sb) / 2 + s ** 2 * sb
        py = 0.42 + 2 * s * (1 - s) * 2 * h
        ax.plot(px[:-3], py[:-3], color=colour, lw=lw)
        ax.annotate("", xy=(px[-1], py[-1]), xytext=(px[-4], py[-4]),
                    arrowprops=dict(arrowstyle="-|>", color=colour, lw=lw, shrinkA=0, shrinkB=0))
        ax.text(px[30], py[30] + 0.03, f"{a}->{b} {n}", fontsize=7, ha="center", color="#234")
    ax.set_xlim(-1.0, 1.6 * len(ORDER) - 0.6)
    ax.set_ylim(-0.5, 2.5)
    ax.axis("off")
    back = len(backward_edges())
    ax.set_title(f"illumgrid's rooms: an arrow is an import (count of import statements), read from the source; "
                 f"{back} against the order", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}: {sum(edges.values())} imports between {len(ROOMS)} rooms, {back} against the order")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("docs/rooms.png"))
    draw(p.parse_args(argv).out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
