"""The page against the real service: what it reads of the API's JSON and headers is what the
service declares.

A server without workers holds two jobs: one done (its tasks computed by this test in the
worker's place, through the store and the workers' own task code) and one half done (two of five
level sets finished), so it stays running while the page shows it. The page runs with a recorder
that wraps every JSON body of a `/jobs` route (fetch, XMLHttpRequest) in a proxy noting each field
path it reads, and notes each response header it reads; driven through the start page (list,
upload, follow) and the viewer (a done job, a running one), every field read must be in that
route's answer in /openapi.json and every header among the route's declared ones. Header names
the page's code asks for are checked statically too, read or not on these paths. The page's
status must carry the count and the time left as `GET /jobs/{id}` reports them.
"""
from __future__ import annotations

import json
import math
import re

import httpx
import pytest

from illumgrid.service.store import Store
from illumgrid.service.tasks import compute_task, load_job
from tests.kit.servers import WEB, start_server
from tests.kit.support import npy_bytes, open_page, sphere_values

pytestmark = pytest.mark.browser

LEVELS = 5
FINISHED = 2
SETTINGS = {"isovalues": {"method": "uniform", "count": LEVELS, "range": [4.0, 9.0]},
            "transport": {"samples": 2}, "grid": {"resolution": 8}, "wall_resolution": 2}
DONE_SETTINGS = dict(SETTINGS, isovalues={"method": "uniform", "count": 2, "range": [4.0, 7.0]})
# What any HTTP response may carry and the page may read without the route declaring it.
STANDARD_HEADERS = {"content-length", "content-encoding", "content-type"}

# Injected before the page's scripts: `window.__apiReads` collects "METHOD ROUTE STATUS PATH" for
# every field path read of a /jobs route's JSON ("jobs[].progress.fraction") and
# "METHOD ROUTE STATUS header:NAME" for every header read of its response.
RECORDER = r"""(() => {
  const reads = new Set();
  window.__apiReads = reads;
  const route = (url) => {
    const path = new URL(url, location.href).pathname;
    return path.startsWith('/jobs') ? path.replace(/^\/jobs\/[^/]+/, '/jobs/{job_id}') : null;
  };
  const keyOf = (method, url, status) => { const r = route(url); return r ? `${method} ${r} ${status}` : null; };
  const wrap = (value, key, path) => {
    if (value === null || typeof value !== 'object') return value;
    return new Proxy(value, {
      get(target, prop, receiver) {
        const v = Reflect.get(target, prop, receiver);
        if (typeof prop !== 'string' || prop === 'then' || prop === 'toJSON') return v;
        if (Array.isArray(target)) return /^\d+$/.test(prop) ? wrap(v, key, `${path}[]`) : v;
        if (typeof v === 'function' && !Object.prototype.hasOwnProperty.call(target, prop)) return v;
        const at = path ? `${path}.${prop}` : prop;
        reads.add(`${key} ${at}`);
        return wrap(v, key, at);
      },
      has(target, prop) {
        if (typeof prop === 'string' && !Array.isArray(target)) reads.add(`${key} ${path ? `${path}.${prop}` : prop}`);
        return Reflect.has(target, prop);
      },
    });
  };
  const methods = new WeakMap();
  const owners = new WeakMap();
  const texts = new Map();
  const keyOfResponse = (r) => keyOf(methods.get(r) ?? 'GET', r.url, r.status);
  const fetch0 = window.fetch;
  window.fetch = async function (input, init) {
    const r = await fetch0.call(this, input, init);
    methods.set(r, String(init?.method ?? (input instanceof Request ? input.method : 'GET')).toUpperCase());
    owners.set(r.headers, r);
    return r;
  };
  const json0 = Response.prototype.json;
  Response.prototype.json = async function () {
    const v = await json0.call(this);
    const key = keyOfResponse(this);
    return key ? wrap(v, key, '') : v;
  };
  const text0 = Response.prototype.text;
  Response.prototype.text = async function () {
    const t = await text0.call(this);
    const key = keyOfResponse(this);
    if (key) texts.set(t, key);
    return t;
  };
  const get0 = Headers.prototype.get;
  Headers.prototype.get = function (name) {
    const r = owners.get(this);
    const key = r && keyOfResponse(r);
    if (key) reads.add(`${key} header:${String(name).toLowerCase()}`);
    return get0.call(this, name);
  };
  const open0 = XMLHttpRequest.prototype.open;
  XMLHttpRequest.prototype.open = function (method, url, ...rest) {
    this.__method = String(method).toUpperCase();
    return open0.call(this, method, url, ...rest);
  };
  const responseText = Object.getOwnPropertyDescriptor(XMLHttpRequest.prototype, 'responseText');
  Object.defineProperty(XMLHttpRequest.prototype, 'responseText', {
    get() {
      const t = responseText.get.call(this);
      const key = keyOf(this.__method ?? 'GET', this.responseURL, this.status);
      if (key && t) texts.set(t, key);
      return t;
    },
  });
  const parse0 = JSON.parse;
  JSON.parse = function (text, reviver) {
    const v = parse0.call(this, text, reviver);
    const key = typeof text === 'string' ? texts.get(text) : undefined;
    return key ? wrap(v, key, '') : v;
  };
})();"""


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    """(server, done job id, running job id) on a runner-less server: the first job's tasks all
    computed here as a worker computes them, the second's FINISHED of LEVELS level sets reported."""
    server = start_server(tmp_path_factory.mktemp("contract") / "data", workers=0, lease_seconds=600.0)
    try:
        store = Store(server.data_dir, lease_seconds=600.0)
        with server.client() as c:
            done_id = submit(c, DONE_SETTINGS)
            files = store.files(done_id)
            volume, plan = load_job(files, store.get_job(done_id).plan)
            while (claim := store.claim("contract-test")) is not None:
                assert claim.job_id == done_id, claim
                assert store.complete(claim, **compute_task(files, volume, plan, claim.idx).fields())
            assert c.get(f"/jobs/{done_id}").json()["state"] == "done"
            running_id = submit(c, SETTINGS)
        for _ in range(FINISHED):
            claim = store.claim("contract-test")
            assert claim is not None and claim.job_id == running_id and claim.idx >= 0, claim
            assert store.complete(claim, seconds=1.0)
        yield server, done_id, running_id
    finally:
        server.stop()


@pytest.fixture(scope="module")
def running_job(service):
    server, _, running_id = service
    return server, running_id


def submit(client, settings: dict) -> str:
    r = client.post("/jobs", files={"file": ("ball.npy", npy_bytes(12 - sphere_values(16)))},
                    data={"settings": json.dumps(settings)})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def reads_of(page) -> set[str]:
    return set(page.evaluate("Array.from(window.__apiReads)"))


@pytest.fixture(scope="module")
def page_reads(service, browser) -> set[str]:
    """Everything the page read of the API on the start page (the list, an upload it follows)
    and in the viewer of the done and of the running job."""
    server, done_id, running_id = service
    page, errors = open_page(browser, "about:blank")
    page.add_init_script(RECORDER)
    reads = set()
    try:
        page.goto(f"{server.url}/")
        page.wait_for_function("document.body.dataset.ready === '1' && document.body.dataset.jobs === '2'",
                               timeout=30_000)
        page.set_input_files("#file", files=[{"name": "ball.npy", "mimeType": "application/octet-stream",
                                              "buffer": npy_bytes(12 - sphere_values(12))}])
        page.click("#submit")
        page.wait_for_function("document.body.dataset.job", timeout=30_000)
        page.wait_for_function("Array.from(window.__apiReads).some((r) => r.startsWith('GET /jobs/{job_id} 200'))",
                               timeout=30_000)
        reads |= reads_of(page)
        page.goto(f"{server.url}/view/{done_id}")
        page.wait_for_selector("body[data-ready='1']", timeout=60_000)
        reads |= reads_of(page)
        page.goto(f"{server.url}/view/{running_id}")
        page.wait_for_function("document.body.dataset.state === 'running'", timeout=30_000)
        reads |= reads_of(page)
    finally:
        page.close()
    assert not errors, errors
    return reads


def _resolve(spec: dict, schema: dict) -> dict:
    while "$ref" in schema:
        schema = spec["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]
    return schema


def _options(spec: dict, schema: dict) -> list[dict]:
    """The schema's alternatives (anyOf / oneOf / allOf), resolved; itself where it has none."""
    schema = _resolve(spec, schema)
    alternatives = schema.get("anyOf") or schema.get("oneOf") or schema.get("allOf")
    return [o for a in alternatives for o in _options(spec, a)] if alternatives else [schema]


def schema_has(spec: dict, schema: dict, path: str) -> bool:
    """Whether a field path ("jobs[].progress.fraction") exists in a response schema."""
    if not path:
        return True
    head, _, rest = path.partition(".")
    name, arrays = head.replace("[]", ""), head.count("[]")
    for option in _options(spec, schema):
        props = option.get("properties", {})
        extra = option.get("additionalProperties")
        sub = props.get(name) or (extra if isinstance(extra, dict) else None)
        for _ in range(arrays if sub is not None else 0):
            sub = next((o["items"] for o in _options(spec, sub) if "items" in o), None)
            if sub is None:
                break
        if sub is not None and schema_has(spec, sub, rest):
            return True
    return False


def undeclared(spec: dict, reads: set[str]) -> list[str]:
    """The reads ("METHOD ROUTE STATUS PATH" or "... header:NAME") the OpenAPI document lacks."""
    missing = []
    for read in sorted(reads):
        method, route, status, what = read.split(" ", 3)
        answer = spec["paths"].get(route, {}).get(method.lower(), {}).get("responses", {}).get(status)
        if answer is None:
            missing.append(f"{read} (no {status} answer of {method} {route})")
        elif what.startswith("header:"):
            name = what.removeprefix("header:")
            if name not in STANDARD_HEADERS and name not in {h.lower() for h in answer.get("headers", {})}:
                missing.append(read)
        else:
            schema = answer.get("content", {}).get("application/json", {}).get("schema")
            if schema is None or not schema_has(spec, schema, what):
                missing.append(read)
    return missing


def test_page_reads_only_fields_and_headers_the_api_declares(service, page_reads):
    server, _, _ = service
    with server.client() as c:
        spec = c.get("/openapi.json").json()
    routes = {r.split(" ")[1] for r in page_reads}
    assert {"/jobs", "/jobs/{job_id}", "/jobs/{job_id}/volume"} <= routes, f"the page was seen reading only {routes}"
    fields = {r.rsplit(" ", 1)[1] for r in page_reads if r.startswith("GET /jobs 200 ")}
    assert {"jobs", "total"} <= fields and any(f.startswith("jobs[].progress.") for f in fields), fields
    assert any("header:x-volume-" in r for r in page_reads), "the viewer should read the volume's headers"
    by_route = {route: sum(1 for r in page_reads if r.split(" ")[1] == route) for route in sorted(routes)}
    print(f"\nthe page read {len(page_reads)} fields and headers: {by_route}")
    missing = undeclared(spec, page_reads)
    assert not missing, "the page reads what the API does not declare:\n  " + "\n  ".join(missing)


def test_every_header_the_pages_code_asks_for_is_declared_on_a_route(service):
    server, _, _ = service
    with server.client() as c:
        spec = c.get("/openapi.json").json()
    declared = {h.lower() for item in spec["paths"].values() for op in item.values()
                for answer in op.get("responses", {}).values() for h in answer.get("headers", {})}
    asked = set()
    for path in WEB.rglob("*.js"):
        code = re.sub(r"/\*.*?\*/|//[^\n]*", "", path.read_text(), flags=re.S)
        asked |= {m.lower() for m in re.findall(r"""headers\??\.get\(\s*['"]([^'"]+)['"]""", code)}
    assert any(h.startswith("x-volume-") for h in asked), f"found no header read in web/: {asked}"
    missing = asked - declared - STANDARD_HEADERS
    assert not missing, f"the page asks for headers no route declares: {sorted(missing)}"


def test_running_job_shows_level_count_and_time_left_as_the_api_reports(running_job, browser):
    """The page's status carries the count, the fraction and the time left of the very `GET
    /jobs/{id}` answer it polled (caught as it arrives, not bracketed by the test's own polls)."""
    server, job_id = running_job
    page, errors = open_page(browser, f"{server.url}/view/{job_id}")
    polled = lambda r: r.request.method == "GET" and r.url.split("?")[0].endswith(f"/jobs/{job_id}")
    try:
        page.wait_for_function("document.body.dataset.state === 'running'", timeout=30_000)
        with page.expect_response(polled, timeout=10_000) as answer:
            pass
        job = answer.value.json()
        progress = job["progress"]
        eta = progress["eta_seconds"]
        assert job["state"] == "running" and progress["levels_done"] == FINISHED and 0 < eta < 90, job
        want = [f"{round(100 * progress['fraction'])} %", f"{FINISHED} / {LEVELS} level sets",
                f"about {math.ceil(eta)} s left"]
        page.wait_for_function("(want) => want.every((w) => document.getElementById('status').innerText.includes(w))",
                               arg=want, timeout=5_000)
    finally:
        page.close()
    assert not errors, errors


def test_the_fake_service_sends_every_header_the_service_sends(service):
    """FakeService, the page tests' stand-in, answers a job's grid and volume with the headers the
    real service sends for them, each x- header with the same value (the etag's may differ)."""
    from illumgrid.service.models import Job
    from tests.kit.servers import FakeJob, FakeService

    server, done_id, _ = service
    with server.client() as c:
        job = Job.model_validate(c.get(f"/jobs/{done_id}").json())
        real = {key: c.get(f"/jobs/{done_id}/{key}", headers={"accept-encoding": "identity"}) for key in
                ("grid.exr", "volume")}
    ours = lambda r: {k: v for k, v in r.headers.items() if k.startswith("x-") or k == "etag"}
    with FakeService([FakeJob(job, {key: r.content for key, r in real.items()})]) as fake:
        for key, r in real.items():
            got = ours(httpx.get(f"{fake.url}/jobs/{done_id}/{key}"))
            assert set(got) == set(ours(r)), f"{key}: the fake sends {sorted(got)}, the service {sorted(ours(r))}"
            values = {k: v for k, v in got.items() if k != "etag"}
            assert values == {k: v for k, v in ours(r).items() if k != "etag"}, f"{key}: {values} against {ours(r)}"
