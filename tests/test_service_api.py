"""The REST API over real HTTP: every bad input gets a 4xx naming the problem; the token guards all."""
from __future__ import annotations

import io
import json

import numpy as np
import pytest

from illumgrid.worker.bake import BakeSettings
from tests.kit.support import TINY_SETTINGS, npy_bytes, sphere_values

GOOD = npy_bytes(sphere_values(16))


def post(client, content: bytes, name: str = "v.npy", **fields):
    data = {k: (json.dumps(v) if isinstance(v, dict) else str(v)) for k, v in fields.items()}
    return client.post("/jobs", files={"file": (name, content)}, data=data)


def expect(r, status: int, *words: str):
    assert r.status_code == status, f"expected {status}, got {r.status_code}: {r.text}"
    detail = r.json()["detail"]
    assert isinstance(detail, str), f"detail should be one message: {detail!r}"
    for w in words:
        assert w.lower() in detail.lower(), f"{w!r} not named in {detail!r}"


BAD_UPLOADS = [
    pytest.param(b"hello", "notes.txt", {}, 415, ["unknown volume format"], id="unknown-format"),
    pytest.param(npy_bytes(np.zeros((8, 8), np.float32)), "v.npy", {}, 422, ["3"], id="not-3d"),
    pytest.param(npy_bytes(np.ones((1, 8, 8), np.float32)), "v.npy", {}, 422, [], id="too-small"),
    pytest.param(npy_bytes(np.where(sphere_values(8) > 3, np.nan, 1).astype(np.float32)), "v.npy",
                 {}, 422, ["nan"], id="nan"),
    pytest.param(npy_bytes(np.ones((8, 8, 8), np.float32)), "v.npy", {}, 422, ["constant"],
                 id="constant"),
    pytest.param(b"\0" * 100, "v.raw", {"shape": "8,8,8", "dtype": "float32"}, 422, ["100"],
                 id="raw-sizes-disagree"),
    pytest.param(b"\0" * 512, "v.raw", {}, 422, ["layout"], id="raw-without-shape"),
    pytest.param(b"\0" * 512, "v.raw", {"shape": "8,8"}, 422, ["shape"], id="raw-shape-not-3"),
    pytest.param(b"\0" * 512, "v.raw", {"shape": "8,8,8", "dtype": "complex64"}, 422, ["complex64"],
                 id="raw-bad-dtype"),
    pytest.param(b"\x93NUMPY garbage", "v.npy", {}, 422, ["npy"], id="corrupt-npy"),
    pytest.param(b"", "v.npy", {}, 422, ["empty"], id="empty-file"),
    pytest.param(GOOD, "v.npy", {"spacing": "1,0,1"}, 422, ["spacing"], id="zero-spacing"),
    pytest.param(GOOD, "v.npy", {"settings": {"transport": {"samples": 0}}}, 422,
                 ["transport.samples"], id="settings-bad-value"),
    pytest.param(GOOD, "v.npy", {"settings": {"grid": {"colour": 1}}}, 422, ["grid.colour"],
                 id="settings-unknown-field"),
    pytest.param(GOOD, "v.npy", {"settings": "{not json"}, 422, ["settings"], id="settings-not-json"),
    pytest.param(GOOD, "v.npy", {"priority": "high"}, 422, ["unknown field", "priority"], id="unknown-field"),
    pytest.param(b"\0" * 2048, "v.raw", {"shape": "8,8,8", "byte_order": "middle"}, 422, ["byte_order", "middle"],
                 id="raw-bad-byte-order"),
    pytest.param(GOOD, "v.npy", {"origin": "1,2"}, 422, ["origin"], id="origin-not-3"),
]


@pytest.mark.parametrize("content,name,fields,status,words", BAD_UPLOADS)
def test_bad_upload_gets_4xx_naming_the_problem(shared_server, content, name, fields, status, words):
    with shared_server.client() as c:
        expect(post(c, content, name, **fields), status, *words)
        assert c.get("/healthz").status_code == 200, "the server must keep serving"


def test_upload_file_name_never_becomes_a_path(shared_server, tmp_path):
    with shared_server.client() as c:
        r = post(c, GOOD, "../../../../tmp/evil.npy", settings=TINY_SETTINGS)
        assert r.status_code == 202, r.text
        job = c.get(r.json()["links"]["status"]).json()
        assert job["volume"]["filename"] == "evil.npy"
        c.delete(f"/jobs/{job['id']}")
    assert not list(shared_server.data_dir.rglob("evil*")), "the uploaded name must not be a file name"


def test_request_that_is_not_multipart_is_415(shared_server):
    with shared_server.client() as c:
        expect(c.post("/jobs", content=GOOD, headers={"content-type": "application/octet-stream"}),
               415, "multipart")


def test_multipart_without_file_part_is_422(shared_server):
    with shared_server.client() as c:
        expect(c.post("/jobs", data={"settings": "{}"}, files={"other": ("x", b"1")}), 422, "file")


@pytest.mark.parametrize("method,path", [
    ("GET", "/jobs/AAAAAAAAAAAAAAAA"), ("DELETE", "/jobs/AAAAAAAAAAAAAAAA"),
    ("GET", "/jobs/AAAAAAAAAAAAAAAA/log"), ("GET", "/jobs/AAAAAAAAAAAAAAAA/grid.exr"),
    ("GET", "/jobs/AAAAAAAAAAAAAAAA/volume"), ("GET", "/view/AAAAAAAAAAAAAAAA"),
    ("GET", "/jobs/x"), ("GET", "/jobs/AAAAAAAAAAAAAAA."),
])
def test_unknown_job_is_404(shared_server, method, path):
    with shared_server.client() as c:
        expect(c.request(method, path), 404, "unknown job")


def test_path_outside_the_routes_is_404(shared_server):
    with shared_server.client() as c:
        expect(c.get("/jobs/..%2F..%2Fetc%2Fpasswd"), 404)
        expect(c.get("/web/..%2F..%2Fservice%2Fapp.py"), 404)


def test_bad_query_is_422_with_one_message(shared_server):
    with shared_server.client() as c:
        expect(c.get("/jobs", params={"limit": 0}), 422, "limit")


def test_openapi_describes_the_routes(shared_server):
    with shared_server.client() as c:
        spec = c.get("/openapi.json").json()
    for path in ["/jobs", "/jobs/{job_id}", "/jobs/{job_id}/log", "/jobs/{job_id}/grid.exr",
                 "/jobs/{job_id}/volume", "/healthz", "/stats", "/view/{job_id}"]:
        assert path in spec["paths"], path
    assert "multipart/form-data" in spec["paths"]["/jobs"]["post"]["requestBody"]["content"]
    schemas = spec["components"]["schemas"]
    assert "Job" in schemas
    # A job's settings are the BakeSettings model, every field of it in the schema.
    assert schemas["Job"]["properties"]["settings"]["$ref"] == "#/components/schemas/BakeSettings"
    assert set(schemas["BakeSettings"]["properties"]) == set(BakeSettings.model_fields)


@pytest.mark.parametrize("name, content, fields", [
    ("v.raw", sphere_values(12).astype("<f4").tobytes(), {"shape": "12,12,12", "dtype": "float32"}),
    ("v.npy", npy_bytes(sphere_values(12)), {}),
])
def test_the_forms_spacing_and_origin_place_a_raw_volume_or_replace_a_files_own(shared_server, name, content, fields):
    with shared_server.client() as c:
        r = post(c, content, name, spacing="0.5,1,2", origin="-3,4,5.5", settings=json.dumps(TINY_SETTINGS), **fields)
        assert r.status_code == 202, r.text
        volume = c.get(f"/jobs/{r.json()['id']}").json()["volume"]
        c.delete(f"/jobs/{r.json()['id']}")
    assert volume["spacing"] == [0.5, 1.0, 2.0] and volume["origin"] == [-3.0, 4.0, 5.5], volume
    assert volume["shape_zyx"] == [12, 12, 12], volume


def test_a_jobs_settings_are_its_bake_settings_every_field(shared_server):
    with shared_server.client() as c:
        created = post(c, npy_bytes(sphere_values(12)), settings=json.dumps(TINY_SETTINGS)).json()
        got = c.get(f"/jobs/{created['id']}").json()["settings"]
        c.delete(f"/jobs/{created['id']}")
    assert got == BakeSettings.model_validate(TINY_SETTINGS).model_dump(mode="json"), got


def test_stats_reports_workers_and_queue(shared_server):
    with shared_server.client() as c:
        s = c.get("/stats").json()
    assert s["workers_configured"] == 2 and s["workers_alive"] == 2 and s["disk_bytes"] > 0


def test_stats_counts_every_queued_task(server_factory):
    """Without workers nothing is claimed: the queue holds each job's level sets and its assembly."""
    s = server_factory(workers=0)
    volume = npy_bytes(np.random.default_rng(0).random((12, 12, 12), np.float32))
    with s.client() as c:
        assert c.get("/stats").json()["queue_depth"] == 0
        totals = []
        for count in (3, 5):
            r = post(c, volume, settings={"isovalues": {"method": "uniform", "count": count}})
            assert r.status_code == 202, r.text
            totals.append(c.get(f"/jobs/{r.json()['id']}").json()["progress"]["levels_total"])
        stats = c.get("/stats").json()
    assert totals == [3, 5]
    assert stats["queue_depth"] == sum(totals) + 2, f"queue depth {stats['queue_depth']} for tasks {totals} + 2"
    assert stats["tasks_running"] == 0 and stats["workers_configured"] == 0
    assert stats["jobs_by_state"]["queued"] == 2


def chunked_multipart(content: bytes, boundary: str = "b0undary"):
    """A multipart body sent without Content-Length (chunked), so the limit must act mid-stream."""
    yield (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"v.npy\"\r\n"
           f"Content-Type: application/octet-stream\r\n\r\n").encode()
    for k in range(0, len(content), 65536):
        yield content[k:k + 65536]
    yield f"\r\n--{boundary}--\r\n".encode()


def test_upload_over_the_limit_is_413_while_streaming(server_factory):
    s = server_factory(max_upload_bytes=200_000, workers=0)
    big = npy_bytes(np.zeros((40, 40, 40), np.float32))  # 256 kB
    with s.client() as c:
        expect(post(c, big), 413, "limit")
        r = c.post("/jobs", content=chunked_multipart(big),
                   headers={"content-type": "multipart/form-data; boundary=b0undary"})
        expect(r, 413, "limit")
        assert c.get("/healthz").status_code == 200
    assert not list((s.data_dir / "incoming").iterdir()), "a refused upload leaves no file"


def test_token_guards_every_route(server_factory):
    s = server_factory(token="s3cret-token", workers=0)
    routes = [("GET", "/healthz"), ("GET", "/stats"), ("GET", "/jobs"), ("POST", "/jobs"),
              ("GET", "/jobs/AAAAAAAAAAAAAAAA"), ("DELETE", "/jobs/AAAAAAAAAAAAAAAA"),
              ("GET", "/jobs/AAAAAAAAAAAAAAAA/grid.exr"), ("GET", "/jobs/AAAAAAAAAAAAAAAA/volume"),
              ("GET", "/jobs/AAAAAAAAAAAAAAAA/log"), ("GET", "/view/AAAAAAAAAAAAAAAA"),
              ("GET", "/"), ("GET", "/web/index.html"), ("GET", "/openapi.json"), ("GET", "/docs")]
    for token in (None, "wrong"):
        with s.client(token=token) as c:
            for method, path in routes:
                r = c.request(method, path)
                assert r.status_code == 401, f"{method} {path} without the token: {r.status_code}"
    with s.client() as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/jobs").status_code == 200
    with s.client(token=None) as c:
        assert c.get("/jobs", params={"token": "s3cret-token"}).status_code == 200


def test_page_opened_with_token_query_lets_its_assets_load(server_factory):
    s = server_factory(token="s3cret/token+", workers=0)
    with s.client(token=None) as browser:
        assert browser.get("/web/page/viewer.js").status_code == 401
        page = browser.get("/", params={"token": "s3cret/token+"})
        assert page.status_code == 200 and "<html" in page.text.lower()
        assert "httponly" in page.headers["set-cookie"].lower()
        assert browser.get("/web/page/viewer.js").status_code == 200, "the cookie should admit the assets"
    with s.client(token=None) as other:
        other.cookies.set("illumgrid_token", "wrong")
        assert other.get("/web/page/viewer.js").status_code == 401


def write_formats(tmp_path, values_zyx: np.ndarray) -> dict[str, tuple]:
    """The same volume (spacing 0.5, 1, 2 along x, y, z) as each upload format: name -> (bytes, fields)."""
    import nibabel as nib
    import nrrd

    xyz = np.ascontiguousarray(values_zyx.transpose(2, 1, 0))
    nrrd_path, nii_path = tmp_path / "v.nrrd", tmp_path / "v.nii.gz"
    nrrd.write(str(nrrd_path), xyz, {"spacings": [0.5, 1.0, 2.0]})
    nib.save(nib.Nifti1Image(xyz, np.diag([0.5, 1.0, 2.0, 1.0])), str(nii_path))
    return {
        "v.nrrd": (nrrd_path.read_bytes(), {}),
        "v.nii.gz": (nii_path.read_bytes(), {}),
        "v.raw": (values_zyx.astype(">f4").tobytes(),
                  {"shape": "12,10,8", "dtype": "float32", "byte_order": "big", "spacing": "0.5,1,2"}),
        "v.npy": (npy_bytes(values_zyx), {"spacing": "0.5,1,2"}),
    }


def test_every_upload_format_gives_the_same_normalised_volume(shared_server, tmp_path):
    k, j, i = np.mgrid[0:8, 0:10, 0:12].astype(np.float32)
    values = np.sqrt((0.5 * (i - 5.5)) ** 2 + (j - 4.5) ** 2 + (2 * (k - 3.5)) ** 2).astype(np.float32)
    with shared_server.client() as c:
        for name, (content, fields) in write_formats(tmp_path, values).items():
            r = post(c, content, name, settings=TINY_SETTINGS, **fields)
            assert r.status_code == 202, f"{name}: {r.text}"
            job = c.get(r.json()["links"]["status"]).json()
            assert job["volume"]["shape_zyx"] == [8, 10, 12], name
            assert job["volume"]["spacing"] == [0.5, 1.0, 2.0], name
            got = np.load(io.BytesIO(c.get(r.json()["links"]["volume"]).content))
            np.testing.assert_allclose(got, values, rtol=1e-6, err_msg=name)
            c.delete(f"/jobs/{job['id']}")
