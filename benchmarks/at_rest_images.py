"""The viewer's own frame on the `folded` demo: baked, at rest after N paths per vertex, and traced.

The `folded` demo (a T1-like brain, sulci narrower than a grid cell) at SIZE^3 is written and read
back as `illumgrid demo-volume` writes it, baked with the default settings (cached), and drawn by
the page in headless Chromium (SwiftShader) at the page's default isovalue (midway between the
middle two baked levels) and default camera, specular off, as `illumgrid snapshot` draws it: the
baked hybrid view, then at rest (the page's ``?paths=N``) read at N = 1, 2, 4, ... and the asked
--paths while the at-rest passes fit in --minutes. `worker.ruler.image.render_image` path-traces the same
camera through the same sub-pixel points (`illumgrid render-image`; cached). Each frame's image
error: noise-corrected relative RMS of luminance (`worker.ruler.image.luminance_error`, light quad
left out; and with the pixels within one pixel of it left out too) and mean FLIP on the page's
tone curve and exposure.

    .venv/bin/python benchmarks/at_rest_images.py [--size 64] [--paths 64,1024] [--minutes 12] [--reuse]

prints a table, writes docs/at_rest_images.csv and docs/at_rest_folded.png (side by side: baked,
the two largest N reached at rest, path traced).
"""
from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.ndimage import binary_dilation

from illumgrid.worker.demos import DEMOS, make_demo
from illumgrid.cli.movie import movie_page, serve_folder
from illumgrid.cli.publish import encoded_volume, publish
from illumgrid.cli.snapshot import page_query, resting_frame, show
from illumgrid.worker.formats import read_volume, write_volume
from illumgrid.webserver import web_dir
from illumgrid.worker.bake import BakeSettings, write_bake
from illumgrid.worker.driver import bake
from illumgrid.worker.ruler.camera import default_camera, frame_offsets
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.ruler.image import display, flip_error, luminance_error, page_exposure, render_image
from illumgrid.worker.ruler.imagefile import read_image, write_image
from illumgrid.worker.levelset import extract_level_set
from illumgrid.worker.scene import Scene
from illumgrid.worker.transport import TransportSettings

ROOT = Path(__file__).resolve().parent.parent


def baked_folded(size: int, cache: Path, log):
    """(volume, grid path) of the default bake of the folded demo at size^3, cached."""
    cache.mkdir(parents=True, exist_ok=True)
    vol_path, grid_path = cache / f"folded{size}.nrrd", cache / f"folded{size}.exr"
    if not vol_path.exists():
        write_volume(make_demo("folded", size=size), vol_path, dtype=DEMOS["folded"].file_dtype)
    volume = read_volume(vol_path)
    if not grid_path.exists():
        t0 = time.perf_counter()
        plan, assembled = bake(volume, BakeSettings(), processes=2)
        write_bake(grid_path, volume, plan, assembled)
        log(f"baked folded {size}^3 with the default settings in {time.perf_counter() - t0:.0f} s")
    return volume, grid_path


def reference(volume, gf, isovalue: float, size: tuple[int, int], frames: int, samples: int, path: Path, log):
    """The traced image of the page's default view (cached at `path`)."""
    if path.exists():
        return read_image(path)[0]
    scene = Scene.from_json(gf.scene_json)
    t0 = time.perf_counter()
    image = render_image(scene, extract_level_set(volume, isovalue, solid=scene.settings.solid), default_camera(scene),
                         *size, samples, np.random.default_rng(1), offsets=frame_offsets(frames),
                         settings=TransportSettings(threads=2))
    write_image(path, image, dict(source="render-image", isovalue=isovalue, samples=samples, frames=frames))
    log(f"traced the reference, {size[0]}x{size[1]}, {frames} x {samples} paths per pixel, "
        f"{time.perf_counter() - t0:.0f} s")
    return image


def page_frames(folder: Path, isovalue: float, size, frames: int, paths: list[int], minutes: float, log):
    """[(label, passes, image, info)]: the baked hybrid frame, then at rest at each N reached."""
    out = []
    with serve_folder(folder) as url:
        with movie_page(url + page_query("hybrid", None, frames), size) as page:
            show(page, isovalue, "hybrid")
            image, info = resting_frame(page, "hybrid")
            out.append(("baked (hybrid)", 0, image, info))
            log(f"page, baked hybrid: {info['seconds']:.0f} s, {info['triangles']} triangles")
        top = max(paths)
        targets = sorted({2 ** k for k in range(top.bit_length()) if 2 ** k < top} | set(paths))
        with movie_page(url + page_query("rest", top, frames), size) as page:
            show(page, isovalue, "rest")
            t0 = time.perf_counter()
            for n in targets:
                if out[1:] and out[-1][1] >= n:  # a frame read later holds more passes than asked
                    continue
                state = page.evaluate("window.illumgrid.state().rest") or {}
                done, per_pass = state.get("passes", 0), (time.perf_counter() - t0) / max(state.get("passes", 0), 1)
                if out[1:] and time.perf_counter() - t0 + per_pass * (n - done) > 60 * minutes:
                    log(f"  at rest: {n} passes would not fit in {minutes:g} min ({per_pass:.0f} s per pass)")
                    break
                image, info = resting_frame(page, "rest", n)
                out.append((f"at rest, {info['paths']} paths", info["paths"], image, info))
                log(f"  at rest after {info['paths']} passes: {time.perf_counter() - t0:.0f} s "
                    f"(last pass {info['pass_ms'] / 1000:.1f} s)")
    return out


def cached_frames(cache: Path, size: int, image: str):
    """[(label, passes, image, info)] as `page_frames` gives them, read back from an earlier run's
    page_*.exr in `cache` (to measure them against a new reference)."""
    out = []
    for path in sorted(cache.glob(f"page_{size}_{image}_*.exr"),
                       key=lambda p: -1 if p.stem.endswith("baked") else int(p.stem.rsplit("rest", 1)[1])):
        frame, info = read_image(path)
        n = int(info.get("paths", 0)) if info.get("mode") == "rest" else 0
        out.append(("baked (hybrid)" if n == 0 else f"at rest, {n} paths", n, frame, info))
    if not out:
        raise SystemExit(f"no page frames page_{size}_{image}_*.exr in {cache}: run without --reuse first")
    return out


def picture(path: Path, shots, ref, exposure: float, rows, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [shots[0]] + shots[1:][-2:]
    fig, axes = plt.subplots(1, len(panels) + 1, figsize=(3.3 * (len(panels) + 1), 2.9))
    for ax, (label, _, image, _), row in zip(axes, panels, [rows[0]] + rows[1:][-2:]):
        ax.imshow(np.clip(display(image.radiance, exposure, image.coverage), 0, 1))
        ax.set_title(f"{label}\n{row['rel_rms']:.1%} rel. RMS, FLIP {row['flip']:.3f}", fontsize=8)
    axes[-1].imshow(np.clip(display(ref.radiance, exposure, ref.coverage), 0, 1))
    axes[-1].set_title("path traced (reference)", fontsize=8)
    for ax in axes:
        ax.set_axis_off()
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=64, help="samples along the folded demo's axes (default 64)")
    ap.add_argument("--paths", default="64,1024", help="at-rest paths per vertex to reach (default 64,1024)")
    ap.add_argument("--minutes", type=float, default=12, help="wall time the at-rest passes may take (the first "
                    "frame at rest is always read)")
    ap.add_argument("--image", default="320x240", help="canvas and traced image size, WIDTHxHEIGHT")
    ap.add_argument("--frames", type=int, default=16, help="light sets the page averages = sub-pixel points traced")
    ap.add_argument("--samples", type=int, default=64, help="reference paths per sub-pixel point (default 64: "
                    "1024 per pixel; fewer leave the measure to the reference's fireflies)")
    ap.add_argument("--cache", default=str(ROOT / "build" / "at_rest_images"))
    ap.add_argument("--reuse", action="store_true", help="measure the page frames an earlier run kept in --cache "
                    "instead of drawing them (the reference is traced if it is not cached)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "at_rest_images.csv"))
    ap.add_argument("--picture", default=str(ROOT / "docs" / "at_rest_folded.png"))
    args = ap.parse_args()
    log = lambda s: print(s, flush=True)
    size = tuple(int(t) for t in args.image.split("x"))
    cache = Path(args.cache)
    volume, grid_path = baked_folded(args.size, cache, log)
    gf = read_grid(grid_path)
    c = gf.isovalues
    isovalue = float(np.float32(0.5 * (c[(len(c) - 1) // 2] + c[len(c) // 2])))
    ref = reference(volume, gf, isovalue, size, args.frames, args.samples,
                    cache / f"reference_{args.size}_{args.image}_{args.frames}x{args.samples}.exr", log)
    with tempfile.TemporaryDirectory(prefix="at-rest-images-") as tmp:
        folder = Path(tmp)
        volume_gz, headers = encoded_volume(volume, folder)
        publish(folder, grid_path, volume_gz, headers, web_dir())
        shots = cached_frames(cache, args.size, args.image) if args.reuse else \
            page_frames(folder, isovalue, size, args.frames, [int(n) for n in args.paths.split(",")], args.minutes, log)
    for label, n, image, info in shots:  # kept, to measure again against another reference
        write_image(cache / f"page_{args.size}_{args.image}_{'baked' if n == 0 else f'rest{n}'}.exr", image, info)
    exposure = page_exposure(gf.walls.total)
    ref_display = display(ref.radiance, exposure, ref.coverage)
    # the pixels within one of the light: the rasteriser places the light's outline to 1/16 pixel
    # (docs/accuracy.md), and one sample point of its Le outweighs such a pixel's lighting
    light_ring = binary_dilation(ref.light > 0, iterations=1).astype(np.float32)
    rows = []
    for label, n, image, info in shots:
        rows.append(dict(demo="folded", size=args.size, isovalue=isovalue, view="baked" if n == 0 else "rest",
                         paths=n, rel_rms=luminance_error(image.radiance, ref),
                         rel_rms_ring_out=luminance_error(image.radiance, ref, light=light_ring),
                         flip=flip_error(ref_display, display(image.radiance, exposure, image.coverage))[0],
                         triangles=info["triangles"], pass_s=round(info.get("pass_ms", 0) / 1000, 1),
                         image=args.image, frames=args.frames, reference_paths_per_pixel=args.frames * args.samples))
    with open(args.out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    picture(Path(args.picture), shots, ref, exposure, rows,
            f"folded {args.size}^3, isovalue {isovalue:.4g}, {args.image}, SwiftShader")
    log(f"\n{'view':<7} {'paths':>6} {'rel RMS Y':>9} {'ring out':>9} {'FLIP':>6} {'pass s':>7}")
    for r in rows:
        log(f"{r['view']:<7} {r['paths']:>6} {r['rel_rms']:>9.2%} {r['rel_rms_ring_out']:>9.2%} {r['flip']:>6.3f} "
            f"{r['pass_s']:>7}")


if __name__ == "__main__":
    main()
