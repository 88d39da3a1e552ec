"""Who gets in and what they can reach: the token on every route of the schema and every static
file, ids and names that stay inside the data folder, stalled clients dropped, the upload limit
enforced while the body streams."""
from __future__ import annotations

import select
import socket
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from illumgrid.service.records import UnknownJobError
from illumgrid.service.store import Store
from tests.kit.support import TINY_SETTINGS, sphere_values
from tests.kit.servers import REPO_ROOT
from tests.kit.support import submit

TOKEN = "s3cret-token"
ID = "AAAAAAAAAAAAAAAA"


def routes_of(spec: dict) -> list[tuple[str, str]]:
    """(METHOD, path) of every operation in an OpenAPI document, path parameters filled in."""
    out = []
    for path, ops in spec["paths"].items():
        for method in ops:
            if method in ("get", "post", "put", "patch", "delete", "head", "options"):
                out.append((method.upper(), path.replace("{job_id}", ID)))
    return out


def test_token_refuses_every_route_of_the_schema_and_every_static_file(server_factory):
    s = server_factory(token=TOKEN, workers=0)
    with s.client() as c:
        spec = c.get("/openapi.json").json()
        job_id = submit(c, sphere_values(10), TINY_SETTINGS)["id"]
    routes = routes_of(spec) + [(m, p.replace(ID, job_id)) for m, p in routes_of(spec)]
    statics = [f"/web/{p.relative_to(REPO_ROOT / 'web').as_posix()}"
               for p in (REPO_ROOT / "web").rglob("*") if p.is_file()]
    assert len(routes) >= 16 and statics, (routes, statics)
    extra = [("GET", "/openapi.json"), ("GET", "/docs"), ("GET", "/redoc"), ("GET", "/favicon.ico"),
             ("GET", "/no/such/route"), ("HEAD", "/jobs"), ("OPTIONS", "/jobs")]
    for token in (None, "wrong", TOKEN + "x", TOKEN[:-1]):
        with s.client(token=token) as c:
            for method, path in routes + extra + [("GET", p) for p in statics]:
                r = c.request(method, path)
                assert r.status_code == 401, f"{method} {path} with token {token!r}: {r.status_code}"
                assert job_id not in r.text
    with s.client(token=None) as c:  # the token in the wrong place or case
        assert c.get("/jobs", headers={"authorization": f"bearer{TOKEN}"}).status_code == 401
        assert c.get("/jobs", headers={"authorization": TOKEN}).status_code == 401
        assert c.get("/jobs", headers={"x-token": TOKEN}).status_code == 401
    with s.client() as c:
        assert c.get(f"/jobs/{job_id}").status_code == 200
        assert c.get(statics[0]).status_code == 200


@settings(max_examples=300, deadline=None)
@given(st.text(min_size=0, max_size=40))
def test_no_job_id_names_a_folder_outside_the_jobs_folder(tmp_path_factory, text):
    store = _store(tmp_path_factory)
    try:
        root = store.files(text).root
    except UnknownJobError:
        return
    assert root.parent == store.data_dir / "jobs" and root.name == text
    assert root.resolve().parent == (store.data_dir / "jobs").resolve()


_STORES: dict = {}


def _store(factory) -> Store:
    if "s" not in _STORES:
        _STORES["s"] = Store(factory.mktemp("ids"))
    return _STORES["s"]


TRAVERSALS = ["/jobs/..%2F..%2Fillumgrid.db", "/jobs/%2e%2e%2f%2e%2e%2fillumgrid.db/log",
              "/jobs/....//....//illumgrid.db", "/web/../illumgrid.db", "/web/..%2f..%2fpyproject.toml",
              "/web/%2e%2e/%2e%2e/pyproject.toml", "/web/..%5c..%5cpyproject.toml",
              "/web//etc/passwd", "/web/%2fetc%2fpasswd", "/view/..%2F..%2Fillumgrid.db",
              "/jobs/AAAAAAAAAAAAAAA%00/grid.exr", "/jobs/AAAAAAAAAAAAAAAA/../../illumgrid.db"]


@pytest.mark.parametrize("path", TRAVERSALS)
def test_paths_never_reach_outside_the_routes(shared_server, path):
    with shared_server.client() as c:
        r = c.get(path)
    assert r.status_code in (400, 404), f"{path}: {r.status_code}"
    assert b"SQLite format" not in r.content and b"root:" not in r.content
    assert b"[project]" not in r.content


def raw_connection(url: str) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=10)
    return sock


def read_until_closed(sock: socket.socket, limit_s: float) -> tuple[bytes, float]:
    """What the server sends until it closes the connection, and after how many seconds."""
    t0, got = time.monotonic(), b""
    sock.settimeout(limit_s)
    try:
        while chunk := sock.recv(65536):
            got += chunk
    except TimeoutError:
        pytest.fail(f"the server kept a stalled connection open for {limit_s} s; got {got[:200]!r}")
    except ConnectionResetError:
        pass
    return got, time.monotonic() - t0


MULTIPART_HEAD = (b"POST /jobs HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=bb\r\n"
                  b"Content-Length: 1000000\r\n\r\n--bb\r\nContent-Disposition: form-data; name=\"file\";"
                  b" filename=\"v.npy\"\r\n\r\n")


def test_upload_that_stalls_is_cut_off_with_408_and_the_connection_closed(server_factory):
    s = server_factory(workers=0, upload_idle_timeout_s=1.0)
    sock = raw_connection(s.url)
    sock.sendall(MULTIPART_HEAD + b"\x93NUMPY")  # a few bytes of the file, then nothing
    got, seconds = read_until_closed(sock, 10)
    sock.close()
    assert got.startswith(b"HTTP/1.1 408"), got[:200]
    assert b"no data for 1 s" in got and 0.8 < seconds < 5, (got[-200:], seconds)
    assert not list((s.data_dir / "incoming").iterdir()), "the stalled upload left its part file"
    with s.client() as c:
        assert c.get("/healthz").status_code == 200


def test_upload_that_trickles_past_the_total_time_is_cut_off(server_factory):
    s = server_factory(workers=0, upload_idle_timeout_s=1.0, upload_timeout_s=2.0)
    sock = raw_connection(s.url)
    sock.sendall(MULTIPART_HEAD)
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < 6:  # a byte every half second: never idle for 1 s
            sock.sendall(b"x")
            time.sleep(0.5)
    except (BrokenPipeError, ConnectionResetError):
        pass
    got, _ = read_until_closed(sock, 10)
    sock.close()
    assert time.monotonic() - t0 < 6, "the trickling upload was not cut off"
    assert got.startswith(b"HTTP/1.1 408") and b"over 2 s" in got, got[:300]


@pytest.mark.parametrize("sent", [b"", b"GET /jobs HT", b"POST /jobs HTTP/1.1\r\nHost: x\r\n"],
                         ids=["nothing", "part-of-the-request-line", "part-of-the-headers"])
def test_connection_whose_request_head_stalls_is_dropped(server_factory, sent):
    s = server_factory(workers=0, header_timeout_s=1.0)
    sock = raw_connection(s.url)
    sock.sendall(sent)
    got, seconds = read_until_closed(sock, 10)
    sock.close()
    assert 0.8 < seconds < 5 and got == b"", (got, seconds)
    with s.client() as c:  # a prompt client on a kept-alive connection is not hurt
        for _ in range(3):
            assert c.get("/healthz").status_code == 200
            time.sleep(0.5)


def test_upload_limit_is_enforced_while_streaming_an_endless_body(server_factory):
    limit = 1 << 20
    s = server_factory(workers=0, max_upload_bytes=limit)
    sock = raw_connection(s.url)
    sock.sendall(b"POST /jobs HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=bb\r\n"
                 b"Transfer-Encoding: chunked\r\n\r\n")
    part = (b"--bb\r\nContent-Disposition: form-data; name=\"file\"; filename=\"v.raw\"\r\n\r\n")
    sock.sendall(b"%x\r\n%s\r\n" % (len(part), part))
    chunk = bytes(1 << 16)
    frame = b"%x\r\n%s\r\n" % (len(chunk), chunk)
    sent, got = 0, b""
    sock.settimeout(5)
    while sent < 200 * limit:  # the body never ends on its own
        if select.select([sock], [], [], 0)[0]:
            break
        try:
            sock.sendall(frame)
        except (TimeoutError, BrokenPipeError, ConnectionResetError):
            break
        sent += len(chunk)
    try:
        got = sock.recv(65536)
    except (TimeoutError, ConnectionResetError):
        pass
    sock.close()
    assert got.startswith(b"HTTP/1.1 413"), got[:200]
    assert sent < 100 * limit, f"the server read {sent} bytes of an endless body before refusing it"
    assert not list((s.data_dir / "incoming").iterdir())
