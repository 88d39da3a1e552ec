"""Figures of the baking service: queue operations, upload speed, and the overhead per task.

Run: `.venv/bin/python benchmarks/service_throughput.py [--upload-mb 64] [--jobs 10]`. Prints one line per
figure; starts its own servers on free loopback ports with temporary data folders.
"""
from __future__ import annotations

import argparse
import io
import json
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from service.client import connect, wait_for, wait_healthy  # noqa: E402
from service.store import Store, new_job_id  # noqa: E402

TINY = {"isovalues": {"method": "uniform", "count": 2, "range": [3.0, 6.0]},
        "transport": {"samples": 2, "max_bounces": 2}, "grid": {"resolution": 6},
        "wall_resolution": 2}


def bench_store(tasks: int, threads: int) -> None:
    """Claims + completions per second on one SQLite file, from `threads` threads."""
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(tmp)
        for _ in range(tasks // 50):
            store.create_job(new_job_id(), filename="v", settings={}, plan_hash="h",
                             isovalues=[0.0] * 49, volume={})
        def work(name):
            while (c := store.claim(name)) is not None:
                store.complete(c, seconds=0.0)
        t0 = time.perf_counter()
        pool = [threading.Thread(target=work, args=(f"w{n}",)) for n in range(threads)]
        for t in pool:
            t.start()
        for t in pool:
            t.join()
        dt = time.perf_counter() - t0
        print(f"store: {tasks} tasks claimed+completed by {threads} threads in {dt:.2f} s "
              f"= {tasks / dt:.0f} tasks/s ({1e3 * dt / tasks * threads:.2f} ms per claim+complete)")


def start(data_dir: Path, workers: int) -> tuple[subprocess.Popen, str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "service.api", "--port", str(port), "--data-dir",
                             str(data_dir), "--workers", str(workers), "--max-upload-bytes",
                             str(4 << 30)], cwd=str(ROOT))
    url = f"http://127.0.0.1:{port}"
    wait_healthy(url, proc)
    return proc, url


def npy(values: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, values)
    return buf.getvalue()


def sphere(n: int, scale: float = 1.0) -> np.ndarray:
    k, j, i = np.mgrid[0:n, 0:n, 0:n].astype(np.float32)
    c = (n - 1) / 2
    return (scale * np.sqrt((i - c) ** 2 + (j - c) ** 2 + (k - c) ** 2)).astype(np.float32)


def bench_upload(url: str, mb: int, tmp: Path) -> None:
    """Seconds from the first byte sent to the 202 (stream to disk, parse, normalise, plan)."""
    n = int(round((mb * 2**20 / 4) ** (1 / 3)))
    path = tmp / "big.npy"
    np.save(path, sphere(n))
    size = path.stat().st_size
    settings = dict(TINY, isovalues={"method": "uniform", "count": 1, "range": [3.0, 3.0]})
    with connect(url) as c, open(path, "rb") as f:
        t0 = time.perf_counter()
        r = c.post("/jobs", files={"file": ("big.npy", f)}, data={"settings": json.dumps(settings)})
        dt = time.perf_counter() - t0
    assert r.status_code == 202, r.text
    with connect(url) as c:
        d = c.get(r.json()["links"]["log"]).json()["entries"][0]["data"]
    print(f"upload: {n}^3 float32 ({size / 2**20:.0f} MiB) accepted in {dt:.2f} s "
          f"= {size / 2**20 / dt:.0f} MiB/s end to end; server side: stream to disk "
          f"{d['seconds_upload']:.2f} s ({size / 2**20 / d['seconds_upload']:.0f} MiB/s), read+validate "
          f"{d['seconds_read']:.2f} s, plan {d['seconds_plan']:.2f} s, save {d['seconds_save']:.2f} s")


def bench_jobs(url: str, jobs: int) -> None:
    """Small jobs through 2 workers: wall time vs the time spent inside the bake."""
    with connect(url) as c:
        warm = c.post("/jobs", files={"file": ("s.npy", npy(sphere(16)))},
                      data={"settings": json.dumps(TINY)}).json()
        wait_for(c, warm["id"], timeout=600, poll_seconds=0.1)  # workers have imported the bake
        t0 = time.perf_counter()
        ids = []
        for n in range(jobs):
            r = c.post("/jobs", files={"file": ("s.npy", npy(sphere(16, 1 + 0.01 * n)))},
                       data={"settings": json.dumps(TINY)})
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        t_submit = time.perf_counter() - t0
        results = [wait_for(c, i, timeout=600, poll_seconds=0.1) for i in ids]
        wall = time.perf_counter() - t0
    assert all(j["state"] == "done" for j in results), [j["state"] for j in results]
    inside = sum(j["timings"]["task_seconds"] for j in results)
    tasks = sum(j["progress"]["levels_total"] + 1 for j in results)
    lat = [j["timings"]["finished"] - j["timings"]["created"] for j in results]
    print(f"jobs: {jobs} jobs ({tasks} tasks) submitted in {t_submit:.2f} s, all done in {wall:.2f} s "
          f"= {jobs / wall:.2f} jobs/s; latency median {np.median(lat):.2f} s, max {max(lat):.2f} s; "
          f"in-bake seconds {inside:.2f} -> service overhead per task on 2 workers "
          f"{1e3 * (2 * wall - inside) / tasks:.0f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--upload-mb", type=int, default=64)
    ap.add_argument("--jobs", type=int, default=10)
    ap.add_argument("--store-tasks", type=int, default=2000)
    a = ap.parse_args()
    bench_store(a.store_tasks, 1)
    bench_store(a.store_tasks, 4)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        proc, url = start(tmp / "data0", workers=0)
        try:
            bench_upload(url, a.upload_mb, tmp)
        finally:
            proc.terminate()
            proc.wait()
        proc, url = start(tmp / "data2", workers=2)
        try:
            bench_jobs(url, a.jobs)
        finally:
            proc.terminate()
            proc.wait()


if __name__ == "__main__":
    main()
