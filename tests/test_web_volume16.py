"""The volume in its own 8 or 16 bits: the service's encodings, the engines on them, brick skipping,
the coarse level while sliding and the level that fits a small GPU, in node and in the real viewer.

The service is real (a uvicorn server); the page runs in headless Chromium (SwiftShader).
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from illumgrid.worker.volume import Volume
from tests.kit.mc import NODE, REPO, run_node
from tests.kit.support import TINY_SETTINGS, done, open_page, submit, wait_until

SCRIPT = REPO / "tests" / "js" / "volume16.mjs"


def ct_like(n: int = 36) -> np.ndarray:
    """(n, n, n) whole numbers in Hounsfield-like units: air -1000, a soft-tissue ball ~40 inside a
    skull shell ~1200, smoothed as a scanner would, then rounded (so u16 holds them exactly)."""
    k, j, i = np.mgrid[0:n, 0:n, 0:n].astype(np.float64)
    c = (n - 1) / 2
    r = np.sqrt(((i - c) / 1.0) ** 2 + ((j - c) / 0.9) ** 2 + ((k - c) / 1.1) ** 2) / (0.45 * n)
    hu = np.where(r < 0.8, 40.0, -1000.0)
    hu = np.where((r >= 0.8) & (r < 1.0), 1200.0, hu)
    return np.rint(gaussian_filter(hu, 1.2)).astype(np.float32)


def smooth_float(n: int = 30) -> np.ndarray:
    """A float volume with no whole numbers: the distance from an off-centre point, in voxels / 7."""
    k, j, i = np.mgrid[0:n, 0:n, 0:n].astype(np.float64)
    return (np.sqrt((i - 13.3) ** 2 + (j - 14.1) ** 2 + (k - 15.7) ** 2) / 7 + 0.01).astype(np.float32)


# ------------------------------------------------------------------------------- the service


@pytest.mark.parametrize("asked", ["auto", "u16", "u8"])
def test_volume_route_sends_small_samples_with_their_scale_and_offset(shared_server, asked):
    import httpx

    cases = {"ct": ct_like(20), "float": smooth_float(16), "bytes": np.rint(ct_like(20) / 20 + 60).astype(np.float32)}
    with shared_server.client() as c:
        for name, values in cases.items():
            settings = dict(TINY_SETTINGS, isovalues={"method": "uniform", "count": 2, "range": [
                float(np.percentile(values, 30)), float(np.percentile(values, 70))]})
            created = submit(c, values, settings)
            url = f"{created['links']['volume']}?encoding={asked}"
            r = c.get(url, headers={"accept-encoding": "identity"})
            assert r.status_code == 200, r.text
            q = np.load(io.BytesIO(r.content))
            scale, offset = float(r.headers["x-volume-scale"]), float(r.headers["x-volume-offset"])
            exact = r.headers["x-volume-exact"] == "1"
            span = float(values.max() - values.min())
            want = {"auto": "u8" if name == "bytes" else "u16", "u16": "u16", "u8": "u8"}[asked]
            assert r.headers["x-volume-encoding"] == want and q.dtype == {"u8": np.uint8, "u16": np.uint16}[want], \
                f"{name}, {asked}: {r.headers['x-volume-encoding']} {q.dtype}"
            assert q.shape == values.shape
            back = offset + scale * q.astype(np.float64)
            if exact:
                assert name == "bytes" or (name == "ct" and want == "u16"), f"{name} {asked} claims exact"
                np.testing.assert_array_equal(back, values, err_msg=f"{name} {asked}: exact samples differ")
            else:
                assert name == "float" or want == "u8", f"{name} {asked} should be exact"
                assert np.abs(back - values).max() <= 0.5 * scale * 1.0001 and scale <= span / 255 * (1 + 1e-6), \
                    f"{name} {asked}: quantised beyond half a step"
            zipped = httpx.get(shared_server.url + url, headers={"accept-encoding": "gzip"})
            assert zipped.content == r.content and zipped.headers["content-encoding"] == "gzip"
            c.delete(f"/jobs/{created['id']}")


def test_unknown_volume_encoding_is_refused_with_a_json_422(shared_server):
    with shared_server.client() as c:
        created = submit(c, ct_like(12), dict(TINY_SETTINGS, isovalues={"method": "uniform", "count": 2,
                                                                        "range": [-500.0, 500.0]}))
        r = c.get(f"{created['links']['volume']}?encoding=f16")
        assert r.status_code == 422, r.text
        assert "encoding" in r.text, f"the message should name the parameter: {r.text}"
        assert np.load(io.BytesIO(c.get(created["links"]["volume"]).content)).dtype == np.float32
        c.delete(f"/jobs/{created['id']}")


# ------------------------------------------------------------------------------- the engines (node)


def engine_runs(tmp, volume: Volume, isovalues, stored: str, scale: float, offset: float, factor: int = 2):
    return run_node(SCRIPT, volume, isovalues, tmp, stored=stored, scale=scale, offset=offset, factor=factor)


def meshes_match(a: dict, b: dict, atol: float, what: str) -> None:
    pa, pb = np.reshape(a["positions"], (-1, 3)), np.reshape(b["positions"], (-1, 3))
    assert len(pa) == len(pb) > 100 and a["indices"] == b["indices"], \
        f"{what}: {len(pa)} and {len(pb)} vertices, or other triangles"
    np.testing.assert_allclose(pa, pb, rtol=0, atol=atol, err_msg=f"{what}: positions")
    cos = np.sum(np.reshape(a["normals"], (-1, 3)) * np.reshape(b["normals"], (-1, 3)), axis=1)
    assert cos.min() > 1 - 1e-5, f"{what}: normals differ (min cos {cos.min()})"


@pytest.mark.skipif(not Path(NODE).exists(), reason="node is not installed")
def test_16_and_8_bit_samples_give_the_float32_mesh_and_skipped_bricks_change_nothing(tmp_path):
    spacing, origin = (0.8, 1.0, 1.2), (-3.0, 2.0, 0.5)
    ct = Volume(ct_like(), spacing, origin)
    lo = float(ct.values.min())
    got = engine_runs(tmp_path / "ct", ct, [-400.5, 300.0, 800.25], "u16", 1.0, lo)
    small = Volume(np.rint(ct_like() / 20 + 60).astype(np.float32), spacing, origin)
    got8 = engine_runs(tmp_path / "u8", small, [30.5, 100.0], "u8", 1.0, float(small.values.min()))
    for engine in ("js", "wasm"):
        for name, runs in (("u16", got), ("u8", got8)):
            for n, r in enumerate(runs[engine]):
                # Exact samples: the same vertices and triangles; only the isovalue's shift by the
                # offset (in double) may move a position by a rounding.
                meshes_match(r["stored"], r["f32"], 1e-5, f"{engine} {name} isovalue {n}")
                assert r["noSkip"] == r["f32"], f"{engine} {name} isovalue {n}: skipping bricks changed the mesh"
                assert r["cutBricks"] < 0.75 * r["bricks"], f"{engine} {name} isovalue {n}: few bricks skipped"


@pytest.mark.skipif(not Path(NODE).exists(), reason="node is not installed")
def test_quantised_floats_put_vertices_within_half_a_step_of_the_level_set(tmp_path):
    # Quantised to 16 bits, a sample moves by at most half a step (scale / 2): each vertex of the
    # stored samples' mesh lies where the float volume, linear along its edge, is within that of
    # the isovalue; the triangles are the same.
    from scipy.ndimage import map_coordinates

    v = Volume(smooth_float(), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    lo, hi = float(v.values.min()), float(v.values.max())
    scale = (hi - lo) / 65535
    got = engine_runs(tmp_path, v, [1.0, 1.7], "u16", scale, lo)
    for engine in ("js", "wasm"):
        for n, c in enumerate([1.0, 1.7]):
            r = got[engine][n]
            assert r["stored"]["indices"] == r["f32"]["indices"], f"{engine} c={c}: other triangles"
            p = np.reshape(r["stored"]["positions"], (-1, 3))
            f = map_coordinates(v.values.astype(np.float64), p[:, ::-1].T, order=1)
            assert np.abs(f - c).max() <= 0.5 * scale * 1.01 + 1e-6, \
                f"{engine} c={c}: a vertex is {np.abs(f - c).max() / scale:.2f} steps off the level set"


@pytest.mark.skipif(not Path(NODE).exists(), reason="node is not installed")
def test_coarse_level_surface_lies_on_the_full_resolution_one(tmp_path):
    # The distance field's level sets are spheres (cut by the volume's border): the coarse level's
    # (factor f = 2, and 4) vertices lie on the same sphere within a quarter of the coarse cell
    # (f voxels; the tent's smoothing pulls a curved surface in by ~f^2 / 8r), a tenth of it for
    # the median, with about 1/f^2 the triangles.
    v = Volume(smooth_float(40), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    lo, hi = float(v.values.min()), float(v.values.max())
    for factor in (2, 4):
        got = engine_runs(tmp_path / str(factor), v, [1.5, 2.2], "u16", (hi - lo) / 65535, lo, factor)
        assert got["coarseFrame"]["spacing"] == [factor] * 3 and got["coarseFrame"]["origin"] == [0, 0, 0]
        for n, c in enumerate([1.5, 2.2]):
            r = got["wasm"][n]
            p = np.reshape(r["coarse"]["positions"], (-1, 3))
            radius = np.sqrt(((p - [13.3, 14.1, 15.7]) ** 2).sum(axis=1)) / 7 + 0.01
            off = np.abs(radius - c) * 7  # fine voxels
            assert off.max() < 0.25 * factor and np.median(off) < 0.1 * factor, \
                f"f={factor} c={c}: coarse vertices off the sphere by {off.max():.3f} (median {np.median(off):.3f}) voxels"
            ratio = len(r["coarse"]["indices"]) / len(r["f32"]["indices"])
            assert 0.5 / factor ** 2 < ratio < 2 / factor ** 2, f"f={factor} c={c}: triangle ratio {ratio}"
            assert r["coarse"]["indices"] == got["js"][n]["coarse"]["indices"], "the engines' coarse meshes differ"


# ------------------------------------------------------------------------------- the page


@pytest.fixture(scope="module")
def ct_job(shared_server):
    """A baked CT-like job (whole numbers: sent as exact u16) and an isovalue inside its range."""
    values = ct_like(32)
    settings = {"isovalues": {"method": "uniform", "count": 3, "range": [-600.0, 900.0]},
                "transport": {"samples": 2, "max_bounces": 2}, "grid": {"resolution": 8},
                "wall_resolution": 2, "seed": 7}
    with shared_server.client() as c:
        job_id = submit(c, values, settings)["id"]
        wait_until(c, job_id, done)
    return job_id, [500.0]


def open_viewer(browser, server, job_id: str, query: str):
    page, errors = open_page(browser, f"{server.url}/view/{job_id}?frames=1&{query}", viewport=(240, 180))
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    return page, errors


def state(page) -> dict:
    return page.evaluate("window.illumgrid.state()")


@pytest.mark.browser
@pytest.mark.parametrize("vertices", ["cpu", "cells"])
def test_page_draws_the_same_surface_from_16_bits_as_from_float32(browser, shared_server, ct_job, vertices):
    # ?vertices=cells: the GPU makes the triangles from the R16UI texture (R32F for float32).
    job_id, isovalues = ct_job
    seen = {}
    for volume in ("f32", "auto"):
        page, errors = open_viewer(browser, shared_server, job_id, f"volume={volume}&vertices={vertices}&coarse=0")
        s = state(page)
        assert s["vertices"] == vertices and s["volume"]["encoding"] == ("u16" if volume == "auto" else "f32")
        assert s["volume"]["sampleBytes"] == (2 if volume == "auto" else 4) and s["volume"]["exact"]
        seen[volume] = []
        for c in isovalues:
            page.evaluate("(c) => window.illumgrid.setIsovalue(c)", c)
            page.evaluate("window.illumgrid.converged()")
            frame = page.evaluate("window.illumgrid.readFrame()")
            seen[volume].append((state(page)["triangles"], np.asarray(frame["rgb"], np.float64)))
        assert not errors, f"console errors ({volume}): {errors}"
        page.close()
    for (t32, rgb32), (t16, rgb16), c in zip(seen["f32"], seen["auto"], isovalues):
        assert t32 == t16 > 100, f"c={c}: {t32} triangles from float32, {t16} from 16 bits"
        assert np.abs(rgb16 - rgb32).max() <= 1e-4 * max(rgb32.max(), 1e-6), f"c={c}: the pictures differ"


SLIDE = """async ([a, b, steps]) => {
  // Move the slider by input events every 30 ms, as a hand would, and note what is shown.
  const slider = document.getElementById('isovalue');
  const seen = [];
  for (let s = 0; s <= steps; s++) {
    slider.value = String(a + (b - a) * s / steps);
    slider.dispatchEvent(new Event('input'));
    await new Promise((r) => setTimeout(r, 30));
    const st = window.illumgrid.state();
    seen.push([st.meshLevel, st.meshIsovalue, st.triangles]);
  }
  return seen;
}"""


@pytest.mark.browser
def test_coarse_level_is_shown_while_sliding_and_the_full_one_once_it_rests(browser, shared_server, ct_job):
    job_id, (b,) = ct_job
    a = -300.0
    page, errors = open_viewer(browser, shared_server, job_id, "coarse=2&vertices=cpu")
    s = state(page)
    assert s["coarseFactor"] == 2 and s["meshLevel"] == "full"
    seen = page.evaluate(SLIDE, [a, b, 40])
    coarse = [t for level, _, t in seen if level == "coarse"]
    assert len(coarse) >= 5, f"the coarse level should show while the slider moves: {seen}"
    end = page.evaluate("Number(document.getElementById('isovalue').value)")  # b on the slider's steps
    page.wait_for_function(f"window.illumgrid.state().meshLevel === 'full' && window.illumgrid.state().meshIsovalue === {end}",
                           timeout=20_000)
    page.evaluate("(c) => window.illumgrid.setIsovalue(c)", end)
    full_end = state(page)["triangles"]
    last_coarse = [t for level, c, t in seen if level == "coarse" and c == end]
    assert last_coarse and all(t < 0.5 * full_end for t in last_coarse), \
        f"coarse meshes of the last isovalue should be smaller than its full one: {last_coarse} vs {full_end}"
    assert not errors, f"console errors: {errors}"
    page.close()


@pytest.mark.browser
def test_volume_over_the_gpu_texture_limit_is_shown_coarser_with_a_note(browser, shared_server, ct_job):
    job_id, (a,) = ct_job
    page, errors = open_viewer(browser, shared_server, job_id, "max3d=16&coarse=0")
    s = state(page)
    assert s["volume"]["fitFactor"] == 2 and s["volume"]["dims"] == [16, 16, 16] and s["volume"]["loadedDims"] == [32, 32, 32]
    note = page.locator("#note").inner_text()
    assert "over this GPU's limits" in note and "1/2 resolution" in note and "16 x 16 x 16" in note, note
    page.evaluate("(c) => window.illumgrid.setIsovalue(c)", a)
    assert state(page)["triangles"] > 50, "the coarser level should still draw a surface"
    assert not errors, f"console errors: {errors}"
    page.close()
