"""Image-space error of the viewer: its own frame against a path-traced image of the same camera.

For each demo volume, the real service (`illumgrid serve`, on a loopback port, its data folder kept
under the cache) bakes it with the default settings; the viewer in headless Chromium (SwiftShader)
draws a held-out isovalue (`worker.ruler.accuracy.held_out_isovalues`) in hybrid and grid mode, specular
off, default camera and exposure, on a WIDTH x HEIGHT canvas, and hands back its converged
linear frame (`illumgrid.readFrame`). `worker.ruler.image.render_image` path-traces the same pinhole
camera through the same sub-pixel points (the page's jittered frames; cached on disk by a hash of
its inputs). Reported per demo, isovalue and mode:

- `rel_rms`: relative RMS of Rec. 709 luminance, less the reference's noise (light quad's
  pixels left out; `worker.ruler.image.luminance_error`),
- `flip`: mean FLIP (LDR, `flip_evaluator`) between both images tone mapped by the page's own
  curve and exposure (`worker.ruler.image.display`).

    .venv/bin/python benchmarks/image_error.py [--demos head,fluid,neuron,pasta] [--size 64]

prints a table, writes docs/image_error.csv and docs/image_<demo>.png (viewer, reference, signed
luminance difference, FLIP map) for the head (all demos with --pictures all).
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from illumgrid.cli.client import ClientError, connect, job_status, submit_volume, wait_for  # noqa: E402
from illumgrid.service.config import LEASE_SECONDS  # noqa: E402
from illumgrid.worker.demos import make_demo  # noqa: E402
from tests.kit.servers import CHROMIUM, CHROMIUM_ARGS, start_server  # noqa: E402
from illumgrid.worker.ruler.accuracy import held_out_isovalues, luminance, luminance_stderr  # noqa: E402
from illumgrid.worker.bake import BakeSettings, plan_bake  # noqa: E402
from illumgrid.worker.ruler.camera import default_camera, frame_offsets  # noqa: E402
from illumgrid.worker.gridfile import read_grid  # noqa: E402
from illumgrid.worker.ruler.image import RenderedImage, display, flip_error, luminance_error, render_image  # noqa: E402
from illumgrid.worker.levelset import extract_level_set  # noqa: E402
from illumgrid.worker.scene import Scene  # noqa: E402
from illumgrid.worker.transport import TransportSettings  # noqa: E402
from illumgrid.worker.volume import Volume  # noqa: E402

WIDTH, HEIGHT = 320, 240
REFERENCE_VERSION = 3
MODES = ("hybrid", "grid")


# ----------------------------------------------------------------------------- the service


def baked_job(client, volume: Volume, name: str, index_path: Path, log) -> str:
    """The id of a finished default bake of `volume` on the service `client` talks to, reusing
    an earlier one that its data folder still holds."""
    key = hashlib.sha256(volume.values.tobytes() + json.dumps([volume.spacing, volume.origin,
                                                               BakeSettings().model_dump_json()]).encode()).hexdigest()
    index = json.loads(index_path.read_text()) if index_path.exists() else {}
    if key in index:
        try:
            if job_status(client, index[key])["state"] == "done":
                return index[key]
        except ClientError:  # gone from the data folder: bake again
            pass
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{name}.npy"
        np.save(path, volume.values)
        t0 = time.perf_counter()
        job = submit_volume(client, path, None, spacing=",".join(map(repr, volume.spacing)),
                            origin=",".join(map(repr, volume.origin)))
    done = wait_for(client, job["id"], timeout=3600)
    if done["state"] != "done":
        raise RuntimeError(f"the bake of {name} ended {done['state']}: {done.get('error')}")
    log(f"  baked {name} on the service in {time.perf_counter() - t0:.0f} s")
    index[key] = job["id"]
    index_path.write_text(json.dumps(index, indent=1))
    return job["id"]


def job_inputs(client, job_id: str, cache: Path) -> tuple[Scene, Volume, np.ndarray]:
    """The scene, volume and baked isovalues the page gets for the job."""
    grid_path = cache / "grids" / f"{job_id}.exr"
    if not grid_path.exists():
        grid_path.parent.mkdir(parents=True, exist_ok=True)
        r = client.get(f"/jobs/{job_id}/grid.exr")
        r.raise_for_status()
        grid_path.write_bytes(r.content)
    gf = read_grid(grid_path)
    r = client.get(f"/jobs/{job_id}/volume")
    r.raise_for_status()
    values = np.load(io.BytesIO(r.content))
    meta = job_status(client, job_id)["volume"]  # float64; the grid file rounds them to float32
    volume = Volume(values, tuple(meta["spacing"]), tuple(meta["origin"]))
    return Scene.from_json(gf.scene_json), volume, gf.isovalues


# ----------------------------------------------------------------------------- the page


def open_viewer(browser, url: str):
    """The viewer on `url` with a WIDTH x HEIGHT canvas, specular off; console errors collected."""
    page = browser.new_page(viewport={"width": WIDTH + 400, "height": HEIGHT + 200})
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    page.add_style_tag(content=f"#view {{ width: {WIDTH}px !important; height: {HEIGHT}px !important; }}")
    page.wait_for_selector("body[data-ready='1']", timeout=300_000)
    page.evaluate("window.illumgrid.setOptions({ specular: false })")
    return page, errors


def viewer_frame(page, isovalue: float, mode: str) -> dict:
    """The page's converged linear frame at `isovalue` in `mode` (readFrame's fields, as arrays)."""
    page.evaluate("(c) => window.illumgrid.setIsovalue(c)", isovalue)
    page.evaluate("(m) => window.illumgrid.setMode(m)", mode)
    t0 = time.perf_counter()
    page.evaluate("window.illumgrid.converged()")
    f = page.evaluate("window.illumgrid.readFrame()")
    f["seconds"] = time.perf_counter() - t0
    f["rgb"] = np.asarray(f["rgb"], np.float32).reshape(f["height"], f["width"], 3)
    f["coverage"] = np.asarray(f["coverage"], np.float32).reshape(f["height"], f["width"])
    return f


# ----------------------------------------------------------------------------- the reference


def reference_image(scene: Scene, volume: Volume, isovalue: float, frames: int, samples: int,
                    cache: Path, log) -> RenderedImage:
    """The traced image of the page's default view at `isovalue`, cached by its inputs."""
    key = hashlib.sha256(json.dumps([REFERENCE_VERSION, scene.to_json(), hashlib.sha256(volume.values.tobytes()).hexdigest(),
                                     volume.spacing, volume.origin, isovalue, WIDTH, HEIGHT, frames,
                                     samples]).encode()).hexdigest()[:24]
    path = cache / "references" / f"{key}.npz"
    if path.exists():
        with np.load(path) as z:
            return RenderedImage(**{k: z[k] for k in ("radiance", "stderr", "coverage", "light")})
    t0 = time.perf_counter()
    image = render_image(scene, extract_level_set(volume, isovalue), default_camera(scene), WIDTH, HEIGHT,
                         samples, np.random.default_rng(int(key[:8], 16)), offsets=frame_offsets(frames),
                         settings=TransportSettings(threads=2))
    log(f"  reference at {isovalue:.4g}: {frames} x {samples} paths per pixel, {time.perf_counter() - t0:.0f} s")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, radiance=image.radiance, stderr=image.stderr, coverage=image.coverage,
                        light=image.light)
    return image


# ----------------------------------------------------------------------------- the run


def run_demo(name: str, size: int, fractions, samples: int, frames: int, url: str, browser,
             cache: Path, pictures: bool, log) -> list[dict]:
    volume = make_demo(name, size)
    with connect(url) as client:
        job_id = baked_job(client, volume, name, cache / "jobs.json", log)
        scene, served, baked = job_inputs(client, job_id, cache)
    plan = plan_bake(served, BakeSettings())
    if plan.scene.to_json() != scene.to_json():
        raise RuntimeError(f"the service's scene of {name} is not the default bake's")
    lo, hi = plan.report["range"]
    page, errors = open_viewer(browser, f"{url}/view/{job_id}?frames={frames}")
    rows = []
    try:
        for fraction, c in zip(fractions, held_out_isovalues(lo, hi, tuple(fractions))):
            c = float(np.float32(c))  # the page holds isovalues as float32
            ref = reference_image(scene, served, c, frames, samples, cache, log)
            ref_display = None
            shots = {}
            for mode in MODES:
                f = viewer_frame(page, c, mode)
                if f["frames"] != frames or f["rgb"].shape != ref.radiance.shape:
                    raise RuntimeError(f"the page averaged {f['frames']} frames of {f['rgb'].shape}, "
                                       f"the reference {frames} of {ref.radiance.shape}")
                ref_display = display(ref.radiance, f["exposure"], ref.coverage)
                test_display = display(f["rgb"], f["exposure"], f["coverage"])
                flip, flip_map = flip_error(ref_display, test_display)
                Yref = luminance(ref.radiance)
                seen = ref.light == 0
                rows.append(dict(
                    demo=name, size=size, isovalue=c, fraction=fraction, mode=mode,
                    rel_rms=luminance_error(f["rgb"], ref), flip=flip,
                    bias=float(np.sum(seen * (luminance(f["rgb"]) - Yref)) / np.sum(seen * Yref)),
                    reference_stderr=float(np.sqrt(np.sum(seen * luminance_stderr(np.nan_to_num(ref.stderr)) ** 2)
                                                   / np.sum(seen * Yref ** 2))),
                    coverage_mismatch=float(np.abs(f["coverage"] - ref.coverage).mean()),
                    nearest_baked=float(np.min(np.abs(baked - c))), frames=frames,
                    paths_per_pixel=frames * samples, page_seconds=round(f["seconds"], 1)))
                shots[mode] = (f, test_display, flip_map)
            if pictures and fraction == fractions[0]:
                picture(ROOT / "docs" / f"image_{name}.png", name, c, ref, ref_display, shots)
    finally:
        page.close()
    if errors:
        log(f"  console errors: {errors[:3]}")
    return rows


def picture(path: Path, name: str, isovalue: float, ref: RenderedImage, ref_display, shots) -> None:
    """Viewer frames, the reference, the signed luminance difference and FLIP of each mode."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    Yref = luminance(ref.radiance)
    scale = float(np.mean(Yref[ref.light == 0]))
    fig, axes = plt.subplots(len(shots), 4, figsize=(13, 2.55 * len(shots)), squeeze=False)
    for row, (mode, (f, shown, flip_map)) in zip(axes, shots.items()):
        diff = np.where(ref.light > 0, 0, (luminance(f["rgb"]) - Yref) / scale)
        panels = [(shown, f"viewer, {mode}"), (ref_display, "path traced"),
                  (diff, "(Y - Yref) / mean Yref"), (flip_map, "FLIP")]
        for ax, (img, title) in zip(row, panels):
            if img.ndim == 3:
                ax.imshow(np.clip(img, 0, 1))
            else:
                im = ax.imshow(img, cmap="RdBu_r" if img is diff else "magma",
                               vmin=-0.5 if img is diff else 0, vmax=0.5 if img is diff else 1)
                fig.colorbar(im, ax=ax, fraction=0.035, pad=0.02)
            ax.set_title(title, fontsize=8)
            ax.set_axis_off()
    fig.suptitle(f"{name}, isovalue {isovalue:.4g}, {WIDTH}x{HEIGHT}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", default="head,fluid,neuron,pasta")
    ap.add_argument("--size", type=int, default=64, help="samples per axis of every demo")
    ap.add_argument("--fractions", default="0.35,0.6", help="held-out isovalues, fractions of the value range")
    ap.add_argument("--samples", type=int, default=8, help="reference paths per sub-pixel point")
    ap.add_argument("--frames", type=int, default=32, help="frames the page averages (its ?frames=)")
    ap.add_argument("--pictures", choices=["head", "all", "none"], default="head")
    ap.add_argument("--cache", default=str(ROOT / ".cache" / "image_error"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "image_error.csv"))
    args = ap.parse_args()
    log = lambda s: print(s, flush=True)
    cache = Path(args.cache)
    fractions = [float(x) for x in args.fractions.split(",")]
    from playwright.sync_api import sync_playwright

    rows = []
    (cache / "service").mkdir(parents=True, exist_ok=True)
    service = start_server(cache / "service", workers=2, max_upload_bytes=4 << 30, lease_seconds=LEASE_SECONDS, log=False)
    url = service.url
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            for name in args.demos.split(","):
                log(f"{name} {args.size}^3")
                rows += run_demo(name, args.size, fractions, args.samples, args.frames, url, browser,
                                 cache, args.pictures == "all" or (args.pictures == "head" and name == "head"), log)
            browser.close()
    finally:
        service.stop(timeout=30)
    with open(args.out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    log(f"\n{'demo':<7} {'iso':>9} {'mode':<7} {'rel RMS Y':>9} {'FLIP':>6} {'bias':>7} {'ref se':>7} {'cov diff':>8}")
    for r in rows:
        log(f"{r['demo']:<7} {r['isovalue']:>9.4g} {r['mode']:<7} {r['rel_rms']:>9.2%} {r['flip']:>6.3f} "
            f"{r['bias']:>+7.1%} {r['reference_stderr']:>7.2%} {r['coverage_mismatch']:>8.4f}")


if __name__ == "__main__":
    main()
