"""The marching-cubes engines' test harness (both engines' test files use it): test volumes,
the reference meshes of scikit-image, the node CLI and a Chromium page over web/."""
from __future__ import annotations

import contextlib
import functools
import json
import shutil
import subprocess
import threading
from dataclasses import dataclass
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
import numpy as np
from scipy.ndimage import gaussian_filter
from skimage.measure import marching_cubes
from illumgrid.worker.volume import Volume


REPO = Path(__file__).resolve().parents[2]


CLI = REPO / "tests" / "js" / "mc_cli.mjs"


NODE = shutil.which("node") or "/usr/bin/node"


CHROMIUM = Path("/usr/bin/chromium")


@dataclass(frozen=True)
class Mesh:
    """One extraction: positions/normals (n, 3) world xyz, faces (m, 3) vertex ids."""

    positions: np.ndarray
    normals: np.ndarray
    faces: np.ndarray


def run_node(script: Path, volume: Volume, isovalues, tmp: Path, slab=None, **meta_extra):
    """Write `volume` and its frame to `tmp`, run `script` (node) on them; its summary.json.
    `meta_extra` goes into the script's META.json beside the frame (e.g. sampleBase)."""
    tmp.mkdir(parents=True, exist_ok=True)
    volume.values.tofile(tmp / "volume.f32")
    meta = {"dims": list(volume.shape_xyz), "spacing": list(volume.spacing), "origin": list(volume.origin),
            "isovalues": [float(c) for c in isovalues], "slab": slab, **meta_extra}
    (tmp / "meta.json").write_text(json.dumps(meta))
    done = subprocess.run([NODE, str(script), str(tmp / "volume.f32"), str(tmp / "meta.json"), str(tmp)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, f"{script.name} failed:\n{done.stderr}"
    return json.loads((tmp / "summary.json").read_text())


def read_meshes(summary: list[dict], stems) -> list[Mesh]:
    """The meshes a node script wrote as `<stem>.positions.f32`, `.normals.f32`, `.indices.u32`."""
    meshes = []
    for s, stem in zip(summary, stems):
        p = np.fromfile(f"{stem}.positions.f32", np.float32).reshape(-1, 3)
        nn = np.fromfile(f"{stem}.normals.f32", np.float32).reshape(-1, 3)
        f = np.fromfile(f"{stem}.indices.u32", np.uint32).reshape(-1, 3).astype(np.int64)
        assert len(p) == s["vertexCount"] and len(f) == s["triangleCount"]
        meshes.append(Mesh(p, nn, f))
    return meshes


def area_and_volume(positions: np.ndarray, faces: np.ndarray) -> tuple[float, float]:
    """Surface area, and signed enclosed volume by the divergence theorem (> 0 if faces wind outward)."""
    a, b, c = (positions.astype(np.float64)[faces[:, q]] for q in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
    return float(area), float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


def skimage_mesh(volume: Volume, c: float, method: str = "lewiner") -> tuple[np.ndarray, np.ndarray]:
    """scikit-image's level set f = c, vertices in world xyz."""
    sx, sy, sz = volume.spacing
    verts, faces, _, _ = marching_cubes(volume.values, c, spacing=(sz, sy, sx), method=method)
    return verts[:, ::-1] + np.asarray(volume.origin), faces.astype(np.int64)


def world_grid(shape_zyx, spacing, origin):
    """World coordinates z, y, x of every sample, each (D, H, W)."""
    return np.meshgrid(*(np.arange(n) * s + o for n, s, o in zip(shape_zyx, spacing[::-1], origin[::-1])),
                       indexing="ij")


SPACING = (0.8, 1.0, 1.25)  # anisotropic, xyz


ORIGIN = (-10.0, 5.0, 2.0)


SHAPE = (44, 40, 48)  # (D, H, W): not multiples of the brick size


def centre():
    return np.asarray(ORIGIN) + (np.asarray(SHAPE[::-1]) - 1) * np.asarray(SPACING) / 2


def sphere() -> Volume:
    """15 - distance from the box centre (world units): level set c is a sphere of radius 15 - c."""
    z, y, x = world_grid(SHAPE, SPACING, ORIGIN)
    cx, cy, cz = centre()
    return Volume((15 - np.sqrt((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2)).astype(np.float32), SPACING, ORIGIN)


def torus() -> Volume:
    """6 - distance from a circle of radius 11 in the plane z = centre: tori of tube radius 6 - c."""
    z, y, x = world_grid(SHAPE, SPACING, ORIGIN)
    cx, cy, cz = centre()
    ring = np.sqrt((x - cx) ** 2 + (y - cy) ** 2) - 11
    return Volume((6 - np.sqrt(ring ** 2 + (z - cz) ** 2)).astype(np.float32), SPACING, ORIGIN)


def folded(rng: np.random.Generator, n: int = 56) -> Volume:
    """Smoothed noise on a ball: a folded, many-handled surface kept away from the border."""
    noise = gaussian_filter(rng.normal(size=(n, n, n)), 2.0)
    k, j, i = np.mgrid[:n, :n, :n]
    r = np.sqrt((i - 27.5) ** 2 + (j - 27.5) ** 2 + (k - 27.5) ** 2) / 27.5
    ball = 3 * (0.75 - r) - 8 * np.clip(r - 0.85, 0, None)  # steep beyond r = 0.85: nothing reaches the border
    return Volume((0.5 * noise / noise.std() + ball).astype(np.float32))


def exact_sample_near(volume: Volume, c: float) -> float:
    """The sample value nearest c: an isovalue some samples equal exactly."""
    v = volume.values.ravel()
    return float(v[np.argmin(np.abs(v - c))])


@functools.cache
def volumes() -> dict[str, Volume]:
    return {"sphere": sphere(), "torus": torus(), "folded": folded(np.random.default_rng(5))}


def isovalues_for(name: str) -> list[float]:
    v = volumes()[name]
    return [0.0, 1.0, 2.0, exact_sample_near(v, 0.5), exact_sample_near(v, 1.5)]


class _QuietHandler(SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass

    def guess_type(self, path):  # module workers need a JavaScript MIME type
        return "text/javascript" if str(path).endswith((".js", ".mjs")) else super().guess_type(path)


@contextlib.contextmanager
def chromium_page():
    """A headless Chromium page on a local server of web/ (same origin as the workers' scripts)."""
    from playwright.sync_api import sync_playwright

    handler = functools.partial(_QuietHandler, directory=str(REPO / "web"))
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=[
                "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{server.server_port}/mc/mc.js")
            yield page
            browser.close()
    finally:
        server.shutdown()
        server.server_close()


# A MeshPool of 2 on one volume, once per entry of `cuts` (pool.slabs: null for zSlabs'), one
# isovalue each; then, with `bad` cuts, the error posting a volume throws (null if none).
POOL_RUNS_SCRIPT = """async ([values, dims, spacing, origin, iso, cuts, bad]) => {
  const { MeshPool } = await import('/mc/pool.js');
  const pool = new MeshPool('/mc/worker.js', { workers: 2 });
  const next = () => new Promise((resolve) => { pool.onmessage = (e) => resolve(e.data); });
  const runs = [];
  for (const slabs of cuts) {
    pool.slabs = slabs;
    let reply = next();
    pool.postMessage({ type: 'volume', data: new Float32Array(values), dims, spacing, origin });
    const ready = await reply;
    reply = next();
    pool.postMessage({ type: 'extract', iso, id: 1 });
    const m = await reply;
    runs.push({ ready, type: m.type, engine: m.engine, triangles: m.parts.map((q) => q.triangleCount),
      indices: Array.from(m.indices) });
  }
  let refused = null;
  if (bad) {
    pool.slabs = bad;
    try { pool.postMessage({ type: 'volume', data: new Float32Array(values), dims, spacing, origin }); }
    catch (e) { refused = e.name; }
  }
  pool.terminate();
  return { runs, refused };
}"""


def pool_runs(page, volume: Volume, iso: float, cuts, bad=None) -> dict:
    """POOL_RUNS_SCRIPT on `volume` in `page`: {'runs': [...], 'refused': error name or None}."""
    return page.evaluate(POOL_RUNS_SCRIPT, [volume.values.ravel().tolist(), list(volume.shape_xyz),
                                            list(volume.spacing), list(volume.origin), iso, cuts, bad])
