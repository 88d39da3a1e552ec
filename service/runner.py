"""Who runs the tasks of the job store: worker processes that claim, compute and complete them.

A `Runner` is the seam between the service and where the bake runs. `LocalRunner` (the default)
keeps `workers` child processes alive, each running `worker_loop`: claim a task from the `Store`,
heartbeat its lease from a thread, compute it (`compute_task`: `illuminate_level`, or `assemble` +
`write_bake`, writing the result atomically into the job folder) and mark the task done. A worker
whose heartbeat is refused (the job was cancelled, or its lease was taken over) exits at once, so
cancelled work stops within a heartbeat interval; the supervisor then starts a fresh worker.
`service.dask_runner.DaskRunner` (`serve(scheduler=...)`) runs the same `compute_task` on a Dask
cluster instead.
"""
from __future__ import annotations

import argparse
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from service.store import ASSEMBLE, Claim, JobFiles, Store

_REPO_ROOT = Path(__file__).resolve().parent.parent


class RunnerError(RuntimeError):
    """The runner cannot start or is asked for something it does not offer."""


class Runner(Protocol):
    """Where tasks run. `start` begins pulling tasks from the store, `stop` ends it."""

    def start(self) -> None: ...

    def stop(self) -> None: ...

    @property
    def workers_configured(self) -> int: ...

    def workers_alive(self) -> int: ...

    @property
    def restarts(self) -> int: ...


def worker_name(pid: int, tag: str | None = None) -> str:
    """The name under which process `pid` of this machine holds leases: `[tag@]host:pid`.

    A process holding several tasks at once (the Dask runner) gives each claim its own `tag`, so
    one task can be requeued without the others.
    """
    name = f"{socket.gethostname()}:{pid}"
    return f"{tag}@{name}" if tag else name


def release_dead_holders(store: Store) -> int:
    """Requeue tasks held by processes of this machine that are gone (a killed server or worker).

    Their claims count as attempts. Returns how many tasks were requeued.
    """
    n = 0
    for name in store.holders():
        host, _, pid = name.rpartition("@")[2].rpartition(":")
        if host == socket.gethostname() and pid.isdigit() and not _pid_alive(int(pid)):
            n += store.release(name, count_attempt=True)
    return n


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
    """

    def __init__(self, data_dir: str | os.PathLike, *, workers: int = 2, lease_seconds: float = 15.0,
                 poll_seconds: float = 0.1):
        if workers < 0:
            raise RunnerError(f"workers must be >= 0, got {workers}")
        self.data_dir = Path(data_dir)
        self.n_workers = int(workers)
        self.lease_seconds = float(lease_seconds)
        self.poll_seconds = float(poll_seconds)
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
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(_REPO_ROOT), env.get("PYTHONPATH")]))
        return subprocess.Popen(
            [sys.executable, "-m", "service.runner", "--data-dir", str(self.data_dir),
             "--lease", str(self.lease_seconds), "--poll", str(self.poll_seconds),
             "--parent", str(os.getpid())],
            env=env, cwd=str(_REPO_ROOT))

    def start(self) -> None:
        release_dead_holders(Store(self.data_dir, lease_seconds=self.lease_seconds))
        with self._lock:
            for n in range(self.n_workers):
                self._procs[n] = self._spawn()
        self._thread = threading.Thread(target=self._supervise, name="illumgrid-supervisor",
                                        daemon=True)
        self._thread.start()

    def _supervise(self) -> None:
        store = Store(self.data_dir, lease_seconds=self.lease_seconds)
        born = [time.monotonic()] * self.n_workers
        quick_deaths = [0] * self.n_workers
        due = [0.0] * self.n_workers
        while not self._stop.wait(0.2):
            now = time.monotonic()
            with self._lock:
                for n, p in enumerate(self._procs):
                    if self._stop.is_set():
                        break
                    if p is not None and p.poll() is not None:
                        # Its lease would expire anyway; requeueing now saves the wait. The claim
                        # still counts, so a task that kills every worker ends as a failed job.
                        store.release(worker_name(p.pid), count_attempt=True)
                        quick_deaths[n] = quick_deaths[n] + 1 if now - born[n] < 3.0 else 0
                        # A worker that cannot even start (broken install) is retried ever slower.
                        due[n] = now + (min(30.0, 0.5 * 2 ** quick_deaths[n]) if quick_deaths[n] > 1 else 0.0)
                        self._procs[n] = None
                        self._restarts += 1
                    if self._procs[n] is None and now >= due[n]:
                        self._procs[n] = self._spawn()
                        born[n] = now

    def stop(self, timeout: float = 5.0) -> None:
        """Stop every worker (SIGTERM, then SIGKILL) and requeue what they held."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        store = Store(self.data_dir, lease_seconds=self.lease_seconds)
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
                store.release(worker_name(p.pid), count_attempt=False)
            self._procs = [None] * self.n_workers


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def make_runner(data_dir: str | os.PathLike, *, workers: int = 2, scheduler: str | None = None,
                lease_seconds: float = 15.0) -> Runner:
    """The runner for `serve`: local worker processes, or a Dask cluster.

    Parameters
    ----------
    data_dir : path
        The store's folder. With a Dask scheduler it must be on a file system every Dask worker
        reads and writes at the same absolute path.
    workers : int
        Local worker processes; with `scheduler="local"`, the embedded cluster's worker processes.
    scheduler : str or None
        None: local worker processes (the default). `tcp://HOST:PORT`: the Dask scheduler whose
        workers run the tasks. `"local"`: an embedded Dask `LocalCluster` of `workers` processes.
    lease_seconds : float
        Task lease in the store.
    """
    if scheduler:
        from service.dask_runner import DaskRunner

        return DaskRunner(data_dir, scheduler, workers=workers, lease_seconds=lease_seconds)
    return LocalRunner(data_dir, workers=workers, lease_seconds=lease_seconds)


# ----------------------------------------------------------------------------- the worker process

class JobGoneError(FileNotFoundError):
    """The job's folder is gone (the job was deleted): its task's result has nowhere to go."""


@dataclass(frozen=True)
class TaskOutcome:
    """What a computed task reports to the store: `Store.complete(claim, **outcome.fields())`.

    Attributes
    ----------
    seconds : float
        Seconds the computation took (wall clock, in the process that ran it).
    rays : int
        Rays traced.
    message : str
        The job log's line for the task.
    data : dict
        Figures for the log line (points, rays, timings).
    """

    seconds: float
    rays: int
    message: str
    data: dict = field(default_factory=dict)

    def fields(self) -> dict:
        return dict(seconds=self.seconds, rays=self.rays, message=self.message, data=self.data)


def _atomic_tmp(path: Path) -> Path:
    # Unique per call: two holders of one task (an orphan and its successor) may share a process.
    return path.with_name(f".{path.stem}.{os.getpid()}.{secrets.token_hex(4)}.tmp{path.suffix}")


def compute_task(files: JobFiles, volume, plan, idx: int) -> TaskOutcome:
    """Compute task `idx` of a job (level set `idx`, or `ASSEMBLE`) and write its result file.

    A pure function of the job folder's inputs: level set `k` is written to `files.level_npz(k)`,
    the assemble task's grid to `files.grid_exr`, each atomically (temporary file, then rename),
    so a reader sees the whole file or none. A level set whose file already exists (its previous
    holder died before reporting) is read back, not recomputed.

    Parameters
    ----------
    files : JobFiles
        The job's folder; it must exist.
    volume : worker.volume.Volume
        The job's normalised volume (world xyz spacing and origin).
    plan : worker.bake.BakePlan
        The job's plan.
    idx : int
        Level index k >= 0, or `ASSEMBLE` (-1).

    Raises
    ------
    JobGoneError
        The job's folder is gone (deleted while the task ran).
    """
    from worker.bake import LevelResult, assemble, illuminate_level, write_bake

    if not files.root.is_dir():
        raise JobGoneError(f"the job folder {files.root} is gone")
    t0 = time.perf_counter()
    if idx == ASSEMBLE:
        results = [LevelResult.load(files.level_npz(k)) for k in range(len(plan.isovalues))]
        assembled = assemble(volume, plan, results)
        tmp = _atomic_tmp(files.grid_exr)
        write_bake(tmp, volume, plan, assembled)
        os.replace(tmp, files.grid_exr)
        seconds = time.perf_counter() - t0
        return TaskOutcome(seconds=seconds, rays=0,
                           message=f"assembled the grid from {len(results)} level sets in {seconds:.2f} s",
                           data={"points": assembled.meta.get("points", 0),
                                 "rays_total": assembled.meta.get("rays", 0)})
    path = files.level_npz(idx)
    path.parent.mkdir(exist_ok=True)
    if path.exists():
        result = LevelResult.load(path)
        note = " (result found on disk, reused)"
    else:
        result = illuminate_level(volume, plan, idx)
        tmp = _atomic_tmp(path)
        result.save(tmp)
        os.replace(tmp, path)
        note = ""
    stats = dict(result.stats)
    seconds = float(stats.get("seconds", time.perf_counter() - t0))
    rays = int(stats.get("rays", 0))
    return TaskOutcome(seconds=seconds, rays=rays, data=stats,
                       message=f"level set {idx} (isovalue {result.isovalue:.6g}): "
                               f"{stats.get('points', 0)} points, {rays} rays, {seconds:.2f} s{note}")


class _JobCache:
    """The last job's volume and plan, kept between its tasks."""

    def __init__(self):
        self.job_id = None
        self.volume = None
        self.plan = None

    def get(self, store: Store, job_id: str):
        if job_id != self.job_id:
            from service.volumes import load_normalised
            from worker.bake import BakePlan

            files = store.files(job_id)
            self.volume = load_normalised(files.volume_npz)
            self.plan = BakePlan.from_json(files.plan_json.read_text())
            self.job_id = job_id
        return self.volume, self.plan


def run_task(store: Store, claim: Claim, cache: _JobCache) -> None:
    """Compute the claimed task, write its result file atomically and mark it done."""
    volume, plan = cache.get(store, claim.job_id)
    outcome = compute_task(store.files(claim.job_id), volume, plan, claim.idx)
    store.complete(claim, **outcome.fields())


def _heartbeat(store: Store, claim: Claim, done: threading.Event, interval: float) -> None:
    while not done.wait(interval):
        if not store.heartbeat(claim):
            # Cancelled or taken over: stop the computation now; the supervisor starts a new worker.
            os._exit(0)


def _watch_parent(parent: int) -> None:
    while True:
        if os.getppid() != parent:
            os._exit(0)
        time.sleep(0.5)


def worker_loop(data_dir: str | os.PathLike, *, lease_seconds: float = 15.0,
                poll_seconds: float = 0.1, stop: threading.Event | None = None) -> None:
    """Claim and run tasks until `stop` is set (forever in a worker process)."""
    store = Store(data_dir, lease_seconds=lease_seconds)
    me = worker_name(os.getpid())
    cache = _JobCache()
    interval = min(0.5, lease_seconds / 3)
    stop = stop or threading.Event()
    while not stop.is_set():
        claim = store.claim(me)
        if claim is None:
            stop.wait(poll_seconds)
            continue
        done = threading.Event()
        beat = threading.Thread(target=_heartbeat, args=(store, claim, done, interval), daemon=True)
        beat.start()
        try:
            run_task(store, claim, cache)
        except Exception as e:  # noqa: BLE001 - any failure of the bake fails the job, not the worker
            traceback.print_exc()
            store.fail(claim, f"{type(e).__name__}: {e}")
        finally:
            done.set()
            beat.join()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="an illumgrid worker process")
    ap.add_argument("--data-dir", required=True)
    ap.add_argument("--lease", type=float, default=15.0)
    ap.add_argument("--poll", type=float, default=0.1)
    ap.add_argument("--parent", type=int, help="exit when this process is no longer our parent")
    args = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))
    if args.parent:
        threading.Thread(target=_watch_parent, args=(args.parent,), daemon=True).start()
    import service.volumes  # noqa: F401 - import the bake before claiming, not while holding a lease
    import worker.bake  # noqa: F401
    worker_loop(args.data_dir, lease_seconds=args.lease, poll_seconds=args.poll)
    return 0


if __name__ == "__main__":
    sys.exit(main())
