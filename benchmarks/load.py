"""Load on loopback: many clients polling `GET /jobs/{id}` and a few uploading while the workers
bake. Prints p50 / p99 latency of polls and uploads, 5xx count and jobs lost.

    .venv/bin/python benchmarks/load.py --pollers 64 --uploaders 4 --uploads 5

Without `--url` it starts a server (2 workers) on a temporary data folder and stops it after.
"""
from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
from pathlib import Path


REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tests.kit.loadgen import run_load  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", help="a running server (default: start one)")
    ap.add_argument("--token")
    ap.add_argument("--pollers", type=int, default=64)
    ap.add_argument("--uploaders", type=int, default=4)
    ap.add_argument("--uploads", type=int, default=5, help="uploads per uploader")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    from tests.kit.servers import start_server

    server = None
    url = a.url
    with tempfile.TemporaryDirectory() as tmp:
        if url is None:
            server = start_server(Path(tmp) / "data", workers=a.workers, lease_seconds=5.0, log=False)
            url = server.url
        try:
            report = asyncio.run(run_load(url, pollers=a.pollers, uploaders=a.uploaders,
                                          uploads_each=a.uploads, token=a.token))
        finally:
            if server is not None:
                server.stop(timeout=30)
    figures = report.figures()
    print(f"load: {a.pollers} pollers, {a.uploaders} uploaders x {a.uploads}, {a.workers} workers")
    for key, value in figures.items():
        print(f"  {key:16s} {value:.1f}" if isinstance(value, float) else f"  {key:16s} {value}")
    for line in (report.errors + report.not_done)[:10]:
        print("  !", line)
    return 0 if not (report.lost or report.server_errors or report.not_done) else 1


if __name__ == "__main__":
    sys.exit(main())
