"""The viewer in headless Chromium: surface extraction per isovalue, a whole sweep, frame times.

For each size N the `head` demo (`worker.demos.make_demo('head', size=N)`) is served as a job
by a tiny local server (tests.kit.servers.FakeService, as in the browser tests), with a made-up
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

`--real-sizes [head:256 head:512 ct]` measures the page on large volumes instead, once per volume
encoding (`--encodings f32 auto`: the float32 download the page used to take, and the 8/16-bit one
of worker/formats/encodings.py, served with its scale and offset headers as `GET /jobs/{id}/volume` sends
them): the download's bytes (raw, and gzipped as the route compresses them), the time to first
picture (navigation to the first frame with a surface), the volume's download within it, the level
the page shows (1/2 where the volume passes the GPU's texture limits), the full level's extraction
per isovalue and the coarse level's while the slider moves. `ct` is `make_demo('ct')`, 512 x 512 x
600 whole Hounsfield units.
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

from illumgrid.worker.demos import make_demo  # noqa: E402
from tests.kit.servers import CHROMIUM, CHROMIUM_ARGS, FakeJob, FakeService, fake_job  # noqa: E402
from illumgrid.worker.grid import GridSpec, IlluminationGrid  # noqa: E402
from illumgrid.worker.gridfile import WallSamples, write_grid  # noqa: E402
from illumgrid.worker.scene import SceneSettings, build_scene, wall_points  # noqa: E402


def job_files(size: int, tmp: Path) -> tuple[dict, np.ndarray]:
    """grid.exr and volume (.npy bytes) of the head demo at size^3, and three isovalues."""
    volume = make_demo("head", size=size)
    # skin, skull and brain-like levels of the MRI-like head (its noise floor lies below)
    isovalues = (float(volume.values.max()) * np.array([0.15, 0.45, 0.8])).astype(np.float32)
    grid = grid_file(volume, isovalues, tmp / f"grid{size}.exr")
    buf = io.BytesIO()
    np.save(buf, volume.values)
    return {"grid.exr": grid, "volume": buf.getvalue()}, isovalues


def grid_file(volume, isovalues: np.ndarray, path: Path) -> bytes:
    """A grid.exr for `volume`: a made-up flat grid and walls (frame cost does not depend on them)."""
    lo, hi = (np.asarray(b) for b in volume.bounds())
    scene = build_scene(SceneSettings(), lo, hi)
    mesh = wall_points(scene, 16)
    dims = (16, 16, 16)
    spec = GridSpec(dims_xyz=dims, origin=tuple(lo), spacing=tuple((hi - lo) / (np.asarray(dims) - 1)))
    flat = np.full(dims[::-1] + (3,), 0.3)
    walls = WallSamples(vertices=mesh.vertices, normals=mesh.normals, albedo=mesh.albedo, faces=mesh.faces,
                        total=np.broadcast_to(mesh.albedo, (3,) + mesh.albedo.shape),
                        indirect=np.broadcast_to(0.3 * mesh.albedo, (3,) + mesh.albedo.shape))
    write_grid(path, IlluminationGrid.from_rgb(flat, 0.3 * flat, np.ones(dims[::-1]), spec),
               walls, {"method": "benchmark"}, isovalues=isovalues, scene_json=scene.to_json(), volume=volume)
    return path.read_bytes()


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


# ------------------------------------------------------------------------------- real sizes


def real_volume(spec: str):
    """`head:N` (the head demo at N^3) or `ct` (the CT demo), and three isovalues on it."""
    if spec == "ct":
        volume = make_demo("ct")
        return volume, np.array([-500.0, 200.0, 700.0], np.float32)  # skin, soft tissue to bone, bone (HU)
    name, _, size = spec.partition(":")
    volume = make_demo(name, size=int(size))
    return volume, (float(volume.values.max()) * np.array([0.15, 0.45, 0.8])).astype(np.float32)


def gzip_bytes(path: Path, level: int) -> int:
    """Bytes of `path` gzipped at `level`, as the route compresses it (counted, not kept)."""
    import gzip

    class Count(io.RawIOBase):
        n = 0

        def writable(self):
            return True

        def write(self, b):
            self.n += len(b)
            return len(b)

    sink = Count()
    with open(path, "rb") as fin, gzip.GzipFile(fileobj=sink, mode="wb", compresslevel=level) as fout:
        while chunk := fin.read(1 << 22):
            fout.write(chunk)
    return sink.n


def served_volume(volume, encoding: str, tmp: Path) -> tuple[bytes, dict, int]:
    """The volume as `GET /jobs/{id}/volume?encoding=` serves it: body, headers, gzipped bytes."""
    from illumgrid.worker.formats.encodings import encode_volume

    npy = tmp / "volume.npy"
    if not npy.exists():
        np.save(npy, volume.values)
    if encoding == "f32":
        return npy.read_bytes(), {}, gzip_bytes(npy, 6)
    enc = encode_volume(npy, tmp, encoding)
    headers = {"x-volume-encoding": enc.encoding, "x-volume-scale": repr(enc.scale),
               "x-volume-offset": repr(enc.offset), "x-volume-exact": "1" if enc.exact else "0"}
    return enc.path.read_bytes(), headers, gzip_bytes(enc.path, 1)


# The slider moved to c by one input event: the coarse level's extraction ms, once it is back
# (null without a coarse level), then the full one's once the slider has rested (2 min at most).
SLIDE_TO = """async (c) => {
  const ig = window.illumgrid;
  const slider = document.getElementById('isovalue');
  slider.value = String(c);
  slider.dispatchEvent(new Event('input'));
  const end = Number(slider.value);
  const t0 = performance.now();
  const until = (f) => new Promise((resolve) => {
    const t = () => (f() || performance.now() - t0 > 120e3 ? resolve() : setTimeout(t, 5));
    t();
  });
  let coarse = null;
  if (ig.state().coarseFactor > 1) {
    const before = ig.state().coarseMs;
    await until(() => ig.state().coarseMs !== before);  // shown, or come after the full level (then not shown)
    coarse = ig.state().coarseMs;
  }
  await until(() => ig.state().meshLevel === 'full' && ig.state().meshIsovalue === end);
  return { coarse, full: ig.state().extractMs, triangles: ig.state().triangles };
}"""


def measure_real(browser, url: str, isovalues: np.ndarray) -> dict:
    page = browser.new_page(viewport={"width": 640, "height": 480})
    t0 = time.perf_counter()
    page.goto(url)
    page.wait_for_selector("body[data-ready='1']", timeout=600_000)
    out = {"first_picture_s": time.perf_counter() - t0}
    out["download_s"] = page.evaluate("""() => {
      const e = performance.getEntriesByType('resource').find((r) => r.name.includes('/volume?'));
      return e ? (e.responseEnd - e.startTime) / 1000 : null;
    }""")
    ig = "window.illumgrid"
    s = page.evaluate(f"{ig}.state()")
    out.update(fit=s["volume"]["fitFactor"], shown=s["volume"]["dims"], coarse_factor=s["coarseFactor"],
               encoding=s["volume"]["encoding"], gpu=s["gpu"], vertices=s["vertices"])
    out["full_ms"], out["coarse_ms"], out["triangles"] = [], [], []
    page.evaluate(f"{ig}.setMode('local')")  # frames without shadows: the extractions are timed here
    for c in isovalues:
        for _ in range(2):  # the second, warm, run is kept
            other = float(isovalues[-1] if c == isovalues[0] else isovalues[0])
            page.evaluate(f"{ig}.setIsovalue({other}, {{until: 'drawn'}})")
            r = page.evaluate(SLIDE_TO, float(c))
        out["full_ms"].append(r["full"])
        out["coarse_ms"].append(r["coarse"])
        out["triangles"].append(r["triangles"])
    page.close()
    return out


def print_real(r: dict, header: bool) -> None:
    """One volume and encoding's figures, as they come (a run on large volumes is long)."""
    if header:
        print(f"Viewer on large volumes, headless Chromium ({r['gpu']}), surface made: {r['vertices']}")
        print(f"{'volume':>9} {'dims':>13} {'enc':>4} {'MB raw':>7} {'MB gzip':>8} {'first pic s':>12} "
              f"{'download s':>11} {'shown':>13} {'coarse':>6} {'load avg':>9}   full ms / coarse ms per isovalue")
    coarse = f"1/{r['coarse_factor']}" if r["coarse_factor"] > 1 else "-"
    per = ", ".join(f"{c:g}: {r['triangles'][k]} tris {r['full_ms'][k]:.1f} / "
                    f"{'-' if r['coarse_ms'][k] is None else format(r['coarse_ms'][k], '.1f')}"
                    for k, c in enumerate(r["isovalues"]))
    print(f"{r['spec']:>9} {'x'.join(map(str, r['dims'])):>13} {r['encoding']:>4} {r['raw'] / 1048576:7.1f} "
          f"{r['zipped'] / 1048576:8.1f} {r['first_picture_s']:12.1f} {r['download_s']:11.2f} "
          f"{'x'.join(map(str, r['shown'])):>13} {coarse:>6} {r['load']:9.1f}   {per}", flush=True)


def real_sizes(specs: list[str], encodings: list[str], vertices: str | None, browser_args) -> None:
    from playwright.sync_api import sync_playwright
    import os
    import tempfile

    header = True
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM),
                                    args=CHROMIUM_ARGS if browser_args is None else browser_args)
        for spec in specs:
            volume, isovalues = real_volume(spec)
            folder = Path(tmp) / spec.replace(":", "")
            folder.mkdir()
            grid = grid_file(volume, isovalues, folder / "grid.exr")
            for encoding in encodings:
                body, headers, zipped = served_volume(volume, encoding, folder)
                job = FakeJob(fake_job("big", isovalues=[float(c) for c in isovalues]),
                              {"grid.exr": grid, "volume": body}, {"volume": headers})
                raw = len(body)
                del body
                with FakeService([job]) as service:
                    query = f"&vertices={vertices}" if vertices else ""
                    r = measure_real(browser, f"{service.url}/view/big?frames=1&volume={encoding}{query}", isovalues)
                del job
                print_real(dict(spec=spec, dims=volume.shape_xyz, raw=raw, zipped=zipped, isovalues=isovalues,
                                load=os.getloadavg()[0], **r), header)
                header = False
            del volume
        browser.close()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 256])
    ap.add_argument("--sweep", type=int, default=16, help="isovalues in the timed sweep")
    ap.add_argument("--vertices", choices=["cells", "cpu"], default=None,
                    help="where the surface is made (the page's ?vertices=; default: the page's own choice, "
                         "cells on a GPU, cpu on a CPU rasteriser such as SwiftShader)")
    ap.add_argument("--browser-args", nargs="*", default=None,
                    help="Chromium flags in place of the SwiftShader ones (e.g. to run on a real GPU)")
    ap.add_argument("--real-sizes", nargs="*", default=None, metavar="VOLUME",
                    help="measure large volumes instead (head:N or ct; none given: head:256 head:512 ct)")
    ap.add_argument("--encodings", nargs="+", default=["f32", "auto"], choices=["f32", "u16", "u8", "auto"],
                    help="volume downloads compared with --real-sizes")
    args = ap.parse_args(argv)
    if args.real_sizes is not None:
        real_sizes(args.real_sizes or ["head:256", "head:512", "ct"], args.encodings, args.vertices, args.browser_args)
        return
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
