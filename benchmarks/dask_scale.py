"""The Dask path on volumes too big for a process: a CT-like cube of 256^3, 512^3 and 1024^3 float32
samples baked with the default settings by `dask worker`s under a memory limit.

Per size it writes the volume to disk as a .npy slab by slab (the CT demo's anatomy,
`worker.demos.ct_phantom`, evaluated on a cube of ``size`` samples per axis over its 358.4 x 358.4 x
480 mm field of view, with its noise, rounded to whole HU: 4 GiB at 1024^3), never holding it
whole; then starts a `dask scheduler` and ``--workers`` `dask worker --nworkers 1 --nthreads 1
--memory-limit LIMIT` processes on loopback (fresh for each size, so each peak is that size's)
and bakes the file through `service.dask_runner.bake_file` in a child process of its own (the
client). It records the wall time of the bake (reading, hashing and planning; the level sets;
the whole), rays, the peak resident memory (VmHWM) of every worker, of the scheduler and of the
client, the largest resident memory the Dask workers' own metrics reported while the bake ran,
and checks that no process came near holding the volume: every peak below half the volume's
bytes. It writes docs/scale_out.csv and docs/scale_out.png (time and peak memory against samples).

    .venv/bin/python -m benchmarks.dask_scale [--sizes 256,512,1024] [--workers 2] [--memory-limit 4GB]
        [--data-dir /tmp/illumgrid-dask-scale] [--keep]

The machine this was written on has 2 cores: 2 workers of one thread each is what it can run.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from benchmarks.service_throughput import start_dask, stop_dask

DOCS = Path(__file__).resolve().parent.parent / "docs"
DASK = Path(sys.executable).parent / "dask"
FIELDS = ("size", "voxels", "file_gib", "step", "levels", "workers", "memory_limit_gb", "seconds",
          "seconds_plan", "seconds_hash", "seconds_rows", "seconds_levels", "seconds_assemble", "mrays", "peak_worker_mb", "peak_worker_metric_mb",
          "peak_client_mb", "peak_scheduler_mb", "write_s", "load_before", "load_after")


# ----------------------------------------------------------------------------- the volume
def ct_cube(size: int):
    """Sample positions (x, y, z arrays, mm) and spacing of the CT phantom's field as a ``size``^3 cube."""
    from illumgrid.worker.demos.ct_phantom import EXTENT_MM

    spacing = np.asarray(EXTENT_MM) / size
    axes = [((np.arange(size) - (size - 1) / 2) * s).astype(np.float32) for s in spacing]
    return axes, tuple(float(s) for s in spacing)


def write_ct_cube(path: Path, size: int, seed: int = 0) -> float:
    """Write the ``size``^3 CT-like cube as a float32 .npy, a slab of z planes at a time; seconds taken."""
    from illumgrid.worker.demos.ct_phantom import HU_MAX, HU_MIN, NOISE_HU, _anatomy

    (x, y, z), spacing = ct_cube(size)
    t0 = time.perf_counter()
    tmp = path.with_suffix(".partial")
    planes = max(1, (1 << 22) // (size * size))
    with open(tmp, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, {"descr": "<f4", "fortran_order": False,
                                                  "shape": (size, size, size)})
        for k0 in range(0, size, planes):
            hu = _anatomy(x, y, z[k0:k0 + planes], float(min(spacing)))
            rng = np.random.default_rng([seed, k0])
            hu += rng.standard_normal(hu.shape, dtype=np.float32) * np.float32(NOISE_HU)
            np.clip(np.rint(hu, out=hu), HU_MIN, HU_MAX, out=hu)
            hu.astype("<f4", copy=False).tofile(fh)
            if k0 // planes % 32 == 0:
                print(f"  writing {path.name}: {k0 + len(hu)}/{size} planes", flush=True)
    tmp.replace(path)
    return time.perf_counter() - t0


# ----------------------------------------------------------------------------- one bake (a child process)
def bake_one(address: str, path: str, spacing, origin, workers: int, grid_out: str) -> dict:
    """The client: bake the file on the cluster at `address`; figures of the bake and its processes."""
    from distributed import Client

    from illumgrid.service.dask_runner import bake_file
    from illumgrid.worker.bake import peak_rss_mb, write_bake
    from illumgrid.worker.formats.volumefile import NpyVolume

    volume = NpyVolume.open(path, spacing, origin)
    with Client(address, timeout="60s") as client:
        client.wait_for_workers(workers, timeout=120)
        info = client.scheduler_info(n_workers=-1)["workers"]
        limits = {a: w.get("memory_limit") for a, w in info.items()}
        metric_peak: dict[str, float] = {}
        stop = threading.Event()

        def watch():  # the workers' own memory metric (process RSS), as the scheduler hears it
            while not stop.is_set():
                for a, w in client.scheduler_info(n_workers=-1)["workers"].items():
                    rss = w.get("metrics", {}).get("memory", 0) / 2**20
                    metric_peak[a] = max(metric_peak.get(a, 0.0), rss)
                stop.wait(0.5)

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        last = [0.0]

        def progress(stage, done, total):
            now = time.perf_counter()
            if done == total or now - last[0] > 5:
                last[0] = now
                print(f"  {stage}: {done}/{total}", flush=True)

        t0 = time.perf_counter()
        plan, assembled = bake_file(client, volume, progress=progress)
        wall = time.perf_counter() - t0
        stop.set()
        watcher.join()
        worker_peaks = client.run(peak_rss_mb)
        scheduler_peak = client.run_on_scheduler(peak_rss_mb)
    write_bake(grid_out, volume.mapped(), plan, assembled)
    levels = assembled.meta["levels"]
    return {"seconds": wall, "seconds_plan": assembled.meta["seconds_plan"],
            "seconds_hash": assembled.meta["seconds_hash"], "seconds_rows": assembled.meta["seconds_rows"],
            "seconds_levels": assembled.meta["seconds_wall_levels"], "rays": assembled.meta["rays"],
            "levels": len(levels), "step": list(plan.extraction_step), "worker_peaks_mb": worker_peaks,
            "worker_metric_peaks_mb": metric_peak, "scheduler_peak_mb": scheduler_peak,
            "client_peak_mb": peak_rss_mb(), "memory_limits": limits,
            "level_peaks_mb": sorted({(s["pid"], round(s["peak_rss_mb"])) for s in levels})}


def measure(size: int, args) -> dict:
    data = Path(args.data_dir)
    data.mkdir(parents=True, exist_ok=True)
    path = data / f"ct_cube_{size}.npy"
    write_s = 0.0
    if not path.exists():
        print(f"{size}^3: writing the volume ({4 * size**3 / 2**30:.2f} GiB)", flush=True)
        with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:  # its memory is not the client's
            write_s = pool.submit(write_ct_cube, path, size).result()
    (x, y, z), spacing = ct_cube(size)
    origin = (float(x[0]), float(y[0]), float(z[0]))
    logs = data / f"logs_{size}"
    logs.mkdir(exist_ok=True)
    address, procs = start_dask(args.workers, logs, ("--memory-limit", args.memory_limit))
    try:
        load_before = os.getloadavg()[0]
        print(f"{size}^3: baking on {args.workers} workers (memory limit {args.memory_limit} each), "
              f"load {load_before:.1f}", flush=True)
        with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
            r = pool.submit(bake_one, address, str(path), spacing, origin, args.workers,
                            str(data / f"grid_{size}.exr")).result()
        load_after = os.getloadavg()[0]
    finally:
        stop_dask(procs)
        if not args.keep and size >= 1024:
            path.unlink(missing_ok=True)
    volume_mb = 4 * size**3 / 2**20
    peaks = [r["client_peak_mb"], r["scheduler_peak_mb"], *r["worker_peaks_mb"].values()]
    row = {"size": size, "voxels": size**3, "file_gib": round(volume_mb / 1024, 3),
           "step": "x".join(map(str, r["step"])), "levels": r["levels"], "workers": args.workers,
           "memory_limit_gb": round(max(r["memory_limits"].values()) / 1e9, 2),
           "seconds": round(r["seconds"], 1), "seconds_plan": round(r["seconds_plan"], 1),
           "seconds_hash": round(r["seconds_hash"], 1), "seconds_rows": round(r["seconds_rows"], 1),
           "seconds_levels": round(r["seconds_levels"], 1),
           "seconds_assemble": round(r["seconds"] - r["seconds_plan"] - r["seconds_levels"], 1), "mrays": round(r["rays"] / 1e6, 1),
           "peak_worker_mb": round(max(r["worker_peaks_mb"].values())),
           "peak_worker_metric_mb": round(max(r["worker_metric_peaks_mb"].values(), default=0)),
           "peak_client_mb": round(r["client_peak_mb"]), "peak_scheduler_mb": round(r["scheduler_peak_mb"]),
           "write_s": round(write_s, 1), "load_before": round(load_before, 1), "load_after": round(load_after, 1)}
    print(json.dumps(row), flush=True)
    print(f"  per worker peak (VmHWM, MiB): {r['worker_peaks_mb']}; level results' (pid, MiB): {r['level_peaks_mb']}")
    verdict = ("no process held it (every peak under half its bytes)" if max(peaks) < 0.5 * volume_mb
               else "a process may have held it" if volume_mb >= 1024
               else "too small a volume to tell from a process's own baseline")
    print(f"  the largest process peaked at {max(peaks):.0f} MiB, the volume is {volume_mb:.0f} MiB: {verdict}",
          flush=True)
    return row


def chart(rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v = np.array([r["voxels"] for r in rows], float)
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.loglog(v, [r["seconds"] for r in rows], "o-", label="whole bake")
    a.loglog(v, [r["seconds_plan"] for r in rows], "s--", label="read, hash, block mean, plan")
    a.loglog(v, [r["seconds_levels"] for r in rows], "^--", label="level sets")
    a.loglog(v, [r["seconds_assemble"] for r in rows], "v:", label="assemble")
    a.set_xlabel("samples")
    a.set_ylabel("wall seconds")
    loads = [r["load_before"] for r in rows]
    a.set_title(f"Dask bake, defaults, {rows[0]['workers']} workers (load {min(loads):.0f}-{max(loads):.0f} on 2 cores)",
                fontsize=9)
    a.legend(fontsize=8)
    b.loglog(v, [r["peak_worker_mb"] for r in rows], "o-", label="largest worker (VmHWM)")
    b.loglog(v, [r["peak_client_mb"] for r in rows], "s-", label="client (VmHWM)")
    b.loglog(v, 4 * v / 2**20, "k:", label="the volume's float32 bytes")
    b.axhline(rows[0]["memory_limit_gb"] * 1e9 / 2**20, color="r", ls="--", label="worker memory limit")
    b.set_xlabel("samples")
    b.set_ylabel("peak resident MiB")
    b.set_title("memory per process")
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="256,512,1024")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--memory-limit", default="4GB")
    ap.add_argument("--data-dir", default="/tmp/illumgrid-dask-scale")
    ap.add_argument("--keep", action="store_true", help="keep the 1024^3 volume file (4 GiB)")
    ap.add_argument("--csv", default=str(DOCS / "scale_out.csv"))
    ap.add_argument("--png", default=str(DOCS / "scale_out.png"))
    args = ap.parse_args()
    if not DASK.exists():
        sys.exit(f"the dask command line ({DASK}) is not installed")
    rows = [measure(int(s), args) for s in args.sizes.split(",")]
    with open(args.csv, "w", newline="") as fh:
        w = csv.DictWriter(fh, FIELDS)
        w.writeheader()
        w.writerows(rows)
    chart(rows, Path(args.png))
    print(f"wrote {args.csv} and {args.png}")


if __name__ == "__main__":
    main()
