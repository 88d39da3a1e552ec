"""web/mc/wasm.js, marching cubes in WebAssembly: the same mesh as web/mc/mc.js, the committed build, the
worker and the pool in Chromium (the viewer page's engine: tests/test_web_viewer.py).

Volumes are written with numpy; tests/js/mc_wasm_compare.mjs extracts them with both engines in one
node process and writes both meshes back. The wasm engine computes as mc.js does (double, rounded to
float32 at the store), so the meshes are compared bit for bit, not within a tolerance.
"""
from __future__ import annotations

import functools
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from tests.kit.mc import (CHROMIUM, NODE, SHAPE, SPACING, ORIGIN, area_and_volume, centre, chromium_page,
                               exact_sample_near, isovalues_for, pool_runs, read_meshes, run_node, skimage_mesh,
                               volumes, world_grid)
from illumgrid.worker.volume import Volume

REPO = Path(__file__).resolve().parent.parent
COMPARE = REPO / "tests" / "js" / "mc_wasm_compare.mjs"
WASM = REPO / "web" / "mc" / "wasm" / "mc.wasm"
CLANG = shutil.which("clang")

pytestmark = pytest.mark.skipif(not Path(NODE).exists(), reason="node is not installed")


def run_both(volume: Volume, isovalues, tmp: Path, slab=None, sample_base=0) -> dict:
    """Extract every isovalue with both engines; {'js': [Mesh], 'wasm': [Mesh], 'summary': ...}.
    The cut cells of each (sampleBase `sample_base`) are `<engine>_<n>.cells.u32` and `.cases.u8`
    under `tmp`."""
    summary = run_node(COMPARE, volume, isovalues, tmp, slab, sampleBase=sample_base)
    out = {"summary": summary}
    for engine in ("js", "wasm"):
        if "error" not in summary[engine]:
            meshes = summary[engine]["meshes"]
            out[engine] = read_meshes(meshes, [tmp / f"{engine}_{n}" for n in range(len(meshes))])
    return out


def assert_same_meshes(got: dict, what: str) -> None:
    assert len(got["js"]) == len(got["wasm"])
    for n, (a, b) in enumerate(zip(got["js"], got["wasm"])):
        label = f"{what}, isovalue #{n}"
        assert (len(b.positions), len(b.faces)) == (len(a.positions), len(a.faces)), \
            f"{label}: wasm {len(b.positions)} vertices / {len(b.faces)} triangles, js {len(a.positions)} / {len(a.faces)}"
        np.testing.assert_array_equal(b.faces, a.faces, err_msg=f"{label}: triangles differ")
        np.testing.assert_array_equal(b.positions, a.positions, err_msg=f"{label}: positions differ")
        np.testing.assert_array_equal(b.normals, a.normals, err_msg=f"{label}: normals differ")


@functools.cache
def rough_noise() -> Volume:
    """White noise, off the border: ambiguous faces everywhere."""
    values = np.random.default_rng(11).normal(size=(26, 27, 28)).astype(np.float32)
    values[[0, -1], :, :] = values[:, [0, -1], :] = values[:, :, [0, -1]] = -10
    return Volume(values)


def stepped_sphere() -> Volume:
    """Integer-valued shells: whole sets of samples equal the isovalue."""
    z, y, x = world_grid(SHAPE, SPACING, ORIGIN)
    cx, cy, cz = centre()
    return Volume(np.floor(15 - np.sqrt((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2)).astype(np.float32),
                  SPACING, ORIGIN)


# ------------------------------------------------------------------------------- same mesh as mc.js


@pytest.mark.parametrize("name", ["sphere", "torus", "folded"])
def test_wasm_mesh_equals_the_js_mesh_bit_for_bit(tmp_path, name):
    # Non-cubic dims (not multiples of the brick), anisotropic spacing, an offset origin; isovalues
    # between samples and equal to samples; buffers reused from one isovalue to the next.
    got = run_both(volumes()[name], isovalues_for(name), tmp_path)
    assert got["summary"]["sameIndex"], f"{name}: the engines' brick indices differ"
    assert_same_meshes(got, name)
    assert min(len(m.faces) for m in got["wasm"]) > 1000


def test_surfaces_cut_by_the_border_thin_volumes_and_plateaus_match_js(tmp_path):
    v = volumes()["sphere"]
    thin = gaussian_filter(np.random.default_rng(2).normal(size=(2, 30, 33)), (0, 3, 3)).astype(np.float32)
    cases = {
        "sphere larger than the box": (Volume(v.values + 8, v.spacing, v.origin), [0.0, 4.0]),
        "two samples deep": (Volume(thin, (1.0, 2.0, 0.5), (1.0, 2.0, 3.0)), [0.0, 0.01]),
        "plateaus": (stepped_sphere(), [0.0, 1.0, 3.0]),
        "rough noise": (rough_noise(), [0.0, 0.7, exact_sample_near(rough_noise(), 0.3)]),
    }
    for k, (what, (volume, isos)) in enumerate(cases.items()):
        got = run_both(volume, isos, tmp_path / str(k))
        assert_same_meshes(got, what)
        assert all(len(m.faces) > 0 for m in got["wasm"]), f"{what}: an empty mesh tests nothing"


def cut_cells(volume: Volume, c: float, k_range) -> dict[int, int]:
    """{corner-0 sample index: case code} of every cell with k in k_range that f = c cuts (numpy)."""
    f = volume.values > c                                   # (z, y, x), inside
    code = np.zeros(np.subtract(f.shape, 1), np.int64)
    for corner in range(8):
        dx, dy, dz = corner & 1, (corner >> 1) & 1, (corner >> 2) & 1
        code |= f[dz:f.shape[0] - 1 + dz, dy:f.shape[1] - 1 + dy, dx:f.shape[2] - 1 + dx].astype(np.int64) << corner
    W, H, _ = volume.shape_xyz
    k, j, i = np.nonzero((code != 0) & (code != 255))
    keep = (k >= k_range[0]) & (k < k_range[1])
    k, j, i = k[keep], j[keep], i[keep]
    return dict(zip(((k * H + j) * W + i).tolist(), code[k, j, i].tolist()))


@pytest.mark.parametrize("case", ["folded", "cut by the border", "slab"])
def test_cut_cells_are_every_cut_cell_with_its_case_by_triangle_count(tmp_path, case):
    # extractCells (the viewer's default: the GPU makes the triangles): both engines the same
    # lists; the cells are exactly those the isovalue cuts (numpy), each with its case code, in
    # buckets of 1..5 triangles that add up to the full mesh's triangle count.
    v = volumes()["sphere"] if case == "cut by the border" else volumes()["folded"]
    if case == "cut by the border":
        v = Volume(v.values + 8, v.spacing, v.origin)
    d = v.values.shape[0]
    slab = [8, 20] if case == "slab" else None
    base = 5 * v.shape_xyz[0] * v.shape_xyz[1] if case == "slab" else 0
    isos = [0.0, 4.0] if case == "cut by the border" else [0.5, -0.5]
    got = run_both(v, isos, tmp_path, slab=slab, sample_base=base)
    for n, (c, full) in enumerate(zip(isos, got["js"])):
        read = lambda engine, part, t: np.fromfile(tmp_path / f"{engine}_{n}.{part}", t)  # noqa: E731
        cells, cases = read("js", "cells.u32", np.uint32), read("js", "cases.u8", np.uint8)
        np.testing.assert_array_equal(read("wasm", "cells.u32", np.uint32), cells, err_msg=f"{case} c={c}: cells differ")
        np.testing.assert_array_equal(read("wasm", "cases.u8", np.uint8), cases)
        summary = {e: got["summary"][e]["meshes"][n]["cells"] for e in ("js", "wasm")}
        assert summary["js"] == summary["wasm"]
        counts = summary["js"]["counts"]
        assert summary["js"]["triangleCount"] == len(full.faces) == sum((t + 1) * k for t, k in enumerate(counts))
        expected = cut_cells(v, c, slab or [0, d - 1])
        assert len(cells) == len(expected) > 100
        assert dict(zip((cells.astype(np.int64) - base).tolist(), cases.tolist())) == expected
        # Bucket t - 1 holds the cells whose case makes t triangles, buckets in order.
        per_cell = np.asarray(got["summary"]["caseCounts"])[cases]
        np.testing.assert_array_equal(per_cell, np.repeat(np.arange(1, 6), counts))


def test_cell_ids_that_would_pass_32_bits_are_refused():
    script = """
      import * as js from './web/mc/mc.js';
      import * as wasm from './web/mc/wasm.js';
      const volume = new Float32Array(27).map((_, i) => i);
      const out = [];
      for (const e of [js, wasm]) {
        const idx = e.buildIndex(volume, [3, 3, 3]);
        const top = 2 ** 32 - 27;  // the largest base whose sample ids all fit 32 bits
        for (const sampleBase of [top, top + 1, -1, 0.5]) {
          try {
            const c = e.extractCells(volume, [3, 3, 3], 13.5, idx, undefined, undefined, { sampleBase });
            out.push(c.cells.every((id) => id >= top && id < 2 ** 32) && c.cellCount > 0 ? 'ok' : 'wrapped ids');
          } catch (err) { out.push(err.name + ': ' + err.message); }
        }
      }
      console.log(JSON.stringify(out));
    """
    done = subprocess.run([NODE, "--input-type=module", "-e", script], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    results = json.loads(done.stdout)
    for engine in (results[:4], results[4:]):
        assert engine[0] == "ok", engine[0]
        assert all(r.startswith("VolumeShapeError") and "sampleBase" in r for r in engine[1:]), engine


def test_z_slabs_match_js_slabs(tmp_path):
    v = volumes()["folded"]
    d = v.values.shape[0]
    for k, slab in enumerate(([0, 28], [28, d - 1], [4, 9])):
        got = run_both(v, [0.5, -0.5], tmp_path / str(k), slab=slab)
        assert_same_meshes(got, f"slab {slab}")


def test_wasm_area_and_enclosed_volume_match_skimage_within_half_percent(tmp_path):
    volume = volumes()["torus"]
    got = run_both(volume, [0.0, 2.0], tmp_path)
    for c, mesh in zip((0.0, 2.0), got["wasm"]):
        area, enclosed = area_and_volume(mesh.positions, mesh.faces)
        sk_area, sk_enclosed = area_and_volume(*skimage_mesh(volume, c, "lorensen"))
        assert abs(area / sk_area - 1) < 0.005 and abs(enclosed / abs(sk_enclosed) - 1) < 0.005, \
            f"c={c}: area {area:.2f} vs {sk_area:.2f}, volume {enclosed:.2f} vs {abs(sk_enclosed):.2f}"


def test_isovalues_with_no_surface_give_empty_meshes(tmp_path):
    v = volumes()["sphere"]
    top = float(v.values.max())
    got = run_both(v, [top, top + 1, float(v.values.min()) - 1, 0.0, top], tmp_path)
    sizes = [(len(m.positions), len(m.faces)) for m in got["wasm"]]
    assert sizes[:3] == [(0, 0)] * 3 and sizes[3][1] > 1000 and sizes[4] == (0, 0), sizes
    assert_same_meshes(got, "no surface")


def test_non_finite_samples_raise_the_same_typed_error_as_js(tmp_path):
    values = volumes()["sphere"].values.copy()
    values[3, 4, 5] = np.nan
    values[10, 11, 12] = np.inf
    got = run_both(Volume(values, SPACING, ORIGIN), [0.0], tmp_path)
    js, wasm = got["summary"]["js"]["error"], got["summary"]["wasm"]["error"]
    assert wasm["name"] == "VolumeValueError" and "2 non-finite samples" in wasm["message"], wasm
    assert wasm == js


def test_mismatched_arguments_raise_volume_shape_errors():
    script = """
      import { buildIndex, extract } from './web/mc/wasm.js';
      const out = [];
      const tryIt = (f) => { try { f(); out.push('ok'); } catch (e) { out.push(e.name + ': ' + e.message); } };
      tryIt(() => buildIndex(new Float32Array(10), [2, 2, 2]));
      tryIt(() => buildIndex(new Float32Array(4), [1, 2, 2]));
      const volume = new Float32Array(27);
      const idx = buildIndex(volume, [3, 3, 3]);
      tryIt(() => extract(new Float32Array(24), [2, 3, 4], [1, 1, 1], [0, 0, 0], 0, idx));
      tryIt(() => extract(volume, [3, 3, 3], [1, 0, 1], [0, 0, 0], 0, idx));
      tryIt(() => extract(volume, [3, 3, 3], [1, 1, 1], [0, NaN, 0], 0, idx));
      tryIt(() => extract(volume, [3, 3, 3], [1, 1, 1], [0, 0, 0], 0, idx, undefined, [1, 2]));
      console.log(JSON.stringify(out));
    """
    done = subprocess.run([NODE, "--input-type=module", "-e", script], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    results = json.loads(done.stdout)
    assert len(results) == 6
    for r in results:
        assert r.startswith("VolumeShapeError"), f"expected a VolumeShapeError, got {r!r}"
    assert "need 8 samples, volume has 10" in results[0]


def test_alternating_volumes_and_a_js_index_give_each_volumes_own_mesh():
    # One volume is resident in wasm memory at a time: switching must re-place the right one.
    script = """
      import * as js from './web/mc/mc.js';
      import * as wasm from './web/mc/wasm.js';
      const ball = (W, H, D, r) => {
        const v = new Float32Array(W * H * D);
        for (let k = 0; k < D; k++) for (let j = 0; j < H; j++) for (let i = 0; i < W; i++)
          v[(k * H + j) * W + i] = r - Math.hypot(i - W / 2, j - H / 2, k - D / 2);
        return v;
      };
      const a = ball(20, 11, 13, 5), b = ball(20, 17, 14, 6);
      const da = [20, 11, 13], db = [20, 17, 14];
      const ia = wasm.buildIndex(a, da), ib = wasm.buildIndex(b, db);
      const flat = (m) => [Array.from(m.indices), Array.from(m.positions)];
      const got = [wasm.extract(a, da, [1, 1, 1], [0, 0, 0], 0.3, ia), wasm.extract(b, db, [1, 1, 1], [0, 0, 0], 0.3, ib),
                   wasm.extract(a, da, [1, 1, 1], [0, 0, 0], 0.3, js.buildIndex(a, da))].map(flat);
      const want = [[a, da], [b, db], [a, da]].map(([v, d]) => flat(js.extract(v, d, [1, 1, 1], [0, 0, 0], 0.3, js.buildIndex(v, d))));
      console.log(JSON.stringify({ got, want }));
    """
    done = subprocess.run([NODE, "--input-type=module", "-e", script], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    for n, (g, w) in enumerate(zip(out["got"], out["want"])):
        assert len(w[0]) > 100 and g == w, f"extraction {n}: the wasm mesh is not this volume's"


# ------------------------------------------------------------------------------- the committed build


@pytest.mark.skipif(CLANG is None, reason="clang is not installed (apt-get install clang lld): cannot rebuild mc.wasm")
def test_committed_wasm_is_what_build_sh_makes_from_mc_c(tmp_path):
    out = tmp_path / "mc.wasm"
    done = subprocess.run(["sh", str(REPO / "web" / "mc" / "wasm" / "build.sh"), str(out)], capture_output=True, text=True)
    assert done.returncode == 0, f"build.sh failed:\n{done.stderr}"
    assert out.read_bytes() == WASM.read_bytes(), \
        "web/mc/wasm/mc.wasm is stale: run web/mc/wasm/build.sh and commit the result with its C sources"


# ------------------------------------------------------------------------------- the browser

needs_chromium = pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is not installed")

WORKER_SCRIPT = """async ([values, dims, spacing, origin, isovalues]) => {
  const worker = new Worker('/mc/worker.js', { type: 'module' });
  const next = () => new Promise((resolve) => { worker.onmessage = (e) => resolve(e.data); });
  const data = new Float32Array(values);
  let reply = next();
  worker.postMessage({ type: 'volume', data, dims, spacing, origin }, [data.buffer]);
  const ready = await reply;
  const meshes = [];
  for (const iso of isovalues) {
    reply = next();
    worker.postMessage({ type: 'extract', iso, id: meshes.length });
    const m = await reply;
    meshes.push({ engine: m.engine, type: m.type, positions: Array.from(m.positions), normals: Array.from(m.normals),
      indices: Array.from(m.indices) });
  }
  worker.terminate();
  return { ready, meshes };
}"""


def worker_meshes(page, volume: Volume, isovalues):
    return page.evaluate(WORKER_SCRIPT, [volume.values.ravel().tolist(), list(volume.shape_xyz),
                                         list(volume.spacing), list(volume.origin), isovalues])


@pytest.mark.browser
@needs_chromium
def test_worker_in_chromium_extracts_with_wasm_and_gives_the_js_mesh(tmp_path):
    v = volumes()["torus"]
    with chromium_page() as page:
        got = worker_meshes(page, v, [0.0, 2.0])
        # Where the .wasm cannot be fetched, the worker says so and serves the same mesh with mc.js.
        page.route("**/mc.wasm", lambda route: route.fulfill(status=404, body="gone"))
        blocked = worker_meshes(page, v, [0.0])
    expected = run_both(v, [0.0, 2.0], tmp_path)["js"]
    assert got["ready"]["engine"] == "wasm", got["ready"]
    for m, e in zip(got["meshes"], expected):
        assert (m["type"], m["engine"]) == ("mesh", "wasm")
        np.testing.assert_array_equal(np.reshape(m["indices"], (-1, 3)), e.faces)
        np.testing.assert_array_equal(np.reshape(m["positions"], (-1, 3)), e.positions)
        np.testing.assert_array_equal(np.reshape(m["normals"], (-1, 3)), e.normals)
    assert blocked["ready"]["engine"] == "js" and "wasm" in blocked["ready"]["engineNote"], blocked["ready"]
    assert blocked["meshes"][0]["engine"] == "js"
    assert blocked["meshes"][0]["indices"] == got["meshes"][0]["indices"]


@pytest.mark.browser
@needs_chromium
def test_mesh_pool_passes_its_workers_engine_through():
    v = volumes()["torus"]
    with chromium_page() as page:
        (got,) = pool_runs(page, v, 0.0, [None])["runs"]
        page.route("**/mc.wasm", lambda route: route.fulfill(status=404, body="gone"))
        (blocked,) = pool_runs(page, v, 0.0, [None])["runs"]
    assert got["ready"]["workers"] == 2, f"the torus should be split over 2 slabs: {got['ready']}"
    assert got["ready"]["engine"] == "wasm" and got["ready"].get("engineNote") is None, got["ready"]
    assert (got["type"], got["engine"], len(got["triangles"])) == ("mesh", "wasm", 2)
    assert blocked["ready"]["engine"] == "js" and "wasm" in blocked["ready"]["engineNote"], blocked["ready"]
    assert blocked["engine"] == "js"
    assert blocked["indices"] == got["indices"], "the pool's js and wasm meshes differ"
