"""The local runner outlives a database it cannot write for a while (locked by another process past
the busy timeout): its supervisor keeps restarting workers and requeues a dead worker's task once
the database is back, and a worker whose heartbeat fails until its lease runs out gives its task
up instead of computing on."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from illumgrid.service.runner import LocalRunner
from illumgrid.service.tasks import worker_name
from illumgrid.service.store import Store
from tests.kit.support import TINY_SETTINGS, make_job_folder, wait_for
from tests.kit.support import database_locked

BUSY_S = 0.3  # how long a write of the runner waits for the lock before it fails
# Three level sets of ~1-3 s each on this machine: a worker is mid-task when the lock comes.
SLOW = dict(TINY_SETTINGS, isovalues={"method": "uniform", "count": 3, "range": [5.0, 8.0]},
            transport={"samples": 2000, "max_bounces": 6}, grid={"resolution": 16})


@pytest.fixture
def runner_on_a_job(tmp_path):
    """`start(lease_seconds)`: a queued SLOW job and a one-worker `LocalRunner` on it, once the
    worker holds a task; returns (runner, store, job_id, the worker's holder name)."""
    started: list[LocalRunner] = []

    def start(lease_seconds: float):
        files, _, _ = make_job_folder(tmp_path / "data", SLOW, n=20, queue=True)
        runner = LocalRunner(tmp_path / "data", workers=1, lease_seconds=lease_seconds,
                             busy_timeout_s=BUSY_S)
        runner.start()
        started.append(runner)
        store = Store(tmp_path / "data", lease_seconds=lease_seconds)
        (pid,) = runner.worker_pids()
        wait_for(lambda: worker_name(pid) in store.holders(), "the worker to claim a task", 60)
        return runner, store, files.root.name, worker_name(pid)

    yield start
    for runner in started:
        runner.stop()


def wait_done(store: Store, job_id: str) -> list[dict]:
    wait_for(lambda: store.get_job(job_id).state.value in ("done", "failed"), "the job to end", 60)
    job = store.get_job(job_id)
    assert job.state.value == "done", f"the job ended {job.state.value}: {job.error}"
    return store.log_entries(job_id)


def requeues(entries: list[dict]) -> list[str]:
    return [e["message"] for e in entries if e["event"] == "requeued"]


def test_a_worker_dying_while_the_database_is_locked_is_replaced_and_its_task_requeued_after(
        runner_on_a_job):
    runner, store, job_id, holder = runner_on_a_job(lease_seconds=30.0)
    pid = int(holder.rpartition(":")[2])
    with database_locked(store.db_path, 3.0):
        assert holder in store.holders(), "the worker should hold a task when the lock comes"
        os.kill(pid, signal.SIGKILL)
        wait_for(lambda: runner.restarts >= 1 and runner.workers_alive() == 1,
                 "the supervisor to restart the worker while the database is locked", 10)
        assert holder in store.holders(), "nothing could requeue the task while the lock was held"
    entries = wait_done(store, job_id)
    assert runner._thread.is_alive(), "the supervisor died"
    # Requeued by the supervisor once the lock was gone, not by the lease (30 s) running out.
    assert any(f"worker {holder} died" in m for m in requeues(entries)), requeues(entries)
    done = sorted(e["task"] for e in entries if e["event"] == "level_done")
    assert done == [0, 1, 2], f"each level set is done once: {done}"


def test_a_worker_whose_heartbeat_fails_past_its_lease_gives_its_task_up_and_the_job_completes(
        runner_on_a_job):
    runner, store, job_id, holder = runner_on_a_job(lease_seconds=1.5)
    (task,) = [t for t, state in store.task_states(job_id).items() if state == "running"]
    with database_locked(store.db_path, 4.0):
        # Nothing kills it: the worker ends itself once its lease has run out under the lock.
        wait_for(lambda: runner.restarts >= 1,
                 "the worker to give its task up once its lease ran out under the lock", 10)
    entries = wait_done(store, job_id)
    # Requeued by the supervisor (claim not counted) or taken over by the next claim, whichever
    # reached the database first.
    handed_back = [m for m in requeues(entries) if holder in m]
    assert handed_back, f"the given-up task {task} was never requeued: {requeues(entries)}"
    done = sorted(e["task"] for e in entries if e["event"] == "level_done")
    assert done == [0, 1, 2], f"each level set is done once: {done}"


def open_files(pid: int) -> set[str]:
    """The paths a process has open (Linux /proc), those it closes meanwhile left out."""
    paths = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            paths.add(os.readlink(fd))
        except OSError:
            pass
    return paths


def test_a_worker_stopped_by_ctrl_c_leaves_without_a_traceback(tmp_path):
    Store(tmp_path / "data")
    proc = subprocess.Popen([sys.executable, "-m", "illumgrid.service.runner", "--data-dir", str(tmp_path / "data"),
                             "--poll", "0.05"], stderr=subprocess.PIPE, text=True)
    # The worker opens the database (and keeps it open) once its imports are done and it polls.
    db = str(tmp_path / "data" / "illumgrid.db")
    wait_for(lambda: proc.poll() is not None or db in open_files(proc.pid), "the worker to poll the empty store", 60)
    assert proc.poll() is None, f"the worker ended early: {proc.stderr.read()}"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 130, f"exit status {proc.returncode}"
    assert "Traceback" not in err, f"a traceback on Ctrl-C:\n{err}"
