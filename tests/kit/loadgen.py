"""A load generator for the service on loopback: many clients polling `GET /jobs/{id}` while a
few upload small volumes; what it saw (latencies, 5xx, jobs lost) in a `LoadReport`. Used by
`benchmarks/load.py` (figures) and the load test (no job lost, no 5xx)."""
from __future__ import annotations

import asyncio
import io
import json
import random
import time
from dataclasses import dataclass, field

import httpx
import numpy as np

# A bake of a fraction of a second: one level set, few paths, a coarse grid.
SMALL = {"isovalues": {"method": "uniform", "count": 2, "range": [3.0, 4.0]},
         "transport": {"samples": 2, "max_bounces": 2}, "grid": {"resolution": 6},
         "wall_resolution": 2, "seed": 1}


def sphere_npy(n: int, scale: float) -> bytes:
    k, j, i = np.mgrid[0:n, 0:n, 0:n].astype(np.float32)
    c = (n - 1) / 2
    values = (np.sqrt((i - c) ** 2 + (j - c) ** 2 + (k - c) ** 2) * scale).astype(np.float32)
    buf = io.BytesIO()
    np.save(buf, values)
    return buf.getvalue()


@dataclass
class LoadReport:
    """What a load run saw. Latencies in seconds."""

    poll_latency: list[float] = field(default_factory=list)
    upload_latency: list[float] = field(default_factory=list)
    statuses: dict[int, int] = field(default_factory=dict)
    submitted: list[str] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)
    not_done: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def server_errors(self) -> int:
        return sum(n for code, n in self.statuses.items() if code >= 500)

    def figures(self) -> dict:
        def pct(xs, q):
            return float(np.percentile(xs, q) * 1000) if xs else float("nan")

        return {"polls": len(self.poll_latency), "poll_p50_ms": pct(self.poll_latency, 50),
                "poll_p99_ms": pct(self.poll_latency, 99),
                "polls_per_s": len(self.poll_latency) / self.seconds if self.seconds else 0.0,
                "uploads": len(self.upload_latency), "upload_p50_ms": pct(self.upload_latency, 50),
                "upload_p99_ms": pct(self.upload_latency, 99), "statuses": dict(sorted(self.statuses.items())),
                "server_errors": self.server_errors, "jobs_submitted": len(self.submitted),
                "jobs_lost": len(self.lost), "jobs_not_done": len(self.not_done),
                "client_errors": len(self.errors), "seconds": self.seconds}


async def run_load(url: str, *, pollers: int = 32, uploaders: int = 3, uploads_each: int = 3,
                   token: str | None = None, finish_timeout_s: float = 120.0,
                   seed: int = 0) -> LoadReport:
    """Drive the server at `url`; return when every upload's job is finished (or timed out)."""
    rng = random.Random(seed)
    report = LoadReport()
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    limits = httpx.Limits(max_connections=pollers + uploaders + 4)
    uploading = asyncio.Event()
    t0 = time.perf_counter()

    def count(code: int) -> None:
        report.statuses[code] = report.statuses.get(code, 0) + 1

    async with httpx.AsyncClient(base_url=url, headers=headers, timeout=60.0, limits=limits) as c:
        async def upload(n: int) -> None:
            for m in range(uploads_each):
                body = sphere_npy(12, 1.0 + 0.01 * (n * uploads_each + m))
                t = time.perf_counter()
                try:
                    r = await c.post("/jobs", files={"file": ("s.npy", body)},
                                     data={"settings": json.dumps(SMALL)})
                except httpx.HTTPError as e:
                    report.errors.append(f"POST /jobs: {type(e).__name__}: {e}")
                    continue
                report.upload_latency.append(time.perf_counter() - t)
                count(r.status_code)
                if r.status_code == 202:
                    report.submitted.append(r.json()["id"])

        async def poll() -> None:
            while not uploading.is_set() or report.submitted and not all_final.is_set():
                if not report.submitted:
                    await asyncio.sleep(0.01)
                    continue
                job_id = rng.choice(report.submitted)
                t = time.perf_counter()
                try:
                    r = await c.get(f"/jobs/{job_id}")
                except httpx.HTTPError as e:
                    report.errors.append(f"GET /jobs/id: {type(e).__name__}: {e}")
                    continue
                report.poll_latency.append(time.perf_counter() - t)
                count(r.status_code)
                if r.status_code == 404:
                    report.lost.append(job_id)

        all_final = asyncio.Event()

        async def watch() -> None:
            await asyncio.gather(*[upload(n) for n in range(uploaders)])
            uploading.set()
            deadline = time.perf_counter() + finish_timeout_s
            while time.perf_counter() < deadline:
                r = await c.get("/jobs", params={"limit": 500})
                states = {j["id"]: j["state"] for j in r.json()["jobs"]}
                if all(states.get(i) in ("done", "failed", "cancelled") for i in report.submitted):
                    break
                await asyncio.sleep(0.25)
            all_final.set()

        await asyncio.gather(watch(), *[poll() for _ in range(pollers)])
        report.seconds = time.perf_counter() - t0
        for job_id in report.submitted:
            r = await c.get(f"/jobs/{job_id}")
            if r.status_code == 404:
                report.lost.append(job_id)
            elif r.json()["state"] != "done":
                report.not_done.append(f"{job_id}: {r.json()['state']} {r.json().get('error')}")
    report.lost = sorted(set(report.lost))
    return report
