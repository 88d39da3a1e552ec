"""The viewer in headless Chromium: surface extraction per isovalue, a whole sweep, frame times.

For each size N the `head` demo (`service.demos.make_demo('head', size=N)`) is served as a job
by a tiny local server (service.testing.FakeService, as in the browser tests), with a made-up
flat grid and walls (frame cost does not depend on the grid's values). Printed per size:

- extraction time per isovalue (in the Web Worker, copies excluded) at three isovalues, the
  round trip from request to mesh received, and the upload of the mesh to GPU buffers;
- a sweep over `--sweep` isovalues, each shown in one frame (extraction, transfer, upload,
  a first shadow batch and the frame), as while the slider is dragged;
- frame time of a view shaded from scratch with GI (hybrid: grid indirect + live direct light
  with shadows of one light set) and with local lighting, and their ratio.

Run: `.venv/bin/python benchmarks/viewer.py [--sizes 64 128 256] [--sweep 16] [--vertices cells|cpu]
[--browser-args ...]`; on a machine with a GPU, `--browser-args --headless=new --use-angle=vulkan` (or
the platform's ANGLE backend) times the GPU's own work: the surface's triangle pass and the frames.
"""
from __future__ import annotations

import argparse
import io
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from illumgrid.service.demos import make_demo  # noqa: E402
from illumgrid.service.testing import CHROMIUM, CHROMIUM_ARGS, FakeJob, FakeService, fake_job  # noqa: E402
from illumgrid.worker.grid import GridSpec, IlluminationGrid  # noqa: E402
from illumgrid.worker.gridfile import WallSamples, write_grid  # noqa: E402
from illumgrid.worker.scene import SceneSettings, build_scene, wall_points  # noqa: E402


def job_files(size: int, tmp: Path) -> tuple[dict, np.ndarray]:
    """grid.exr and volume (.npy bytes) of the head demo at size^3, and three isovalues."""
    volume = make_demo("head", size=size)
    lo, hi = (np.asarray(b) for b in volume.bounds())
    scene = build_scene(SceneSettings(), lo, hi)
    mesh = wall_points(scene, 16)
    dims = (16, 16, 16)
    spec = GridSpec(dims_xyz=dims, origin=tuple(lo), spacing=tuple((hi - lo) / (np.asarray(dims) - 1)))
    flat = np.full(dims[::-1] + (3,), 0.3)
    v = volume.values
    # skin, skull and brain-like levels of the MRI-like head (its noise floor lies below)
    isovalues = (float(v.max()) * np.array([0.15, 0.45, 0.8])).astype(np.float32)
    walls = WallSamples(vertices=mesh.vertices, normals=mesh.normals, albedo=mesh.albedo, faces=mesh.faces,
                        total=np.broadcast_to(mesh.albedo, (3,) + mesh.albedo.shape),
                        indirect=np.broadcast_to(0.3 * mesh.albedo, (3,) + mesh.albedo.shape))
    write_grid(tmp / f"grid{size}.exr", IlluminationGrid.from_rgb(flat, 0.3 * flat, np.ones(dims[::-1]), spec),
               walls, {"method": "benchmark"}, isovalues=isovalues, scene_json=scene.to_json(), volume=volume)
    buf = io.BytesIO()
    np.save(buf, v)
    return {"grid.exr": (tmp / f"grid{size}.exr").read_bytes(), "volume": buf.getvalue()}, isovalues


def measure(browser, url: str, isovalues: np.ndarray, sweep: int) -> dict:
    page = browser.new_page(viewport={"width": 1000, "height": 700})
    t0 = time.perf_counter()
    page.goto(url)
    page.wait_for_selector("body[data-ready='1']", timeout=600_000)
    out = {"load_s": time.perf_counter() - t0}
    ig = "window.illumgrid"
    extract, trip, upload, tris = [], [], [], []
    for c in isovalues:
        for repeat in range(2):  # the second, warm, run is kept
            c_js = float(c) * (1 + 1e-6 * repeat)
            page.evaluate(f"{ig}.setIsovalue({c_js}, {{until: 'drawn'}})")
        s = page.evaluate(f"{ig}.state()")
        extract.append(s["extractMs"])
        trip.append(s["roundTripMs"])
        upload.append(s["uploadMs"])
        tris.append(s["triangles"])
    out.update(extract_ms=extract, round_trip_ms=trip, upload_ms=upload, triangles=tris)
    lo, hi = float(isovalues[0]), float(isovalues[-1])
    steps = np.linspace(lo, hi, sweep)
    t0 = time.perf_counter()
    for c in steps:
        page.evaluate(f"{ig}.setIsovalue({float(c)}, {{until: 'drawn'}})")
    out["sweep_ms_per_isovalue"] = (time.perf_counter() - t0) * 1e3 / sweep
    page.evaluate(f"{ig}.setIsovalue({float(isovalues[1])})")
    for mode in ("hybrid", "local"):
        page.evaluate(f"{ig}.setMode('{mode}')")
        out[f"frame_ms_{mode}"] = page.evaluate(f"{ig}.timeFrames(5)")
    s = page.evaluate(f"{ig}.state()")
    out["canvas"] = s["canvas"]
    out["gpu"] = s["gpu"]
    out["vertices"] = s["vertices"]
    out["light_points"] = s["lightPoints"]
    page.close()
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 256])
    ap.add_argument("--sweep", type=int, default=16, help="isovalues in the timed sweep")
    ap.add_argument("--vertices", choices=["cells", "cpu"], default=None,
                    help="where the surface is made (the page's ?vertices=; default: the page's own choice, "
                         "cells on a GPU, cpu on a CPU rasteriser such as SwiftShader)")
    ap.add_argument("--browser-args", nargs="*", default=None,
                    help="Chromium flags in place of the SwiftShader ones (e.g. to run on a real GPU)")
    args = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        jobs = []
        isos = {}
        for n in args.sizes:
            files, isos[n] = job_files(n, Path(tmp))
            jobs.append(FakeJob(fake_job(f"head{n}", isovalues=[float(c) for c in isos[n]]), files))
        service = FakeService(jobs)
        rows = []
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM),
                                        args=CHROMIUM_ARGS if args.browser_args is None else args.browser_args)
            for n in args.sizes:
                query = f"?vertices={args.vertices}" if args.vertices else ""
                r = measure(browser, f"{service.url}/view/head{n}{query}", isos[n], args.sweep)
                rows.append((n, r))
                print(f"size {n}^3 measured", file=sys.stderr, flush=True)
            browser.close()
        service.close()

    print(f"Viewer in headless Chromium ({rows[0][1]['gpu']}), surface made: {rows[0][1]['vertices']}; head demo; times in ms")
    print(f"canvas {rows[0][1]['canvas'][0]}x{rows[0][1]['canvas'][1]} px, {rows[0][1]['light_points']} light "
          f"points per set, sweep of {args.sweep} isovalues\n")
    head = f"{'size':>6} {'isovalue':>9} {'triangles':>10} {'extract':>8} {'round trip':>11} {'upload':>8}"
    print(head)
    print("-" * len(head))
    for n, r in rows:
        for k, c in enumerate(isos[n]):
            print(f"{n:>4}^3 {c:9.2f} {r['triangles'][k]:10d} {r['extract_ms'][k]:8.1f} "
                  f"{r['round_trip_ms'][k]:11.1f} {r['upload_ms'][k]:8.1f}")
    print()
    head = f"{'size':>6} {'load s':>7} {'sweep ms/isovalue':>18} {'frame GI':>9} {'frame local':>12} {'GI/local':>9}"
    print(head)
    print("-" * len(head))
    for n, r in rows:
        print(f"{n:>4}^3 {r['load_s']:7.1f} {r['sweep_ms_per_isovalue']:18.1f} {r['frame_ms_hybrid']:9.1f} "
              f"{r['frame_ms_local']:12.1f} {r['frame_ms_hybrid'] / r['frame_ms_local']:9.2f}")


if __name__ == "__main__":
    main()
