"""The API keeps its own OpenAPI contract under generated requests (Schemathesis): no 5xx, and every
response's status, content type, headers and body match what the schema declares."""
from __future__ import annotations

import time

import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.kit.support import TINY_SETTINGS, sphere_values
from tests.kit.servers import start_server
from tests.kit.support import done, submit, wait_until

EXAMPLES = 150  # per operation and way of generating: under a minute in all
# The contract; not "schema-valid data is accepted": a schema cannot say which bytes are a volume.
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_headers_conformance, response_schema_conformance]


def test_every_route_keeps_its_schema(tmp_path):
    s = start_server(tmp_path / "data", workers=1, max_upload_bytes=1 << 20, log_dir=tmp_path)
    try:
        with s.client() as c:  # a finished job, so routes of a real id answer 200 too
            job_id = submit(c, sphere_values(10), TINY_SETTINGS)["id"]
            wait_until(c, job_id, done, timeout=60)
        schema = schemathesis.openapi.from_url(f"{s.url}/openapi.json")
        ops = sorted((r.ok() for r in schema.get_all_operations()), key=lambda op: op.method == "delete")
        failures, seen, t0 = [], {}, time.monotonic()
        for op in ops:
            ways = [op.as_strategy(), op.as_strategy(GenerationMode.NEGATIVE)]
            if "{job_id}" in op.path:
                ways.append(op.as_strategy(path_parameters={"job_id": job_id}))
            for strategy in ways:
                @given(case=strategy)
                @settings(max_examples=EXAMPLES, deadline=None, database=None,
                          suppress_health_check=list(HealthCheck))
                def run(case):
                    response = case.call(timeout=30)
                    seen[response.status_code] = seen.get(response.status_code, 0) + 1
                    case.validate_response(response, checks=CHECKS)

                try:
                    run()
                except Unsatisfiable:  # no schema-invalid request exists (no parameters to break)
                    pass
                except Exception as e:  # noqa: BLE001 - gather every operation's failure
                    failures.append(f"{op.label}: {type(e).__name__}: {str(e)[:1500]}")
        print(f"schemathesis: {len(ops)} operations, {sum(seen.values())} requests,"
              f" statuses {dict(sorted(seen.items()))}, {time.monotonic() - t0:.1f} s")
        assert not failures, "\n\n".join(failures)
        assert not [code for code in seen if code >= 500], seen
        with s.client() as c:
            assert c.get("/healthz").status_code == 200
    finally:
        s.stop()
