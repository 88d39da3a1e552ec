"""The folded demo in one picture: slices with the held-out level sets, and a path-traced view.

Left: an axial and a coronal slice of the T1-like values (grey) with the two mid-range held-out
level sets of the benchmarks (35 % and 60 % of the range: the pial and the white-matter
surfaces, with the scalp's) drawn over them, and one cell of the default 64-point grid for
scale. Right: the 35 % level set in the bake's scene, path traced (`worker.ruler.image.render_image`,
every pixel's radiance estimated with ``--samples`` paths) through the viewer's orbit camera
about the volume's box, raised to look into the open top, tone mapped as the page does.

    .venv/bin/python benchmarks/folded_picture.py [--size 100] [--samples 16] [-o docs/folded.png]
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from illumgrid.worker.demos import make_demo
from illumgrid.worker.ruler.accuracy import held_out_isovalues, luminance
from illumgrid.worker.bake import BakeSettings, plan_bake
from illumgrid.worker.ruler.camera import DISTANCE_FILL, FOVY_RAD, orbit_camera
from illumgrid.worker.ruler.image import display, render_image
from illumgrid.worker.levelset import extract_level_set
from illumgrid.worker.transport import TransportSettings

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=100)
    ap.add_argument("--samples", type=int, default=16, help="paths per pixel")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("-o", "--output", default=str(ROOT / "docs" / "folded.png"))
    args = ap.parse_args()
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    print(f"load average {os.getloadavg()}", flush=True)
    volume = make_demo("folded", args.size)
    plan = plan_bake(volume, BakeSettings())
    lo, hi = plan.report["range"]
    pial, white = held_out_isovalues(lo, hi)[1:3]
    t0 = time.perf_counter()
    level_set = extract_level_set(volume, float(pial))
    scene = plan.scene
    lo_xyz, hi_xyz = volume.bounds()
    radius = 0.5 * float(np.linalg.norm(hi_xyz - lo_xyz))
    camera = orbit_camera(lo_xyz, hi_xyz, scene.up, scene.forward, azimuth=0.0, elevation=0.6,  # about the volume
                          distance=0.6 * radius / np.sin(FOVY_RAD / 2) * DISTANCE_FILL)
    image = render_image(scene, level_set, camera, args.width, args.height, args.samples,
                         np.random.default_rng(0), settings=TransportSettings(threads=2))
    print(f"traced {args.width}x{args.height} x {args.samples} paths of the level set {pial:.4g} "
          f"({len(level_set.faces)} triangles) in {time.perf_counter() - t0:.0f} s", flush=True)
    Y = luminance(image.radiance)
    exposure = 0.6 / float(np.mean(Y[(image.coverage > 0) & (image.light == 0)]))

    v, (x0, y0, z0) = volume.values, volume.origin
    sp = volume.spacing[0]
    n = v.shape[0]
    ext = [x0 - sp / 2, x0 + (n - 0.5) * sp] * 2
    k, j = int(round(-z0 / sp)), int(round(-y0 / sp))  # slices through the volume's centre
    cell = plan.grid.cell
    fig = plt.figure(figsize=(13, 4.6))
    for col, (img, title) in enumerate(((v[k], f"axial, z = {z0 + k * sp:.0f} mm"),
                                        (v[:, j], f"coronal, y = {y0 + j * sp:.0f} mm"))):
        ax = fig.add_subplot(1, 3, col + 1)
        ax.imshow(img, cmap="gray", origin="lower", extent=ext)
        ax.contour(img, levels=[pial], colors="orange", linewidths=0.6, extent=ext, origin="lower")
        ax.contour(img, levels=[white], colors="deepskyblue", linewidths=0.6, extent=ext, origin="lower")
        ax.add_patch(plt.Rectangle((ext[1] - 20, ext[0] + 10), cell, cell, fill=False, color="yellow", lw=1))
        ax.set_title(f"{title}: level sets {pial:.0f} (orange), {white:.0f} (blue);\n"
                     f"square: one cell of the default grid ({cell:.1f} mm)", fontsize=8)
        ax.set_xlabel("x (mm)", fontsize=8)
        ax.set_ylabel("y (mm)" if col == 0 else "z (mm)", fontsize=8)
        ax.tick_params(labelsize=7)
    ax = fig.add_subplot(1, 3, 3)
    ax.imshow(np.clip(display(image.radiance, exposure, image.coverage), 0, 1))
    ax.set_title(f"level set {pial:.0f}, path traced ({args.samples} paths per pixel)", fontsize=8)
    ax.set_axis_off()
    fig.suptitle(f"folded {args.size}^3: T1-like, 2 mm voxels at 100^3", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.output, dpi=90)
    print(f"wrote {args.output}; load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
