"""Who runs the tasks of the job store: worker processes that claim, compute and complete them.

A `Runner` is the seam between the service and where the bake runs. `LocalRunner` (the default)
keeps `workers` child processes alive, each running `worker_loop`: claim a task from the `Store`,
heartbeat its lease from a thread, compute it (`compute_task`: `illuminate_level`, or `assemble` +
`write_bake`, writing the result atomically into the job folder) and mark the task done. A worker
whose heartbeat is refused (the job was cancelled, or its lease was taken over) exits at once, so
cancelled work stops within a heartbeat interval; the supervisor then starts a fresh worker.
`service.dask_runner.DaskRunner` (`serve(scheduler=...)`) runs the same `compute_task` (in
`service.tasks`) on a Dask cluster instead.

The database can fail for a while (locked by another process past the busy timeout, a full disk):
the supervisor, a worker's claim, its heartbeat and its reports to the store log the error, back
off and try again. A worker whose heartbeat keeps failing until its lease has run out exits
(`EXIT_LEASE_LOST`), since another worker may hold the task by then; its claim is handed back
without counting against the task.
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path

from illumgrid.service.config import DB_BUSY_TIMEOUT_S, LEASE_SECONDS
from illumgrid.service.records import Claim, StoreError
from illumgrid.service.store import Store
from illumgrid.service.tasks import RunnerError, compute_task, load_job, release_dead_holders, worker_name

_log = logging.getLogger("illumgrid.runner")

# What a store call raises while the database is unusable for a while (locked, disk full, I/O).
STORE_ERRORS = (sqlite3.Error, StoreError, OSError)

# Exit status of a worker that gave up its task because it could not renew the lease (EX_TEMPFAIL).
EXIT_LEASE_LOST = 75


def backoff_seconds(failures: int, first_s: float, most_s: float = 5.0) -> float:
    """Wait before the next try after `failures` (>= 1) failures in a row: doubling, capped."""
    return min(most_s, first_s * 2.0 ** (max(failures, 1) - 1))


class LocalRunner:
    """`workers` worker processes on this machine, restarted when they die.

    Parameters
    ----------
    data_dir : path
        The store's folder.
    workers : int
        Processes to keep running.
    lease_seconds : float
        Lease of a claim; heartbeats come every third of it (at most every half second).
    poll_seconds : float
        How often an idle worker asks for a task.
    busy_timeout_s : float
        How long a write of the supervisor or a worker waits for another process's lock on the
        database before it fails (and is tried again later).
    """

    def __init__(self, data_dir: str | os.PathLike, *, workers: int = 2, lease_seconds: float = LEASE_SECONDS,
                 poll_seconds: float = 0.1, busy_timeout_s: float = DB_BUSY_TIMEOUT_S):
        if workers < 0:
            raise RunnerError(f"workers must be >= 0, got {workers}")
        self.data_dir = Path(data_dir)
        self.n_workers = int(workers)
        self.lease_seconds = float(lease_seconds)
        self.poll_seconds = float(poll_seconds)
        self.busy_timeout_s = float(busy_timeout_s)
        self._procs: list[subprocess.Popen | None] = [None] * self.n_workers
        self._restarts = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    @property
    def workers_configured(self) -> int:
        return self.n_workers

    @property
    def restarts(self) -> int:
        return self._restarts

    def worker_pids(self) -> list[int]:
        """Process ids of the workers running now."""
        with self._lock:
            return [p.pid for p in self._procs if p is not None and p.poll() is None]

    def workers_alive(self) -> int:
        return len(self.worker_pids())

    def _spawn(self) -> subprocess.Popen:
        # the same interpreter, so the same installed illumgrid: no path of ours to add
        return subprocess.Popen(
            [sys.executable, "-m", "illumgrid.service.runner", "--data-dir", str(self.data_dir),
             "--lease", str(self.lease_seconds), "--poll", str(self.poll_seconds),
             "--busy-timeout", str(self.busy_timeout_s), "--parent", str(os.getpid())])

    def _store(self) -> Store:
        return Store(self.data_dir, lease_seconds=self.lease_seconds,
                     busy_timeout_s=self.busy_timeout_s)

    def start(self) -> None:
        release_dead_holders(self._store())
        with self._lock:
            for n in range(self.n_workers):
                self._procs[n] = self._spawn()
        self._thread = threading.Thread(target=self._supervise, name="illumgrid-supervisor",
                                        daemon=True)
        self._thread.start()

    def _supervise(self) -> None:
        """Restart dead workers and requeue their tasks, until `stop`; no store failure ends it."""
        store: Store | None = None
        born = [time.monotonic()] * self.n_workers
        quick_deaths = [0] * self.n_workers
        due = [0.0] * self.n_workers
        dead: dict[str, bool] = {}  # holder name of a dead worker -> whether its claim counts
        failures, retry_at = 0, 0.0
        while not self._stop.wait(0.2):
            now = time.monotonic()
            with self._lock:
                for n, p in enumerate(self._procs):
                    if self._stop.is_set():
                        break
                    if p is not None and p.poll() is not None:
                        # A claim lost to a worker that died counts, so a task that kills every
                        # worker ends as a failed job; one given up for a lost lease does not.
                        dead[worker_name(p.pid)] = p.returncode != EXIT_LEASE_LOST
                        quick_deaths[n] = quick_deaths[n] + 1 if now - born[n] < 3.0 else 0
                        # A worker that cannot even start (broken install) is retried ever slower.
                        due[n] = now + (min(30.0, 0.5 * 2 ** quick_deaths[n]) if quick_deaths[n] > 1 else 0.0)
                        self._procs[n] = None
                        self._restarts += 1
                    if self._procs[n] is None and now >= due[n]:
                        try:
                            self._procs[n] = self._spawn()
                        except OSError as e:  # out of processes or memory: try again later
                            _log.warning("could not start a worker (%s); trying again in 1 s", e)
                            due[n] = now + 1.0
                            continue
                        born[n] = now
            if not dead or now < retry_at:
                continue
            # Their leases would expire anyway; requeueing now saves the wait. The workers are
            # restarted above whether or not the database takes the requeue now.
            try:
                store = store or self._store()
                for name in list(dead):
                    store.release(name, count_attempt=dead[name])
                    del dead[name]
                failures = 0
            except Exception as e:  # noqa: BLE001 - the supervisor must outlive any store failure
                failures += 1
                wait = backoff_seconds(failures, 0.25)
                retry_at = now + wait
                _log.warning("could not requeue the tasks of %d dead worker(s) (%s: %s); trying"
                             " again in %.2f s", len(dead), type(e).__name__, e, wait)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop every worker (SIGTERM, then SIGKILL) and requeue what they held."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        store = None
        with self._lock:
            procs = [p for p in self._procs if p is not None]
            for p in procs:
                if p.poll() is None:
                    p.terminate()
            deadline = time.monotonic() + timeout
            for p in procs:
                try:
                    p.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
                try:
                    store = store or self._store()
                    store.release(worker_name(p.pid), count_attempt=False)
                except STORE_ERRORS as e:  # the next start requeues what dead holders held
                    _log.warning("could not requeue the tasks of worker %s (%s)", p.pid, e)
            self._procs = [None] * self.n_workers


# ----------------------------------------------------------------------------- the worker process

class _JobCache:
    """The last job's volume and plan, kept between its tasks."""

    def __init__(self):
        self.job_id = None
        self.volume = None
        self.plan = None

    def get(self, store: Store, job_id: str):
        if job_id != self.job_id:
            self.volume, self.plan = load_job(store.files(job_id), store.get_job(job_id).plan)
            self.job_id = job_id
        return self.volume, self.plan


def run_task(store: Store, claim: Claim, cache: _JobCache, *, retry_s: float = 15.0) -> None:
    """Compute the claimed task, write its result file atomically and mark it done.

    The computation raising fails the task and its job. A store that cannot take the report is
    tried again for `retry_s` seconds; after that the task is left to its lease, which runs out and
    requeues it (a level result already on disk is reused, not recomputed).
    """
    try:
        volume, plan = cache.get(store, claim.job_id)
        outcome = compute_task(store.files(claim.job_id), volume, plan, claim.idx)
    except Exception as e:  # noqa: BLE001 - any failure of the bake fails the job, not the worker
        traceback.print_exc()
        reason = f"{type(e).__name__}: {e}"
        report, what = (lambda: store.fail(claim, reason)), "the failure"
    else:
        report, what = (lambda: store.complete(claim, **outcome.fields())), "the result"
    deadline = time.monotonic() + retry_s
    failures = 0
    while True:
        try:
            report()
            return
        except STORE_ERRORS as e:
            failures += 1
            wait = backoff_seconds(failures, 0.1)
            if time.monotonic() + wait > deadline:
                _log.warning("could not record %s of %s (%s); its lease will run out and requeue it",
                             what, claim, e)
                return
            _log.warning("recording %s of %s failed (%s); trying again in %.2f s", what, claim, e, wait)
            time.sleep(wait)


def _heartbeat(store: Store, claim: Claim, done: threading.Event, interval: float,
               lease_seconds: float) -> None:
    renewed = time.monotonic()  # the lease runs at least lease_seconds from here
    while not done.wait(interval):
        tried = time.monotonic()
        try:
            held = store.heartbeat(claim)
        except STORE_ERRORS as e:
            if time.monotonic() >= renewed + lease_seconds:
                # The lease has run out: another worker may hold the task by now, so stop computing.
                print(f"heartbeat of {claim} failed until its lease ran out ({e}); giving the task up",
                      file=sys.stderr, flush=True)
                os._exit(EXIT_LEASE_LOST)
            _log.warning("heartbeat of %s failed (%s); trying again", claim, e)
            continue
        if not held:
            # Cancelled or taken over: stop the computation now; the supervisor starts a new worker.
            os._exit(0)
        renewed = tried


def _watch_parent(parent: int) -> None:
    while True:
        if os.getppid() != parent:
            os._exit(0)
        time.sleep(0.5)


def worker_loop(data_dir: str | os.PathLike, *, lease_seconds: float = LEASE_SECONDS,
                poll_seconds: float = 0.1, busy_timeout_s: float = DB_BUSY_TIMEOUT_S,
                stop: threading.Event | None = None) -> None:
    """Claim and run tasks until `stop` is set (forever in a worker process).

    A worker process only: a heartbeat that fails until the lease runs out ends the process.
    """
    store = Store(data_dir, lease_seconds=lease_seconds, busy_timeout_s=busy_timeout_s)
    me = worker_name(os.getpid())
    cache = _JobCache()
    interval = min(0.5, lease_seconds / 3)
    stop = stop or threading.Event()
    failures = 0
    while not stop.is_set():
        try:
            claim = store.claim(me)
        except STORE_ERRORS as e:
            failures += 1
            wait = backoff_seconds(failures, poll_seconds)
            _log.warning("claiming a task failed (%s: %s); trying again in %.2f s",
                         type(e).__name__, e, wait)
            stop.wait(wait)
            continue
        failures = 0
        if claim is None:
            stop.wait(poll_seconds)
            continue
        done = threading.Event()
        beat = threading.Thread(target=_heartbeat, args=(store, claim, done, interval, lease_seconds),
                                daemon=True)
        beat.start()
        try:
            # Retried past the lease: while the database is down the heartbeat decides first.
            run_task(store, claim, cache, retry_s=4 * lease_seconds)
        finally:
            done.set()
            beat.join()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="an illumgrid worker process")
    ap.add_argument("--data-dir", required=True)
    ap.add_argument("--lease", type=float, default=LEASE_SECONDS)
    ap.add_argument("--poll", type=float, default=0.1)
    ap.add_argument("--busy-timeout", type=float, default=DB_BUSY_TIMEOUT_S)
    ap.add_argument("--parent", type=int, help="exit when this process is no longer our parent")
    args = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))
    # Ctrl-C in the terminal reaches the workers too: leave as kill -9 would (the lease lapses and
    # the task is claimed again), without a traceback
    signal.signal(signal.SIGINT, lambda *_: os._exit(130))
    if args.parent:
        threading.Thread(target=_watch_parent, args=(args.parent,), daemon=True).start()
    import illumgrid.worker.formats  # noqa: F401 - import the bake before claiming, not while holding a lease
    import illumgrid.worker.bake  # noqa: F401
    worker_loop(args.data_dir, lease_seconds=args.lease, poll_seconds=args.poll,
                busy_timeout_s=args.busy_timeout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
