"""Figures of the baking service: queue operations, upload speed, the overhead per task, and the
demo bake through the service (local workers and a Dask cluster) against the CLI's bake.

Run: `.venv/bin/python benchmarks/service_throughput.py [--upload-mb 64] [--jobs 10] [--demo head]
[--size 64] [--samples 32] [--repeats 2]` (`--only bake` or `--only upload,store,jobs` for a part). Prints one
line per figure, with the load average; starts its own servers, Dask schedulers and workers on
free loopback ports with temporary data folders.

Goals: the service's bake within 5 % of the CLI's `bake(processes=2)` of the same volume and
settings; 2 workers at least 1.8x as fast as 1.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from illumgrid.cli.client import connect, wait_for  # noqa: E402
from illumgrid.service.config import LEASE_SECONDS  # noqa: E402
from illumgrid.service.store import Store, new_job_id  # noqa: E402
from tests.kit.servers import RunningServer, free_port, start_server  # noqa: E402
from tests.kit.support import tiny_plan  # noqa: E402

TINY = {"isovalues": {"method": "uniform", "count": 2, "range": [3.0, 6.0]},
        "transport": {"samples": 2, "max_bounces": 2}, "grid": {"resolution": 6},
        "wall_resolution": 2}


def bench_store(tasks: int, threads: int) -> None:
    """Claims + completions per second on one SQLite file, from `threads` threads."""
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(tmp)
        plan = tiny_plan(49)
        for _ in range(tasks // 50):
            store.create_job(new_job_id(), filename="v", plan=plan, volume={})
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


def load() -> str:
    return "load average {:.1f} {:.1f} {:.1f}".format(*os.getloadavg())


def start(data_dir: Path, workers: int, scheduler: str | None = None) -> RunningServer:
    """`serve(...)` in a subprocess on a free port, uploads up to 4 GiB, once healthy."""
    return start_server(data_dir, workers=workers, scheduler=scheduler, max_upload_bytes=4 << 30,
                        lease_seconds=LEASE_SECONDS, log=False)


def start_dask(workers: int, tmp: Path, worker_args: tuple[str, ...] = ()) -> tuple[str, list[subprocess.Popen]]:
    """A `dask scheduler` and `workers` `dask worker`s (1 process, 1 thread each, and
    `worker_args`, e.g. ``("--memory-limit", "4GB")``) on loopback."""
    from distributed import Client

    dask = str(Path(sys.executable).parent / "dask")
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    log = open(tmp / f"dask-{port}.log", "wb")
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=log, stderr=subprocess.STDOUT,
                              start_new_session=True)]
    with Client(address, timeout="60s") as client:
        for _ in range(workers):
            procs.append(subprocess.Popen([dask, "worker", address, "--nworkers", "1", "--nthreads",
                                           "1", "--no-dashboard", *worker_args], stdout=log,
                                          stderr=subprocess.STDOUT, cwd=str(tmp),
                                          start_new_session=True))
        client.wait_for_workers(workers, timeout=120)
    log.close()
    return address, procs


def stop_dask(procs: list[subprocess.Popen]) -> None:
    for p in reversed(procs):
        try:
            os.killpg(p.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    for p in reversed(procs):
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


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


def warm(url: str) -> None:
    """One tiny job, so every worker has imported the bake before a timing starts."""
    with connect(url) as c:
        ids = [c.post("/jobs", files={"file": ("s.npy", npy(sphere(16, 1 + 0.01 * n)))},
                      data={"settings": json.dumps(TINY)}).json()["id"] for n in range(4)]
        for i in ids:
            wait_for(c, i, timeout=600, poll_seconds=0.1)


def bake_through_service(url: str, path: Path, volume, settings: dict, tmp: Path) -> tuple[float, dict, Path]:
    """Seconds from the first byte of the upload to seeing the job done; the job; its grid file."""
    frame = {"spacing": ",".join(map(repr, volume.spacing)), "origin": ",".join(map(repr, volume.origin))}
    with connect(url) as c, open(path, "rb") as f:
        t0 = time.perf_counter()
        r = c.post("/jobs", files={"file": (path.name, f)},
                   data={"settings": json.dumps(settings), **frame})
        assert r.status_code == 202, r.text
        job = wait_for(c, r.json()["id"], timeout=3600, poll_seconds=0.05)
        wall = time.perf_counter() - t0
        assert job["state"] == "done", job
        out = tmp / f"{job['id']}.exr"
        out.write_bytes(c.get(job["links"]["grid"]).content)
    return wall, job, out


def same_grid(a: Path, b: Path) -> bool:
    import OpenEXR

    def pixels(p):
        with OpenEXR.File(str(p)) as f:
            return {f"{n}/{k}": np.array(ch.pixels) for n, part in enumerate(f.parts)
                    for k, ch in part.channels.items()}

    pa, pb = pixels(a), pixels(b)
    return pa.keys() == pb.keys() and all(np.array_equal(pa[k], pb[k]) for k in pa)


def cli_bake(volume, settings: dict, out: Path):
    """`illumgrid bake`'s work in this process: bake(processes=2) and write the grid file."""
    from illumgrid.worker.bake import BakeSettings, write_bake
    from illumgrid.worker.driver import bake

    t0 = time.perf_counter()
    plan, assembled = bake(volume, BakeSettings.model_validate(settings), processes=2)
    write_bake(out, volume, plan, assembled)  # the service's time includes writing its file
    return time.perf_counter() - t0, plan


def service_bake(kind: str, workers: int, path: Path, volume, settings: dict, tmp: Path):
    """A fresh server (and Dask cluster) with warmed workers; the timed bake through it."""
    dask_procs, scheduler = [], None
    if kind == "dask":
        scheduler, dask_procs = start_dask(workers, tmp)
    server = start(tmp / f"data-{kind}{workers}-{time.monotonic_ns()}", workers=workers,
                   scheduler=scheduler)
    try:
        warm(server.url)
        return bake_through_service(server.url, path, volume, settings, tmp)
    finally:
        server.stop(timeout=30)
        stop_dask(dask_procs)


def bench_bake(demo: str, size: int, samples: int, repeats: int, tmp: Path) -> None:
    """The demo bake: CLI `bake(processes=2)` against the service on 1 and 2 local workers and on a
    Dask cluster of 1 and 2 workers; same volume, settings and seed (so the same grid). The
    configurations take turns, `repeats` rounds, so a change of the machine's load hits all."""
    from illumgrid.worker.demos import make_demo

    volume = make_demo(demo, size=size)
    settings = {"transport": {"samples": samples}, "grid": {"resolution": 32}, "wall_samples": 64}
    path = tmp / f"{demo}.npy"
    np.save(path, volume.values)
    print(f"bake: demo {demo} {'x'.join(map(str, volume.shape_xyz))}, settings {json.dumps(settings)}")
    configs = [("cli", 2), ("local", 2), ("local", 1), ("dask", 2), ("dask", 1)]
    walls: dict[tuple[str, int], list[float]] = {c: [] for c in configs}
    cli_exr = tmp / "cli.exr"
    for r in range(repeats):
        for kind, workers in configs:
            if kind == "cli":
                wall, plan = cli_bake(volume, settings, cli_exr)
                print(f"bake[{r}]: CLI bake(processes=2) + write_bake: {wall:.2f} s for "
                      f"{len(plan.isovalues)} level sets (pool start included; {load()})")
            else:
                wall, job, exr = service_bake(kind, workers, path, volume, settings, tmp)
                t = job["timings"]
                assert job["plan_hash"] == plan.hash, "the service planned another bake"
                print(f"bake[{r}]: service on {workers} {kind} worker(s): {wall:.2f} s upload to done "
                      f"(server: created to finished {t['finished'] - t['created']:.2f} s, in tasks "
                      f"{t['task_seconds']:.2f} s); same grid as the CLI: {same_grid(exr, cli_exr)} "
                      f"({load()})")
            walls[(kind, workers)].append(wall)
    best = {c: min(w) for c, w in walls.items()}
    median = {c: float(np.median(w)) for c, w in walls.items()}
    cli = ("cli", 2)
    for kind in ("local", "dask"):
        two, one = (kind, 2), (kind, 1)
        print(f"bake: {kind} service, 2 workers: best {best[two]:.2f} s, median {median[two]:.2f} s "
              f"against the CLI's best {best[cli]:.2f} s, median {median[cli]:.2f} s: overhead "
              f"{100 * (best[two] / best[cli] - 1):+.1f} % (best), {100 * (median[two] / median[cli] - 1):+.1f} % "
              f"(median) (goal <= 5 %)")
        print(f"bake: {kind} service, 2 workers against 1: {best[one] / best[two]:.2f}x (best), "
              f"{median[one] / median[two]:.2f}x (median) (goal >= 1.8x)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--upload-mb", type=int, default=64)
    ap.add_argument("--jobs", type=int, default=10)
    ap.add_argument("--store-tasks", type=int, default=2000)
    ap.add_argument("--demo", default="head")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=2, help="rounds of the bake comparison")
    ap.add_argument("--only", default="store,upload,jobs,bake", help="comma-separated parts to run")
    a = ap.parse_args()
    parts = set(a.only.split(","))
    print(f"machine: {os.cpu_count()} CPUs, {load()}")
    if "store" in parts:
        bench_store(a.store_tasks, 1)
        bench_store(a.store_tasks, 4)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if "upload" in parts:
            server = start(tmp / "data0", workers=0)
            try:
                bench_upload(server.url, a.upload_mb, tmp)
            finally:
                server.stop(timeout=30)
        if "jobs" in parts:
            server = start(tmp / "data2", workers=2)
            try:
                bench_jobs(server.url, a.jobs)
            finally:
                server.stop(timeout=30)
        if "bake" in parts:
            bench_bake(a.demo, a.size, a.samples, a.repeats, tmp)


if __name__ == "__main__":
    main()
