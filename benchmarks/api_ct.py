"""The CT demo end to end through the API: upload, bake with defaults, cores busy, memory.

Run: `.venv/bin/python benchmarks/api_ct.py [--size 600] [--workers 2]`. Writes the `ct` demo as
an int16 NIfTI with the CLI (`illumgrid demo-volume ct`), starts `illumgrid serve` on a free
loopback port with a temporary data folder, uploads the file over HTTP and polls the job until it
is done. Prints the upload seconds, the job's seconds queued and running, the cores busy while it
ran (CPU seconds of the worker processes that bake, `illumgrid.service.runner`, and their
descendants, read from /proc, over the wall time the job was running; the server's own CPU, which
answers this script's polls, is printed apart), the peak resident memory of each process, and the
load average before and after.

Goals (docs/sizes.md): done within 300 s, cores busy >= 1.8, <= 6 GB per process.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from illumgrid.cli.client import connect, job_status  # noqa: E402
from tests.kit.servers import start_server  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")


WORKER_MODULE = b"illumgrid.service.runner"


def tree(pid: int) -> dict[int, bool]:
    """`pid` and all its descendants now (from /proc/*/stat's parent ids), each with whether it is
    a bake worker (`WORKER_MODULE` on its command line) or a descendant of one."""
    parent: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as fh:
                    parent[int(entry)] = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    out, todo = {}, [(pid, False)]
    while todo:
        p, worker = todo.pop()
        worker = worker or is_worker(p)
        out[p] = worker
        todo += [(c, worker) for c, pp in parent.items() if pp == p]
    return out


def is_worker(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return WORKER_MODULE in fh.read().split(b"\0")
    except OSError:
        return False


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process and of its children it has waited for."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            f = fh.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return sum(int(x) for x in f[11:15]) / TICK  # utime, stime, cutime, cstime


def peak_rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as fh:
            return next(int(line.split()[1]) for line in fh if line.startswith("VmHWM")) / 1024.0
    except (OSError, StopIteration):
        return 0.0


class Sampler(threading.Thread):
    """Samples the CPU seconds and peak memory of a process tree every `period` seconds; CPU of a
    process that has exited is kept at its last sample (unless its parent waited for it)."""

    def __init__(self, root: int, period: float = 0.2):
        super().__init__(daemon=True)
        self.root, self.period = root, period
        self.cpu: dict[int, float] = {}
        self.rss: dict[int, float] = {}
        self.workers: set[int] = set()
        self.stop_flag = threading.Event()

    def total(self, workers: bool = True) -> float:
        """CPU seconds of the bake workers (or of every other process of the tree)."""
        return sum(v for p, v in self.cpu.items() if (p in self.workers) == workers)

    def sample(self) -> None:
        for p, worker in tree(self.root).items():
            if worker:
                self.workers.add(p)
            self.cpu[p] = max(self.cpu.get(p, 0.0), cpu_seconds(p))
            self.rss[p] = max(self.rss.get(p, 0.0), peak_rss_mb(p))

    def run(self) -> None:
        while not self.stop_flag.is_set():
            self.sample()
            time.sleep(self.period)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=600, help="the CT's slices (512 x 512 x size)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        nii = tmp / "ct.nii"
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "illumgrid.cli.main", "demo-volume", "ct", "--size",
                        str(args.size), "-o", str(nii)], check=True, capture_output=True)
        print(f"demo: {nii.stat().st_size / 1e6:.0f} MB NIfTI written in {time.perf_counter() - t:.1f} s")
        server = start_server(tmp / "data", workers=args.workers)
        sampler = Sampler(server.proc.pid)
        try:
            time.sleep(3.0)  # the workers start and import
            load0 = os.getloadavg()[0]
            sampler.start()
            with connect(server.url) as c, open(nii, "rb") as f:
                t0 = time.perf_counter()
                r = c.post("/jobs", files={"file": (nii.name, f)})
                t_upload = time.perf_counter() - t0
                if r.status_code != 202:
                    raise SystemExit(f"upload refused: {r.status_code} {r.text}")
                job_id = r.json()["id"]
                marks: dict[str, tuple[float, float]] = {}
                while True:
                    job = job_status(c, job_id)
                    if job["state"] not in marks:
                        sampler.sample()
                        marks[job["state"]] = (time.perf_counter(), sampler.total(), sampler.total(False))
                    if job["state"] in ("done", "failed", "cancelled"):
                        break
                    time.sleep(0.1)
            sampler.stop_flag.set()
            sampler.join()
            sampler.sample()
        finally:
            server.stop(timeout=30)
        if job["state"] != "done":
            raise SystemExit(f"job ended {job['state']}: {job.get('error')}")
        print(f"states seen: {', '.join(f'{k} at {v[0] - t0:.1f} s' for k, v in marks.items())}")
        start, end = marks.get("running", next(iter(marks.values()))), marks["done"]
        wall = end[0] - start[0]
        cores = (end[1] - start[1]) / wall
        print(f"upload: {t_upload:.1f} s for {nii.stat().st_size / 1e6:.0f} MB")
        print(f"job: {end[0] - t0:.1f} s from the upload's start to done; running {wall:.1f} s "
              f"with {cores:.2f} cores busy in its {len(sampler.workers)} worker processes (goal >= 1.8), "
              f"the server {(end[2] - start[2]) / wall:.2f} more; {job['progress']}")
        print(f"peak RSS per process (MB): {sorted(round(v) for v in sampler.rss.values() if v)[::-1][:6]}")
        print(f"load average {load0:.2f} before, {os.getloadavg()[0]:.2f} after")


if __name__ == "__main__":
    main()
