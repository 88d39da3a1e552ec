"""web/mc/mc.js, the viewer's marching cubes: geometry against scikit-image, closure, orientation, frames.

Volumes are written with numpy, extracted by node running tests/js/mc_cli.mjs, and read back.
The worker (web/mc/worker.js) is also driven once in a real headless Chromium.
"""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from illumgrid.worker.volume import Volume
from tests.kit.mc import (REPO, CLI, NODE, CHROMIUM, Mesh, run_node, read_meshes, area_and_volume, skimage_mesh, world_grid, SPACING, ORIGIN, SHAPE, centre, sphere, exact_sample_near, volumes, isovalues_for, chromium_page, pool_runs)


pytestmark = pytest.mark.skipif(not Path(NODE).exists(), reason="node is not installed")


def run_mc(volume: Volume, isovalues, tmp: Path, slab=None) -> list[Mesh]:
    """Extract every isovalue of `volume` with web/mc/mc.js (one node process, buffers reused)."""
    summary = run_node(CLI, volume, isovalues, tmp, slab)
    return read_meshes(summary, [tmp / f"mesh_{n}" for n in range(len(summary))])


def edge_uses(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges (e, 2) and how many triangles use each."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0, return_counts=True)


# ------------------------------------------------------------------------------- the volumes


CASES = [(name, n) for name in ("sphere", "torus", "folded") for n in range(5)]


@pytest.fixture(scope="module")
def extracted(tmp_path_factory) -> dict[str, list[Mesh]]:
    tmp = tmp_path_factory.mktemp("mc")
    return {name: run_mc(v, isovalues_for(name), tmp / name) for name, v in volumes().items()}


# ------------------------------------------------------------------------------- geometry vs skimage


@pytest.mark.parametrize("name, n", CASES)
def test_area_and_enclosed_volume_match_skimage_within_half_percent(extracted, name, n):
    volume, c = volumes()[name], isovalues_for(name)[n]
    mesh = extracted[name][n]
    area, enclosed = area_and_volume(mesh.positions, mesh.faces)
    for method in ("lewiner", "lorensen"):
        sk_area, sk_enclosed = area_and_volume(*skimage_mesh(volume, c, method))
        assert abs(area / sk_area - 1) < 0.005, f"{name} c={c}: area {area:.2f} vs skimage {method} {sk_area:.2f}"
        assert abs(enclosed / abs(sk_enclosed) - 1) < 0.005, \
            f"{name} c={c}: enclosed volume {enclosed:.2f} vs skimage {method} {abs(sk_enclosed):.2f}"


@pytest.mark.parametrize("name, n", CASES)
def test_counts_equal_classic_skimage_and_near_lewiner(extracted, name, n):
    volume, c = volumes()[name], isovalues_for(name)[n]
    mesh = extracted[name][n]
    classic_v, classic_f = skimage_mesh(volume, c, "lorensen")
    lewiner_v, lewiner_f = skimage_mesh(volume, c, "lewiner")
    # Same table topology as skimage's classic cases; Lewiner resolves ambiguous cells otherwise.
    assert (len(mesh.positions), len(mesh.faces)) == (len(classic_v), len(classic_f)), \
        f"{name} c={c}: {len(mesh.positions)} vertices / {len(mesh.faces)} triangles, " \
        f"classic skimage {len(classic_v)} / {len(classic_f)}"
    assert abs(len(mesh.faces) - len(lewiner_f)) <= max(10, 0.002 * len(lewiner_f))
    assert abs(len(mesh.positions) - len(lewiner_v)) <= max(5, 0.002 * len(lewiner_v))


# ------------------------------------------------------------------------------- closure, orientation, frames


@pytest.mark.parametrize("name, n", CASES)
def test_mesh_is_closed_every_edge_shared_by_two_triangles(extracted, name, n):
    mesh = extracted[name][n]
    edges, uses = edge_uses(mesh.faces)
    assert len(mesh.faces) > 100
    assert np.all(uses == 2), f"{name}: {np.sum(uses != 2)} edges not shared by exactly 2 triangles"
    # Consistent winding: every directed edge appears once, its reverse once.
    directed = np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]], mesh.faces[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed), f"{name}: a directed edge is used twice"


@pytest.mark.parametrize("name, n", CASES)
def test_winding_is_outward_and_normals_follow_minus_gradient(extracted, name, n):
    volume = volumes()[name]
    mesh = extracted[name][n]
    _, enclosed = area_and_volume(mesh.positions, mesh.faces)
    assert enclosed > 0, f"{name}: enclosed volume {enclosed} <= 0, faces wind inward"
    assert np.all(np.isfinite(mesh.normals))
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1, atol=1e-5)
    # Face normals (from the winding) agree with the smooth vertex normals.
    p = mesh.positions.astype(np.float64)
    face_n = np.cross(p[mesh.faces[:, 1]] - p[mesh.faces[:, 0]], p[mesh.faces[:, 2]] - p[mesh.faces[:, 0]])
    nonzero = np.linalg.norm(face_n, axis=1) > 1e-9
    agree = np.einsum("ij,ij->i", face_n, mesh.normals[mesh.faces].sum(1))[nonzero] > 0
    assert agree.mean() > 0.995, f"{name}: only {agree.mean():.3%} of faces agree with their vertex normals"
    # Normals point along -grad f, estimated by differences of the trilinear field in world units.
    h = 0.05 * min(volume.spacing)
    grad = np.stack([(volume.sample_trilinear(p + h * e) - volume.sample_trilinear(p - h * e)) / (2 * h)
                     for e in np.eye(3)], axis=1)
    g = np.linalg.norm(grad, axis=1)
    ok = g > 1e-3
    cos = -np.einsum("ij,ij->i", grad[ok], mesh.normals[ok]) / g[ok]
    assert np.median(cos) > 0.98 and (cos > 0).mean() > 0.99, \
        f"{name}: normals vs -grad f: median cos {np.median(cos):.3f}, {(cos > 0).mean():.3%} positive"


@pytest.mark.parametrize("name, n", CASES)
def test_vertices_lie_on_the_level_set_in_world_coordinates(extracted, name, n):
    volume, c = volumes()[name], isovalues_for(name)[n]
    mesh = extracted[name][n]
    lo, hi = volume.bounds()
    assert np.all(mesh.positions >= lo - 1e-4) and np.all(mesh.positions <= hi + 1e-4)
    # On a cut edge the trilinear field is linear: it equals c exactly at the vertex.
    f = volume.sample_trilinear(mesh.positions)
    np.testing.assert_allclose(f, c, atol=1e-4, err_msg=f"{name}: vertices are not on f = {c}")


@pytest.mark.parametrize("name", ["sphere", "torus"])
def test_edge_vertices_are_shared_not_duplicated(extracted, name):
    for mesh in extracted[name][:3]:  # isovalues no sample equals: no two vertices coincide
        unique = np.unique(np.round(mesh.positions, 5), axis=0)
        assert len(unique) == len(mesh.positions), f"{name}: {len(mesh.positions) - len(unique)} duplicated vertices"


def test_sphere_level_sets_have_the_analytic_area(tmp_path):
    # Independent of skimage: radius 15 - c, so area 4 pi r^2 (chords shrink it by well under 1 %).
    v = volumes()["sphere"]
    for c, mesh in zip((0.0, 1.0, 2.0), run_mc(v, [0.0, 1.0, 2.0], tmp_path)):
        area, enclosed = area_and_volume(mesh.positions, mesh.faces)
        r = 15 - c
        assert abs(area / (4 * np.pi * r * r) - 1) < 0.01
        assert abs(enclosed / (4 / 3 * np.pi * r ** 3) - 1) < 0.01


# ------------------------------------------------------------------------------- degenerate inputs


def test_isovalues_equal_to_plateau_samples_give_closed_finite_meshes(tmp_path):
    # Integer-valued data: whole shells of samples equal the isovalue, cut edges end on samples.
    z, y, x = world_grid(SHAPE, SPACING, ORIGIN)
    cx, cy, cz = centre()
    r = np.sqrt((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2)
    stepped = Volume(np.floor(15 - r).astype(np.float32), SPACING, ORIGIN)
    binary = Volume((r < 14).astype(np.float32), SPACING, ORIGIN)
    cases = [(stepped, [0.0, 1.0, 3.0]), (binary, [0.0, 0.5])]
    for k, (volume, isos) in enumerate(cases):
        for c, mesh in zip(isos, run_mc(volume, isos, tmp_path / str(k))):
            assert np.all(np.isfinite(mesh.positions)) and np.all(np.isfinite(mesh.normals))
            np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1, atol=1e-5)
            _, uses = edge_uses(mesh.faces)
            assert np.all(uses == 2), f"c={c}: {np.sum(uses != 2)} open edges on a plateau isovalue"
            area, enclosed = area_and_volume(mesh.positions, mesh.faces)
            sk_area, sk_enclosed = area_and_volume(*skimage_mesh(volume, c, "lorensen"))
            assert enclosed > 0
            # Coincident vertices make polygons far from planar: triangulations differ more here.
            assert abs(area / sk_area - 1) < 0.012 and abs(enclosed / abs(sk_enclosed) - 1) < 0.008, \
                f"c={c}: area {area:.1f} vs {sk_area:.1f}, volume {enclosed:.1f} vs {abs(sk_enclosed):.1f}"


def test_surface_cut_by_the_volume_border_matches_skimage(tmp_path):
    # A sphere bigger than the box: the far faces' edges (owned by no cell corner 0) carry vertices.
    v = sphere()
    big = Volume(v.values + 8, v.spacing, v.origin)  # radius 23 > half the box
    (mesh,) = run_mc(big, [0.0], tmp_path)
    area, _ = area_and_volume(mesh.positions, mesh.faces)
    sk_v, sk_f = skimage_mesh(big, 0.0, "lorensen")
    assert (len(mesh.positions), len(mesh.faces)) == (len(sk_v), len(sk_f))
    assert abs(area / area_and_volume(sk_v, sk_f)[0] - 1) < 1e-3
    _, uses = edge_uses(mesh.faces)
    open_edges = np.unique(np.sort(np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]],
                                                   mesh.faces[:, [2, 0]]]), axis=1), axis=0)[uses == 1]
    lo, hi = big.bounds()
    ends = mesh.positions[open_edges.ravel()]
    on_border = np.any(np.isclose(ends, lo, atol=1e-4) | np.isclose(ends, hi, atol=1e-4), axis=1)
    assert np.all(uses <= 2) and on_border.all(), "open edges must lie on the volume's border"


def test_rough_noise_with_many_ambiguous_faces_is_closed_and_manifold(tmp_path):
    # White noise: ambiguous faces everywhere; both cells on a face must split it the same way.
    rng = np.random.default_rng(11)
    values = rng.normal(size=(26, 27, 28)).astype(np.float32)
    values[[0, -1], :, :] = values[:, [0, -1], :] = values[:, :, [0, -1]] = -10  # keep off the border
    v = Volume(values)
    isos = [0.0, 0.7, exact_sample_near(v, 0.3)]
    for c, mesh in zip(isos, run_mc(v, isos, tmp_path)):
        _, uses = edge_uses(mesh.faces)
        assert np.all(uses == 2), f"c={c}: {np.sum(uses != 2)} edges not shared by exactly 2 triangles"
        sk_v, sk_f = skimage_mesh(v, c, "lorensen")
        assert (len(mesh.positions), len(mesh.faces)) == (len(sk_v), len(sk_f))
        assert area_and_volume(mesh.positions, mesh.faces)[1] > 0


def test_reused_buffers_give_the_same_mesh_as_a_fresh_extraction(tmp_path):
    v = volumes()["folded"]
    small, big, again = run_mc(v, [1.5, -0.5, 1.5], tmp_path)
    assert len(big.faces) > 2 * len(small.faces)
    np.testing.assert_array_equal(small.positions, again.positions)
    np.testing.assert_array_equal(small.faces, again.faces)


def test_z_slabs_together_give_the_whole_mesh(tmp_path):
    # Two workers' slabs: same triangles and area; only the seam plane's vertices repeat.
    v = volumes()["folded"]
    d = v.values.shape[0]
    (whole,) = run_mc(v, [0.5], tmp_path / "whole")
    (low,) = run_mc(v, [0.5], tmp_path / "low", slab=[0, 28])
    (high,) = run_mc(v, [0.5], tmp_path / "high", slab=[28, d - 1])
    assert len(low.faces) + len(high.faces) == len(whole.faces)
    both = np.concatenate([low.positions, high.positions])
    seam_z = v.origin[2] + 28 * v.spacing[2]
    on_seam = np.isclose(low.positions[:, 2], seam_z)
    assert len(both) == len(whole.positions) + on_seam.sum() and on_seam.sum() > 0
    np.testing.assert_array_equal(np.unique(both, axis=0), np.unique(whole.positions, axis=0))
    merged = np.concatenate([low.faces, high.faces + len(low.positions)])
    np.testing.assert_allclose(area_and_volume(both, merged), area_and_volume(whole.positions, whole.faces),
                               rtol=1e-9)


def test_buffers_reused_across_volumes_of_other_dims_give_fresh_results():
    # Same row length W, other plane size: cached per-dims tables must not leak between volumes.
    script = """
      import { buildIndex, extract } from './web/mc/mc.js';
      const ball = (W, H, D) => {
        const v = new Float32Array(W * H * D);
        for (let k = 0; k < D; k++) for (let j = 0; j < H; j++) for (let i = 0; i < W; i++)
          v[(k * H + j) * W + i] = 5 - Math.hypot(i - W / 2, j - H / 2, k - D / 2);
        return v;
      };
      const a = ball(20, 11, 13), b = ball(20, 17, 14);
      let mesh = extract(a, [20, 11, 13], [1, 1, 1], [0, 0, 0], 0.3, buildIndex(a, [20, 11, 13]));
      mesh = extract(b, [20, 17, 14], [1, 1, 1], [0, 0, 0], 0.3, buildIndex(b, [20, 17, 14]), mesh);
      const fresh = extract(b, [20, 17, 14], [1, 1, 1], [0, 0, 0], 0.3, buildIndex(b, [20, 17, 14]));
      console.log(JSON.stringify([Array.from(mesh.indices), Array.from(fresh.indices),
                                  Array.from(mesh.positions), Array.from(fresh.positions)]));
    """
    done = subprocess.run([NODE, "--input-type=module", "-e", script], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    reused, fresh, reused_p, fresh_p = json.loads(done.stdout)
    assert len(fresh) > 100 and reused == fresh and reused_p == fresh_p


def test_isovalue_outside_the_data_range_gives_an_empty_mesh(tmp_path):
    v = volumes()["sphere"]
    for mesh in run_mc(v, [float(v.values.max()), float(v.values.max()) + 1, float(v.values.min()) - 1], tmp_path):
        assert len(mesh.positions) == 0 and len(mesh.faces) == 0


def test_thin_volume_two_samples_deep(tmp_path):
    # D = 2: a single layer of cells, every cell on the far z face.
    rng = np.random.default_rng(2)
    values = gaussian_filter(rng.normal(size=(2, 30, 33)), (0, 3, 3)).astype(np.float32)
    v = Volume(values, (1.0, 2.0, 0.5), (1.0, 2.0, 3.0))
    (mesh,) = run_mc(v, [0.0], tmp_path)
    sk_v, sk_f = skimage_mesh(v, 0.0, "lorensen")
    assert (len(mesh.positions), len(mesh.faces)) == (len(sk_v), len(sk_f))
    assert abs(area_and_volume(mesh.positions, mesh.faces)[0] / area_and_volume(sk_v, sk_f)[0] - 1) < 1e-3


def test_mismatched_dims_and_non_finite_samples_raise_typed_errors():
    script = """
      import { buildIndex, extract, VolumeShapeError } from './web/mc/mc.js';
      const out = [];
      const tryIt = (f) => { try { f(); out.push('ok'); } catch (e) { out.push(e.name + ': ' + e.message); } };
      tryIt(() => buildIndex(new Float32Array(10), [2, 2, 2]));
      tryIt(() => buildIndex(new Float32Array(8), [2, 2, 2]));
      tryIt(() => buildIndex(new Float32Array(4), [1, 2, 2]));
      const idx = buildIndex(new Float32Array(27), [3, 3, 3]);
      tryIt(() => extract(new Float32Array(24), [2, 3, 4], [1, 1, 1], [0, 0, 0], 0, idx));
      tryIt(() => extract(new Float32Array(27), [3, 3, 3], [1, 0, 1], [0, 0, 0], 0, idx));
      tryIt(() => extract(new Float32Array(27), [3, 3, 3], [1, 1, 1], [0, 0, 0], 0, idx, undefined, [1, 2]));
      const holed = new Float32Array(27);
      holed[13] = NaN;
      holed[5] = -Infinity;
      tryIt(() => buildIndex(holed, [3, 3, 3]));
      console.log(JSON.stringify(out));
    """
    done = subprocess.run([NODE, "--input-type=module", "-e", script], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    *results, non_finite = json.loads(done.stdout)
    assert results[1] == "ok"
    for r in results[:1] + results[2:]:
        assert r.startswith("VolumeShapeError"), f"expected a VolumeShapeError, got {r!r}"
    assert "need 8 samples, volume has 10" in results[0]
    assert non_finite.startswith("VolumeValueError") and "2 non-finite samples" in non_finite, non_finite


# ------------------------------------------------------------------------------- the worker in Chromium


@pytest.mark.browser
@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is not installed")
def test_worker_protocol_in_headless_chromium(tmp_path):
    v = volumes()["torus"]
    with chromium_page() as page:
        got = page.evaluate("""async ([values, dims, spacing, origin]) => {
          const worker = new Worker('/mc/worker.js', { type: 'module' });
          const replies = [];
          const next = () => new Promise((resolve) => { worker.onmessage = (e) => resolve(e.data); });
          let reply = next();
          worker.postMessage({ type: 'extract', iso: 0, id: 0 });  // before any volume
          replies.push(await reply);
          const data = new Float32Array(values);
          reply = next();
          worker.postMessage({ type: 'volume', data, dims, spacing, origin }, [data.buffer]);
          replies.push(await reply);
          const transferred = data.byteLength === 0;
          const meshes = [];
          for (const [id, iso] of [[1, 0.0], [2, 2.0], [3, 0.0]]) {
            reply = next();
            worker.postMessage({ type: 'extract', iso, id });
            const m = await reply;
            meshes.push({ type: m.type, id: m.id, iso: m.iso, ms: m.ms, vertexCount: m.vertexCount,
              triangleCount: m.triangleCount, kinds: [m.positions, m.normals, m.indices].map((a) => a.constructor.name),
              lengths: [m.positions.length, m.normals.length, m.indices.length],
              positions: Array.from(m.positions), indices: Array.from(m.indices) });
          }
          worker.terminate();
          return { replies, transferred, meshes };
        }""", [v.values.ravel().tolist(), list(v.shape_xyz), list(v.spacing), list(v.origin)])
    error, ready = got["replies"]
    assert error["type"] == "error" and error["id"] == 0 and "volume" in error["message"]
    assert ready["type"] == "ready" and ready["indexMs"] >= 0 and ready["dims"] == list(v.shape_xyz)
    np.testing.assert_allclose(ready["range"], [v.values.min(), v.values.max()])
    assert got["transferred"], "the volume's buffer should be transferred to the worker"
    first, second, third = got["meshes"]
    expected = run_mc(v, [0.0, 2.0], tmp_path)
    for m, e, iso, id_ in ((first, expected[0], 0.0, 1), (second, expected[1], 2.0, 2)):
        assert (m["type"], m["id"], m["iso"]) == ("mesh", id_, iso)
        assert m["kinds"] == ["Float32Array", "Float32Array", "Uint32Array"] and m["ms"] >= 0
        assert m["lengths"] == [3 * m["vertexCount"], 3 * m["vertexCount"], 3 * m["triangleCount"]]
        assert (m["vertexCount"], m["triangleCount"]) == (len(e.positions), len(e.faces))
        np.testing.assert_allclose(np.reshape(m["positions"], (-1, 3)), e.positions, rtol=1e-6, atol=1e-5)
        np.testing.assert_array_equal(np.reshape(m["indices"], (-1, 3)), e.faces)
    # The third reply repeats the first: the worker's reused buffers left nothing behind.
    assert third["positions"] == first["positions"] and third["indices"] == first["indices"]


POOL_SCRIPT = """async ([values, dims, spacing, origin, isovalues, workers]) => {
  const { MeshPool } = await import('/mc/pool.js');
  // Replies in arrival order, through addEventListener on the pool and onmessage on the worker.
  const collect = (target, count, useListener) => new Promise((resolve) => {
    const got = [];
    const take = (e) => {
      got.push(e.data);
      if (got.length < count) return;
      if (useListener) target.removeEventListener('message', take); else target.onmessage = null;
      resolve(got);
    };
    if (useListener) target.addEventListener('message', take); else target.onmessage = take;
  });
  const single = new Worker('/mc/worker.js', { type: 'module' });
  const pool = new MeshPool('/mc/worker.js', { workers });
  const early = collect(pool, 1, true);
  pool.postMessage({ type: 'extract', iso: 0, id: 'early' });  // before any volume
  const before = await early;
  const fromPool = collect(pool, 1 + isovalues.length, false);
  const fromSingle = collect(single, 1 + isovalues.length, false);
  const data = new Float32Array(values);
  pool.postMessage({ type: 'volume', data, dims, spacing, origin });
  single.postMessage({ type: 'volume', data: data.slice(), dims, spacing, origin });
  isovalues.forEach((iso, id) => {  // posted at once: answered in order
    pool.postMessage({ type: 'extract', iso, id });
    single.postMessage({ type: 'extract', iso, id });
  });
  const flat = (m) => m.type !== 'mesh' ? m : { type: m.type, id: m.id, iso: m.iso, ms: m.ms, workerMs: m.workerMs,
    vertexCount: m.vertexCount, triangleCount: m.triangleCount, positions: Array.from(m.positions),
    normals: Array.from(m.normals), indices: Array.from(m.indices) };
  const result = { before, pool: (await fromPool).map(flat), single: (await fromSingle).map(flat), size: pool.size };
  pool.terminate();
  single.terminate();
  return result;
}"""


@pytest.mark.browser
@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is not installed")
def test_mesh_pool_merges_slabs_into_the_single_workers_surface():
    # Three slabs (two seams) of the folded volume: same triangles, area and enclosed volume as
    # one worker; only the seams' vertices repeat, with the same normals.
    v = volumes()["folded"]
    isos = [0.5, -0.5, 1.5]
    with chromium_page() as page:
        got = page.evaluate(POOL_SCRIPT, [v.values.ravel().tolist(), list(v.shape_xyz), list(v.spacing),
                                          list(v.origin), isos, 3])
    (early,) = got["before"]
    assert early["type"] == "error" and early["id"] == "early" and "volume" in early["message"]
    ready, *meshes = got["pool"]
    single_ready, *singles = got["single"]
    assert ready["type"] == "ready" and ready["workers"] == 3 and ready["dims"] == list(v.shape_xyz)
    assert ready["range"] == single_ready["range"]
    for iso, m, s in zip(isos, meshes, singles):
        assert (m["type"], m["iso"]) == ("mesh", iso) and len(m["workerMs"]) == 3 and m["ms"] >= 0
        assert m["triangleCount"] == s["triangleCount"] > 1000
        pos = np.reshape(m["positions"], (-1, 3))
        faces = np.reshape(m["indices"], (-1, 3)).astype(np.int64)
        single_pos = np.reshape(s["positions"], (-1, 3))
        single_faces = np.reshape(s["indices"], (-1, 3)).astype(np.int64)
        assert faces.max() < len(pos) == m["vertexCount"]
        np.testing.assert_allclose(area_and_volume(pos, faces), area_and_volume(single_pos, single_faces),
                                   rtol=1e-6, err_msg=f"c={iso}: merged area/volume differ from one worker's")
        # The same vertex set: the extra ones are repeats on the two seam planes.
        extra = m["vertexCount"] - s["vertexCount"]
        assert extra > 0
        key = lambda p, n: {tuple(r) for r in np.round(np.hstack([p, n]), 4)}  # noqa: E731
        normals = np.reshape(m["normals"], (-1, 3))
        assert key(pos, normals) == key(single_pos, np.reshape(s["normals"], (-1, 3)))
        # Triangles wind the same way: each slab's faces, mapped to the single mesh's vertices.
        _, uses = edge_uses(faces)
        assert np.all(uses <= 2)


def test_z_slabs_of_the_pool_start_on_brick_layers_and_cover_the_volume():
    script = """
      import { zSlabs } from './web/mc/pool.js';
      console.log(JSON.stringify([[57, 2], [57, 3], [256, 8], [20, 4], [3, 2], [129, 16]].map(([d, n]) => zSlabs(d, n))));
    """
    done = subprocess.run([NODE, "--input-type=module", "-e", script], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    for (d, n), slabs in zip([[57, 2], [57, 3], [256, 8], [20, 4], [3, 2], [129, 16]], json.loads(done.stdout)):
        assert slabs[0][0] == 0 and slabs[-1][1] == d - 1, f"D={d}: {slabs} must cover [0, {d - 1}]"
        assert all(a[1] == b[0] for a, b in zip(slabs, slabs[1:])), f"D={d}: {slabs} leave gaps"
        assert all(k0 % 4 == 0 and k1 > k0 for k0, k1 in slabs) and 1 <= len(slabs) <= n
        assert len(slabs) == 1 or min(k1 - k0 for k0, k1 in slabs) >= 16


RECYCLE_SCRIPT = """async ([values, dims, spacing, origin, isovalues, workers]) => {
  const target = workers ? new (await import('/mc/pool.js')).MeshPool('/mc/worker.js', { workers })
    : new Worker('/mc/worker.js', { type: 'module' });
  const next = () => new Promise((resolve) => { target.onmessage = (e) => resolve(e.data); });
  const data = new Float32Array(values);
  let reply = next();
  target.postMessage({ type: 'volume', data, dims, spacing, origin });
  await reply;
  const flat = (q) => ({ vertexCount: q.vertexCount, triangleCount: q.triangleCount, positions: Array.from(q.positions),
    normals: Array.from(q.normals), indices: Array.from(q.indices), capacity: q.positions.buffer.byteLength / 4 });
  const out = [];
  for (const iso of isovalues) {
    reply = next();
    target.postMessage({ type: 'extract', iso, id: out.length });
    const m = await reply;
    const parts = m.parts ?? [m];
    const row = { iso, parts: parts.map(flat), whole: flat(m) };
    target.postMessage({ type: 'recycle', parts }, parts.flatMap((q) => [q.positions.buffer, q.normals.buffer, q.indices.buffer]));
    row.handedBack = parts.every((q) => q.positions.buffer.byteLength === 0 && q.indices.buffer.byteLength === 0);
    out.push(row);
  }
  target.terminate();
  return out;
}"""


@pytest.mark.browser
@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is not installed")
@pytest.mark.parametrize("workers", [0, 2])
def test_recycled_buffers_give_the_same_meshes_and_parts_merge_to_the_whole(workers):
    # The same isovalue before and after other, larger and smaller, meshes were written into the
    # buffers handed back: equal meshes. A pool's parts index their own vertices and, offset by
    # the vertices before them, are its merged mesh.
    v = volumes()["folded"]
    isos = [0.5, -0.5, 1.5, 0.5]
    with chromium_page() as page:
        rows = page.evaluate(RECYCLE_SCRIPT, [v.values.ravel().tolist(), list(v.shape_xyz), list(v.spacing),
                                              list(v.origin), isos, workers])
    for r in rows:
        assert r["handedBack"], "recycled buffers should be transferred back to the worker(s)"
        assert len(r["parts"]) == (workers or 1)
        w = r["whole"]
        assert w["triangleCount"] == sum(p["triangleCount"] for p in r["parts"]) > 500
        offset = 0
        merged = []
        for p in r["parts"]:
            faces = np.reshape(p["indices"], (-1, 3))
            assert faces.max() < p["vertexCount"] == len(p["positions"]) // 3 <= p["capacity"] // 3
            merged.append(faces + offset)
            offset += p["vertexCount"]
        np.testing.assert_array_equal(np.concatenate(merged), np.reshape(w["indices"], (-1, 3)))
        np.testing.assert_array_equal(np.concatenate([p["positions"] for p in r["parts"]]), w["positions"])
    first, last = rows[0], rows[-1]
    assert last["whole"]["positions"] == first["whole"]["positions"], "recycled buffers changed the mesh"
    assert last["whole"]["normals"] == first["whole"]["normals"]
    assert last["whole"]["indices"] == first["whole"]["indices"]


GPU_PARTS_SCRIPT = """async () => {
  const { GpuMesh } = await import('/draw/render.js');
  const canvas = document.createElement('canvas');
  canvas.width = canvas.height = 64;
  const gl = canvas.getContext('webgl2', { antialias: false, preserveDrawingBuffer: true });
  const shader = (type, src) => { const s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s); return s; };
  const prog = gl.createProgram();
  gl.attachShader(prog, shader(gl.VERTEX_SHADER, `#version 300 es
    layout(location = 0) in vec3 p; layout(location = 1) in vec3 n; out vec3 c;
    void main() { c = n * 0.5 + 0.5; gl_Position = vec4(p, 1.0); }`));
  gl.attachShader(prog, shader(gl.FRAGMENT_SHADER, `#version 300 es
    precision mediump float; in vec3 c; out vec4 o; void main() { o = vec4(c, 1.0); }`));
  gl.linkProgram(prog);
  gl.useProgram(prog);
  // A fan of triangles round the centre, each vertex's 'normal' a colour of its own.
  const fan = (k0, k1) => {
    const count = k1 - k0;
    const positions = new Float32Array(3 * (count + 2));
    const normals = new Float32Array(3 * (count + 2));
    const indices = new Uint32Array(3 * count);
    for (let q = 0; q <= count; q++) {
      const a = (2 * Math.PI * (k0 + q)) / 12;
      positions.set([0.9 * Math.cos(a), 0.9 * Math.sin(a), 0], 3 * q);
      normals.set([Math.cos(3 * a), Math.sin(2 * a), Math.cos(a)], 3 * q);
    }
    normals.set([0.2, -0.4, 0.6], 3 * (count + 1)); // the centre, last
    for (let q = 0; q < count; q++) indices.set([count + 1, q, q + 1], 3 * q);
    return { positions, normals, indices };
  };
  const mesh = new GpuMesh(gl);
  const image = (parts) => {
    mesh.setParts(parts);
    gl.clearColor(0, 0, 0, 1);
    gl.clear(gl.COLOR_BUFFER_BIT);
    mesh.draw();
    const px = new Uint8Array(64 * 64 * 4);
    gl.readPixels(0, 0, 64, 64, gl.RGBA, gl.UNSIGNED_BYTE, px);
    return Array.from(px);
  };
  const whole = image([fan(0, 12)]);
  const split = image([fan(0, 5), fan(5, 9), fan(9, 12)]);  // grows the buffers' use, then
  const half = image([fan(0, 6)]);                           // a smaller mesh in the same buffers
  const halfAlone = image([fan(0, 3), fan(3, 6)]);
  return { whole, split, half, halfAlone, error: gl.getError() };
}"""


@pytest.mark.browser
@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is not installed")
def test_gpu_mesh_draws_parts_as_the_one_mesh_they_make():
    with chromium_page() as page:
        got = page.evaluate(GPU_PARTS_SCRIPT)
    assert got["error"] == 0
    whole, split, half, half_alone = (np.reshape(got[k], (64, 64, 4)) for k in ("whole", "split", "half", "halfAlone"))
    covered = (whole[..., :3] > 0).any(axis=2).mean()
    assert 0.4 < covered < 0.8, f"the fan should cover about 2/3 of the canvas, covers {covered:.2f}"
    np.testing.assert_array_equal(split, whole, err_msg="three parts drew otherwise than the one mesh")
    np.testing.assert_array_equal(half_alone, half, err_msg="parts in reused buffers drew otherwise")
    assert (half[..., :3] > 0).any(axis=2).mean() < 0.6 * covered, "the half fan should cover half as much"


@pytest.mark.browser
@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is not installed")
def test_mesh_pool_cuts_the_slabs_it_is_given_and_refuses_unaligned_ones():
    v = volumes()["folded"]
    D = v.values.shape[0]
    with chromium_page() as page:
        got = pool_runs(page, v, 0.5, [None, [[0, 12], [12, D - 1]]], bad=[[0, 10], [10, D - 1]])
    even, given = got["runs"]
    assert even["ready"]["workers"] == given["ready"]["workers"] == 2
    assert sum(given["triangles"]) == sum(even["triangles"]) > 1000
    assert given["triangles"][0] < even["triangles"][0], \
        f"a slab of 12 layers should hold fewer triangles than half the volume: {got}"
    assert got["refused"] == "RangeError", "slabs starting off a brick layer should be refused"


CELL_TRIANGLES_SCRIPT = """async ([values, dims, spacing, origin, isovalues, slabs]) => {
  const { buildIndex, extract } = await import('/mc/mc.js');
  const wasm = await import('/mc/wasm.js');
  const { CellTriangles, GpuMesh, volumeTexture } = await import('/draw/render.js');
  const gl = document.createElement('canvas').getContext('webgl2');
  const data = new Float32Array(values);
  const volume = { data, dims, spacing, origin };
  const index = buildIndex(data, dims);
  const maker = new CellTriangles(gl, volume, volumeTexture(gl, volume));
  const mesh = new GpuMesh(gl);
  const WH = dims[0] * dims[1];
  return isovalues.map((iso) => {
    const full = extract(data, dims, spacing, origin, iso, index);
    // The cells of each z slab, as a pool's workers find them (own copies, counted from sampleBase 0).
    const parts = slabs.map(([k0, k1]) => {
      const c = wasm.extractCells(data, dims, iso, index, undefined, [k0, k1]);
      return { cells: c.cells.slice(), cases: c.cases.slice(), counts: Array.from(c.counts), triangleCount: c.triangleCount };
    });
    maker.fill(mesh, parts, iso);
    const gpu = mesh.readTriangleList();
    return { positions: Array.from(full.positions), normals: Array.from(full.normals), indices: Array.from(full.indices),
             gpuPositions: Array.from(gpu.positions), gpuNormals: Array.from(gpu.normals),
             triangles: parts.reduce((n, p) => n + p.triangleCount, 0), error: gl.getError() };
  });
}"""


@pytest.mark.browser
@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is not installed")
def test_the_gpu_makes_the_triangles_of_cut_cells_as_mc_js_makes_them():
    # cells.js's CellTriangles (the viewer's default): cut cells of two z slabs -> triangles by
    # transform feedback, read back; every one of mc.js's triangles, with its winding, vertices
    # and normals, and nothing else; also where the surface is cut by the volume's border.
    from scipy.spatial import cKDTree

    s = volumes()["sphere"]
    cases = {"folded": (volumes()["folded"], [0.5, -0.5]),
             "cut by the border": (Volume(s.values + 8, s.spacing, s.origin), [4.0])}
    with chromium_page() as page:
        for what, (v, isos) in cases.items():
            d = v.values.shape[0]
            got = page.evaluate(CELL_TRIANGLES_SCRIPT, [v.values.ravel().tolist(), list(v.shape_xyz), list(v.spacing),
                                                        list(v.origin), isos, [[0, 12], [12, d - 1]]])
            for c, r in zip(isos, got):
                assert r["error"] == 0, f"{what} c={c}: GL error {r['error']}"
                pos = np.reshape(r["positions"], (-1, 3))
                nrm = np.reshape(r["normals"], (-1, 3))
                faces = np.reshape(r["indices"], (-1, 3))
                cpu_tris, cpu_nrm = pos[faces], nrm[faces]              # (m, 3 corners, xyz)
                gpu_tris = np.reshape(r["gpuPositions"], (-1, 3, 3))
                gpu_nrm = np.reshape(r["gpuNormals"], (-1, 3, 3))
                assert len(gpu_tris) == len(cpu_tris) == r["triangles"] > 100, f"{what} c={c}: triangle counts"
                # Each GPU triangle is the CPU triangle of the same centroid, corner for corner.
                dist, match = cKDTree(cpu_tris.mean(axis=1)).query(gpu_tris.mean(axis=1))
                cell = max(v.spacing)
                assert dist.max() < 1e-5 * cell, f"{what} c={c}: a GPU triangle is not one of mc.js's"
                assert len(np.unique(match)) == len(match), f"{what} c={c}: GPU triangles repeat"
                np.testing.assert_allclose(gpu_tris, cpu_tris[match], rtol=0, atol=1e-5 * cell)
                cos = np.sum(gpu_nrm * cpu_nrm[match], axis=2)
                assert cos.min() > 1 - 1e-6, f"{what} c={c}: GPU normals differ (min cos {cos.min()})"
