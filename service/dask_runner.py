"""Scale-out: the store's tasks run on a Dask distributed cluster (`serve(scheduler=...)`).

The SQLite store stays the only source of truth. `DaskRunner` runs one thread in the server: it
claims claimable tasks from the store (each claim under its own holder name), submits each to the
cluster as `illuminate_task(job_dir, plan_json, k)` or `assemble_task(job_dir, plan_json)` (pure
functions that read the job folder and write their result file into it atomically), keeps the
leases alive by heartbeats while the futures run, and marks a task done when its future finishes.

Failures:
- A worker that dies mid-task: Dask itself reruns the task elsewhere (up to the scheduler's
  `distributed.scheduler.allowed-failures`, default 3). When Dask gives up (`KilledWorker`) the
  task is requeued in the store with the claim counted, so it is claimed and resubmitted again,
  and a task that kills every worker ends, after the store's `max_attempts`, as a failed job.
- A future lost without an answer (the scheduler restarted, the connection dropped): requeued
  without counting, then resubmitted.
- The task raised: the task and its job fail with the reason, as with local workers.
- The server restarts: tasks its dead predecessor held are requeued (`release_dead_holders`) and
  resubmitted; level sets the store has as done are never resubmitted, and one whose file is
  already on disk is read back, not recomputed.
- Cancel: a cancelled job's heartbeats are refused, so its futures are cancelled; queued ones never
  start, one already running finishes its level set on its worker and its result is dropped.

The job folder (`<data_dir>/jobs/<id>/`) must be on a file system every Dask worker can read and
write at the same absolute path as the server (NFS, a cluster file system, or one machine), and
every worker must be able to import this package (`pip install` it in the workers' environment).
A level set's task keeps only the volume it is extracted from (the block mean at the plan's
step, read from the normalised file slab by slab), the assembly the volume memory-mapped.

`bake_file` bakes a volume file (a .npy too big for any one process) on a cluster without the
service: the workers read it in slabs, nothing holds it whole (docs/scale-out.md).
"""
from __future__ import annotations

import os
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable
from urllib.parse import urlsplit

from illumgrid.service.config import LEASE_SECONDS
from illumgrid.service.records import ASSEMBLE, Claim, JobFiles
from illumgrid.service.store import Store
from illumgrid.service.tasks import (
    JobGoneError,
    RunnerError,
    TaskOutcome,
    compute_task,
    release_dead_holders,
    worker_name,
)
from illumgrid.worker.bake import (BakePlan, BakeSettings, bake_geometry, costliest_first,
                                   extraction_volume, illuminate_level, plan_bake)
from illumgrid.worker.driver import bake_to_tolerance
from illumgrid.worker.formats import load_normalised
from illumgrid.worker.formats.volumefile import NpyVolume, VolumeFileError, join_rows, row_ranges
from illumgrid.worker.levelset import extraction_source
from illumgrid.worker.rounds import Budget

LOCAL_CLUSTER = "local"


# ----------------------------------------------------------------------------- on the workers

_cache_lock = threading.Lock()
_cached: dict = {}  # per kind of task ("level", "whole"): (the file's identity, its volume)


def _job_inputs(job_dir: Path, plan_json: str, *, level: bool):
    """The job's volume as its task needs it (`_job_volume`) and its plan; the last job's volume
    of each kind is kept per worker process."""
    files = JobFiles(job_dir)
    if not files.root.is_dir():
        raise JobGoneError(f"the job folder {files.root} is gone")
    plan = BakePlan.from_json(plan_json)
    kind = "level" if level else "whole"
    try:
        st = files.volume_npy.stat()
        key = (str(files.volume_npy), st.st_mtime_ns, st.st_size, tuple(plan.extraction_step))
    except FileNotFoundError:
        key = None
    with _cache_lock:
        held = _cached.get(kind)
    volume = held[1] if held is not None and key is not None and held[0] == key else None
    if volume is None:
        volume = _job_volume(files, plan, level=level)
        with _cache_lock:
            _cached[kind] = (key, volume)
    return files, volume, plan


def _job_volume(files: JobFiles, plan, *, level: bool):
    """The job's volume without the whole of it in this process's memory.

    A level set's task gets the volume it is extracted from (`worker.bake.extraction_volume`:
    the block mean at the plan's step), made slab by slab from the normalised file read in place;
    the assembly and previews get the whole volume memory-mapped (they read it only at the
    grid's points). A file that cannot be read in place is loaded whole.
    """
    try:
        stored = NpyVolume.open(files.volume_npy, plan.volume_spacing, plan.volume_origin)
    except VolumeFileError:
        # raises, naming the file, if it is unreadable
        volume = load_normalised(files.volume_npy, plan.volume_spacing, plan.volume_origin)
        return extraction_volume(volume, plan) if level else volume
    if not level:
        return stored.mapped()
    coarse, _ = stored.block_mean(plan.extraction_step)
    return extraction_source(coarse, plan.extraction_step)


def illuminate_task(job_dir: str, plan_json: str, k: int) -> TaskOutcome:
    """Illuminate level set `k` of a job on a Dask worker; writes `levels/level_<k>.npz` atomically.

    Parameters
    ----------
    job_dir : str
        Absolute path of the job folder, the same on the server and every worker.
    plan_json : str
        The job's `BakePlan.to_json()`.
    k : int
        Level index k >= 0 (past ``len(plan.isovalues)``: a later round's of a bake to a tolerance,
        `service.tasks.round_of_level`), or a preview round's (negative) task index.

    Returns
    -------
    TaskOutcome
        Seconds, rays and the log line; the server reports it to the store.
    """
    files, volume, plan = _job_inputs(Path(job_dir), plan_json, level=int(k) >= 0)
    return compute_task(files, volume, plan, int(k))


def assemble_task(job_dir: str, plan_json: str) -> TaskOutcome:
    """Assemble a job's grid from its level files on a Dask worker; writes `grid.exr` atomically."""
    files, volume, plan = _job_inputs(Path(job_dir), plan_json, level=False)
    return compute_task(files, volume, plan, ASSEMBLE)


# ----------------------------------------------------------------------------- a volume file

def bake_file(client, volume, settings=None, *, tolerance: float | None = None, budget: Budget = Budget(),
              rows: int | None = None, progress: Callable[[str, int, int], None] | None = None):
    """Bake a volume file on a Dask cluster; no process holds more of it than a slab.

    The workers read the file in slabs of z planes and return their rows of the block mean the
    level sets are extracted from (and the slabs' value ranges) while this process hashes the
    file, slab by slab; the plan comes from those (`worker.bake.plan_bake` given them, equal to
    its plan of the volume in memory for uniform or explicit isovalues). Every worker then
    receives the block mean alone (at most about ``(2 x grid resolution)^3`` samples) and lights
    the level sets handed to it, costliest first. The rest is the bake driver's
    (`worker.driver.bake_to_tolerance`, its level sets traced on the cluster): this process
    assembles the grid with its error estimate, reading the whole volume through a memory map only
    at the grid's points, and with a `tolerance` runs the later rounds on the cluster too.

    Parameters
    ----------
    client : distributed.Client
        Its workers read `volume.path` at that same path.
    volume : worker.formats.volumefile.NpyVolume
        The volume: a C-order float32 .npy, placed in the world.
    settings : worker.bake.BakeSettings, optional
    tolerance, budget : optional
        Rounds to a tolerance within a budget, as `worker.driver.bake_to_tolerance`.
    rows : int, optional
        Block-mean rows (z) per reading task; default about 64 MiB of the file each.
    progress : callable, optional
        ``progress(stage, done, total)`` after each task, stage ``"rows"``, ``"levels"`` or
        ``"assemble"``.

    Returns
    -------
    (BakePlan, Assembled)
        As `worker.driver.bake`: the same grid as a bake of the volume in memory. The meta has
        ``seconds_plan`` (reading, hashing, planning; of which ``seconds_hash`` until this
        process has hashed the file, ``seconds_rows`` until the workers' rows are in),
        ``seconds_wall_levels``, ``seconds_total`` and ``processes`` (the cluster's workers).
    """
    from distributed import as_completed

    say = progress or (lambda *_: None)
    t0 = time.perf_counter()
    settings = settings or BakeSettings()
    _, step = bake_geometry(volume.mapped(), settings)
    ranges = row_ranges(volume.shape_zyx, step, rows)
    reads = [client.submit(_coarse_rows, volume, step, a, b, pure=False) for a, b in ranges]
    volume_hash = volume.content_hash()  # here, while the workers read their slabs
    t_hash = time.perf_counter() - t0
    for i, _ in enumerate(as_completed(reads), 1):
        say("rows", i, len(reads))
    coarse, summary = join_rows(client.gather(reads))
    del reads
    t_rows = time.perf_counter() - t0
    plan = plan_bake(volume.mapped(), settings, summary=summary, coarse=coarse, volume_hash=volume_hash)
    source = extraction_source(coarse, step)
    t_plan = time.perf_counter() - t0

    shared = client.scatter(source, broadcast=True, hash=False)

    def on_cluster(p) -> list:
        """Every level set of plan `p` traced on the workers, costliest first; in level order."""
        n, plan_json = len(p.isovalues), p.to_json()
        order = costliest_first(source, p, list(range(n)))
        levels = [client.submit(_level, shared, plan_json, k, priority=n - i, pure=False)
                  for i, k in enumerate(order)]
        for i, _ in enumerate(as_completed(levels), 1):
            say("levels", i, n)
        return sorted(client.gather(levels), key=lambda r: r.index)

    out = bake_to_tolerance(volume.mapped(), settings, tolerance=tolerance, budget=budget, plan=plan,
                            illuminate=on_cluster)
    say("assemble", 1, 1)
    assembled = out.assembled
    assembled.meta.update(seconds_hash=t_hash, seconds_rows=t_rows, seconds_plan=t_plan,
                          seconds_total=time.perf_counter() - t0,
                          processes=len(client.scheduler_info(n_workers=-1).get("workers", {})))
    return out.plan, assembled


def _coarse_rows(volume, step, a: int, b: int):
    return volume.coarse_rows(step, a, b)


def _level(source, plan_json: str, k: int):
    return illuminate_level(source, BakePlan.from_json(plan_json), k)


# ----------------------------------------------------------------------------- in the server

@dataclass
class _InFlight:
    claim: Claim
    future: object  # distributed.Future


def check_scheduler_address(scheduler: str, timeout: float = 5.0) -> None:
    """Raise `RunnerError` unless `scheduler` is `"local"` or a `tcp://HOST:PORT` that accepts."""
    if scheduler == LOCAL_CLUSTER:
        return
    parts = urlsplit(scheduler if "://" in scheduler else f"tcp://{scheduler}")
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme not in ("tcp", "tls") or not parts.hostname or port is None:
        raise RunnerError(f"--scheduler wants tcp://HOST:PORT (or 'local'), got {scheduler!r}")
    try:
        with socket.create_connection((parts.hostname, port), timeout=timeout):
            pass
    except OSError as e:
        raise RunnerError(f"no Dask scheduler answers at {scheduler}: {e}") from None


class DaskRunner:
    """The store's tasks on a Dask cluster: a scheduler at `scheduler`, or an embedded one.

    Parameters
    ----------
    data_dir : path
        The store's folder, on a file system every Dask worker reads and writes at this same
        absolute path.
    scheduler : str
        `tcp://HOST:PORT` of a running `dask scheduler`, or `"local"` for an embedded
        `LocalCluster` of `workers` processes of one thread each.
    workers : int
        Worker processes of the embedded cluster (ignored with a remote scheduler).
    lease_seconds : float
        Lease of a claim in the store; heartbeats come every third of it (at most every 0.5 s).
    poll_seconds : float
        How often the server looks for new tasks when no future has finished.
    prefetch : int
        Tasks kept submitted per worker beyond its threads, so a worker never waits for the
        server between two tasks.
    """

    def __init__(self, data_dir: str | os.PathLike, scheduler: str, *, workers: int = 2,
                 lease_seconds: float = LEASE_SECONDS, poll_seconds: float = 0.1, prefetch: int = 1):
        check_scheduler_address(scheduler)
        if scheduler == LOCAL_CLUSTER and workers < 1:
            raise RunnerError(f"an embedded Dask cluster wants workers >= 1, got {workers}")
        self.data_dir = Path(data_dir).resolve()
        self.scheduler = scheduler
        self.n_local = int(workers)
        self.lease_seconds = float(lease_seconds)
        self.poll_seconds = float(poll_seconds)
        self.prefetch = int(prefetch)
        self.client = None
        self.cluster = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._serial = 0
        self._seen_workers: set[str] = set()
        self._workers_lost = 0
        self._resubmitted = 0
        self._result_timeout = 30.0

    # ------------------------------------------------------------------ the Runner interface
    @property
    def workers_configured(self) -> int:
        return self.n_local if self.cluster is not None else self.workers_alive()

    def workers_alive(self) -> int:
        return len(self._workers())

    @property
    def restarts(self) -> int:
        """Dask workers that left the cluster while this server ran."""
        return self._workers_lost

    @property
    def resubmitted(self) -> int:
        """Tasks requeued and resubmitted because Dask gave up on them or lost them."""
        return self._resubmitted

    def start(self) -> None:
        from distributed import Client, LocalCluster

        store = Store(self.data_dir, lease_seconds=self.lease_seconds)
        release_dead_holders(store)
        try:
            if self.scheduler == LOCAL_CLUSTER:
                self.cluster = LocalCluster(n_workers=self.n_local, threads_per_worker=1,
                                            processes=True, dashboard_address=None)
                self.client = Client(self.cluster)
            else:
                self.client = Client(self.scheduler, timeout="20s")
        except OSError as e:
            raise RunnerError(f"cannot connect to the Dask scheduler {self.scheduler}: {e}") from None
        self._thread = threading.Thread(target=self._run, args=(store,), name="illumgrid-dask",
                                        daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop submitting, cancel the futures, requeue their tasks, close the client."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout + 10)
        if self.client is not None:
            self.client.close(timeout=timeout)
        if self.cluster is not None:
            self.cluster.close(timeout=timeout)

    # ------------------------------------------------------------------ the loop
    def _workers(self) -> dict:
        if self.client is None:
            return {}
        try:
            return self.client.scheduler_info(n_workers=-1).get("workers", {})
        except Exception:  # noqa: BLE001 - a client between reconnections knows no workers
            return {}

    def _capacity(self) -> int:
        """Tasks to keep submitted: every worker thread busy and `prefetch` more per worker."""
        workers = self._workers()
        now = set(workers)
        self._workers_lost += len(self._seen_workers - now)
        self._seen_workers = now
        return sum(int(w.get("nthreads", 1)) + self.prefetch for w in workers.values())

    def _claim_name(self) -> str:
        self._serial += 1
        return worker_name(os.getpid(), tag=f"dask-{self._serial}")

    def _submit(self, store: Store, claim: Claim) -> _InFlight:
        files = store.files(claim.job_id)
        plan_json = store.get_job(claim.job_id).plan
        # Unique per claim: a resubmission never attaches to a predecessor's key.
        key = f"illumgrid-{claim.job_id}-{claim.idx}-{os.getpid()}-{claim.worker.partition('@')[0]}"
        if claim.is_assemble:
            fut = self.client.submit(assemble_task, str(files.root), plan_json, key=key, retries=0)
        else:
            fut = self.client.submit(illuminate_task, str(files.root), plan_json, claim.idx,
                                     key=key, retries=0)
        fut.add_done_callback(lambda _: self._wake.set())
        return _InFlight(claim, fut)

    def _run(self, store: Store) -> None:
        flights: dict[str, _InFlight] = {}
        interval = min(0.5, self.lease_seconds / 3)
        last_beat = last_capacity = 0.0
        capacity = 0
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now - last_capacity >= 0.5:
                    capacity, last_capacity = self._capacity(), now
                while len(flights) < capacity and not self._stop.is_set():
                    claim = store.claim(self._claim_name())
                    if claim is None:
                        break
                    try:
                        flights[claim.worker] = self._submit(store, claim)
                    except Exception as e:  # noqa: BLE001 - e.g. the plan file is unreadable
                        store.fail(claim, f"{type(e).__name__}: {e}")
                for name in [n for n, f in flights.items() if f.future.done()]:
                    self._finish(store, flights.pop(name))
                if time.monotonic() - last_beat >= interval:
                    last_beat = time.monotonic()
                    # Refused: the job was cancelled (or the lease lost): drop the work on the cluster.
                    for name in [n for n, f in flights.items() if not store.heartbeat(f.claim)]:
                        flights.pop(name).future.cancel()
                self._wake.wait(self.poll_seconds)
                self._wake.clear()
        finally:
            for f in flights.values():
                f.future.cancel()
                store.release(f.claim.worker, count_attempt=False)

    def _finish(self, store: Store, f: _InFlight) -> None:
        """Report a finished future to the store: done, failed, or requeued for resubmission."""
        try:
            self._report(store, f, f.future.status)
        finally:
            f.future.release()  # the cluster forgets the key and the result it held

    def _report(self, store: Store, f: _InFlight, status: str) -> None:
        from distributed import KilledWorker

        if status == "finished":
            try:
                outcome = f.future.result(timeout=self._result_timeout)
            except Exception:  # noqa: BLE001 - the worker holding it died: the file may be there
                store.release(f.claim.worker, count_attempt=False)
                self._resubmitted += 1
                return
            store.complete(f.claim, **outcome.fields())
        elif status == "error":
            e = f.future.exception()
            if isinstance(e, KilledWorker):
                # Dask reran it on `allowed-failures` workers that all died: count the claim and
                # let the store decide whether it deserves another go.
                store.release(f.claim.worker, count_attempt=True)
                self._resubmitted += 1
            else:
                store.fail(f.claim, f"{type(e).__name__}: {e}")
        else:  # cancelled or lost without our asking: the scheduler restarted or forgot it
            store.release(f.claim.worker, count_attempt=False)
            self._resubmitted += 1
