"""Durable jobs: the SQLite (WAL) queue of bake jobs and their tasks, and each job's folder.

A job is one uploaded volume baked with one `BakeSettings`; its tasks are one per level set of the
plan (`idx` = level index k >= 0) plus one assemble task (`idx` = -1) that becomes claimable once
every level set is done. Workers claim a task with a lease (a deadline they keep pushing by
heartbeats); a task whose lease ran out is claimable again, so a worker killed with SIGKILL only
costs the lease. The database is the only source of truth; result files are written atomically
before their task is marked done, so a done task always has its file, and `complete` records
the file's SHA-256 (`digest`): a result damaged on disk later is found by `verify_result` before it
is served, and a damaged level result is recomputed before the grid is assembled from it.

A bake to a tolerance (`create_job(tolerance=...)`) has the same tasks for its round 0; when the
assembly of a round says another follows, the next round's level tasks (indices after the job's
others, one per isovalue it adds or traces again) and the round's partial grid are added and the
assemble task queued again, in one transaction (`TaskQueue.complete`).

A full disk: the store keeps a reserve file (`reserve_bytes`) beside the database and gives it up
when a write transaction finds the disk nearly full (or fails on a full disk), so the failure of whatever filled the
disk can still be recorded; `restore_reserve` puts it back once there is room.

Finished jobs expire (`expire_finished`); disk use of the data folder is measured at most once per
`max_age_s` (`disk_usage`). A write that finds the database locked by another process waits
`busy_timeout_s` and then raises `sqlite3.OperationalError` ("database is locked"); the API turns
that into 503.

Scheduling: among the `FAIR_WINDOW` (2) oldest unfinished jobs with claimable work, a worker takes
the job with the fewest tasks running now (ties: the older one), and in it the lowest level index.
Jobs progress in order, but a big job cannot block the next one forever: with 2 workers, one works
on each of the two oldest jobs.

The records the store hands out and the schema are in `service.records`; the task queue's
methods (claim, heartbeat, complete, release) in `service.claims`.
"""
from __future__ import annotations

import json
import os
import secrets
import shutil
import sqlite3
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from illumgrid.service.claims import TaskQueue
from illumgrid.service.config import DB_BUSY_TIMEOUT_S, LEASE_SECONDS
from illumgrid.service.models import ACTIVE_STATES, JobState
from illumgrid.service.records import (ASSEMBLE, SCHEMA, JobFiles, JobRecord, UnknownJobError, file_digest,
                                       preview_of, preview_task)
from illumgrid.worker.bake import BakePlan
from illumgrid.worker.files import free_bytes, write_atomic
from illumgrid.worker.rounds import preview_round, preview_rounds

JOB_ID_BYTES = 12  # token_urlsafe(12) -> 16 characters, 96 random bits
_JOB_ID_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_")

# The WAL is checkpointed every this many pages and truncated back to this size: a bounded WAL
# keeps needing no new disk space once it has grown, so a full disk still lets jobs be failed.
_WAL_PAGES = 256
_WAL_LIMIT_BYTES = 2 << 20
FINISHED_STATES = ("done", "failed", "cancelled")
RESERVE_NAME = "reserve.bin"
_LOW_FREE_BYTES = 256 << 10  # below this much free space a write gives up the reserve first


def new_job_id() -> str:
    """An unguessable job id (URL-safe, 16 characters)."""
    return secrets.token_urlsafe(JOB_ID_BYTES)


def is_job_id(text: str) -> bool:
    """Whether `text` has the shape of a job id (so it is safe as one path component)."""
    return len(text) == 16 and set(text) <= _JOB_ID_CHARS


class Store(TaskQueue):
    """The job queue in `<data_dir>/illumgrid.db` (SQLite, WAL) and the job folders beside it.

    Safe to use from many threads and processes at once: each thread has its own connection and
    every change is one transaction (`BEGIN IMMEDIATE` where it reads before it writes).

    Parameters
    ----------
    data_dir : path
        Folder of the database and of `jobs/<id>/`; created if missing.
    lease_seconds : float
        How long a claim lasts without a heartbeat.
    max_attempts : int
        Claims of one task before its job fails (a task that kills its worker every time).
    busy_timeout_s : float
        How long a write waits for another process's write lock before it raises.
    reserve_bytes : int
        Size of the reserve file given up for the database when the disk is nearly full.
    """

    def __init__(self, data_dir: str | os.PathLike, *, lease_seconds: float = LEASE_SECONDS,
                 max_attempts: int = 3, busy_timeout_s: float = DB_BUSY_TIMEOUT_S, reserve_bytes: int = 1 << 20):
        self.data_dir = Path(data_dir)
        self.lease_seconds = float(lease_seconds)
        self.max_attempts = int(max_attempts)
        self.busy_timeout_s = float(busy_timeout_s)
        self.reserve_bytes = int(reserve_bytes)
        (self.data_dir / "jobs").mkdir(parents=True, exist_ok=True)
        (self.data_dir / "incoming").mkdir(parents=True, exist_ok=True)
        self.db_path = self.data_dir / "illumgrid.db"
        self._local = threading.local()
        self._verified: dict[tuple, str] = {}  # (path, size, mtime_ns, inode) -> digest seen
        self._disk = (0, -float("inf"))  # (bytes, monotonic time measured)
        self._disk_lock = threading.Lock()
        with self._connect() as db:
            db.execute("PRAGMA journal_mode=WAL")
            db.executescript(SCHEMA)
            columns = {r[1] for r in db.execute("PRAGMA table_info(tasks)")}
            if "digest" not in columns:
                db.execute("ALTER TABLE tasks ADD COLUMN digest TEXT")  # a database of before
            if "round" not in columns:  # before preview rounds: every task in round 0, by index
                db.execute("ALTER TABLE tasks ADD COLUMN round INTEGER NOT NULL DEFAULT 0")
            job_columns = {r[1] for r in db.execute("PRAGMA table_info(jobs)")}
            if "rounds" not in job_columns:
                db.execute("ALTER TABLE jobs ADD COLUMN rounds TEXT")  # before bakes to a tolerance
            if "plan" not in job_columns:  # before the plan moved into the row from the job's plan.json
                self._move_plans_in(db)
        self.restore_reserve()

    def _move_plans_in(self, db) -> None:
        """A database of before: each job's plan from its folder's plan.json into the row (a job
        whose file is gone gets an empty plan and fails when its next task loads it), the
        settings column, which the plan holds, dropped."""
        db.execute("ALTER TABLE jobs ADD COLUMN plan TEXT NOT NULL DEFAULT '{}'")
        for (job_id,) in db.execute("SELECT id FROM jobs").fetchall():
            try:
                text = (self.files(job_id).root / "plan.json").read_text()
            except OSError:
                continue
            db.execute("UPDATE jobs SET plan=? WHERE id=?", (text, job_id))
        db.execute("ALTER TABLE jobs DROP COLUMN settings")

    # ------------------------------------------------------------------ plumbing
    @contextmanager
    def _connect(self):
        """This thread's connection, kept open: closing the last one would checkpoint the WAL."""
        db = getattr(self._local, "db", None)
        if db is None:
            db = sqlite3.connect(self.db_path, timeout=self.busy_timeout_s, isolation_level=None)
            db.row_factory = sqlite3.Row
            db.execute("PRAGMA foreign_keys=ON")
            db.execute("PRAGMA synchronous=NORMAL")
            db.execute(f"PRAGMA wal_autocheckpoint={_WAL_PAGES}")
            db.execute(f"PRAGMA journal_size_limit={_WAL_LIMIT_BYTES}")
            self._local.db = db
        yield db

    @contextmanager
    def _write(self):
        """One write transaction, taking the write lock at its start."""
        if self.reserve_bytes and free_bytes(self.data_dir) < _LOW_FREE_BYTES:
            self._release_reserve()
        with self._connect() as db:
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
            except BaseException:
                if db.in_transaction:
                    db.execute("ROLLBACK")
                raise
            try:
                db.execute("COMMIT")
            except sqlite3.OperationalError as e:
                if "full" not in str(e) or not db.in_transaction or not self._release_reserve():
                    if db.in_transaction:
                        db.execute("ROLLBACK")
                    raise
                db.execute("COMMIT")  # with the reserve's room

    @staticmethod
    def _log(db, job_id: str, event: str, message: str, task: int | None = None,
             data: dict | None = None, now: float | None = None) -> None:
        db.execute("INSERT INTO log(job_id, time, event, task, message, data) VALUES (?,?,?,?,?,?)",
                   (job_id, now or time.time(), event, task, message, json.dumps(data or {})))

    def _release_reserve(self) -> bool:
        """Delete the reserve file; whether there was one."""
        try:
            os.unlink(self.data_dir / RESERVE_NAME)
        except FileNotFoundError:
            return False
        return True

    def restore_reserve(self) -> bool:
        """Write the reserve file if it is missing and the disk has room (4x its size); whether
        it is in place now."""
        path = self.data_dir / RESERVE_NAME
        if not self.reserve_bytes or path.exists():
            return path.exists()
        if free_bytes(self.data_dir) < 4 * self.reserve_bytes:
            return False
        try:
            write_atomic(path, bytes(self.reserve_bytes))  # zeros written, not a sparse file
        except OSError:
            return False
        return True

    def files(self, job_id: str) -> JobFiles:
        """The folder layout of job `job_id` (the id must have passed `is_job_id`)."""
        if not is_job_id(job_id):
            raise UnknownJobError(job_id)
        return JobFiles(self.data_dir / "jobs" / job_id)

    def incoming_path(self) -> Path:
        """A fresh path for an upload in progress."""
        return self.data_dir / "incoming" / f"{secrets.token_hex(8)}.part"

    # ------------------------------------------------------------------ jobs
    def create_job(self, job_id: str, *, filename: str, plan: BakePlan, volume: dict, data: dict | None = None,
                   tolerance: dict | None = None) -> None:
        """Insert a queued job with one task per level set of `plan`, a preview task per preview
        round but the last (`worker.rounds`: coarse to fine in value) and the assemble task.

        The row holds the plan (its settings, isovalues, scene, grid and the volume's placement):
        the one place a job's settings are stored; the job's view, its tasks and Dask's read it there.

        `data` (figures of the upload: sizes, seconds) goes into the job's "created" log line.
        `tolerance` makes it a bake to a tolerance: ``{"tolerance", "budget": {"seconds", "rays"},
        "max_rounds"}``, kept as the job's ``rounds``; the store adds ``round`` (the round now), ``start`` (its first level task),
        ``history`` (a report per assembled round) and ``stopped`` as the rounds go
        (`TaskQueue.complete`).
        """
        isovalues, plan_hash = [float(c) for c in plan.isovalues], plan.hash
        n = len(isovalues)
        rounds = preview_rounds(n)
        tasks = ([(job_id, k, preview_round(k, n)) for k in range(n)]
                 + [(job_id, preview_task(r), r) for r in range(rounds - 1)] + [(job_id, ASSEMBLE, rounds)])
        with self._write() as db:
            now = time.time()  # under the write lock, so `created` follows the insertion order
            db.execute(
                "INSERT INTO jobs(id, state, created, filename, plan, plan_hash, isovalues,"
                " volume, n_levels, rounds) VALUES (?,?,?,?,?,?,?,?,?,?)",
                (job_id, JobState.queued.value, now, filename, plan.to_json(), plan_hash,
                 json.dumps(isovalues), json.dumps(volume), n,
                 None if tolerance is None else json.dumps(
                     dict(tolerance, round=0, start=0, history=[], stopped=None))))
            db.executemany("INSERT INTO tasks(job_id, idx, state, round) VALUES (?,?,'queued',?)", tasks)
            self._log(db, job_id, "created", f"job created: {n} level sets, plan {plan_hash}",
                      data=dict(data or {}, levels=n, isovalues=isovalues),
                      now=now)

    _JOB_SELECT = """
        SELECT j.*,
          (SELECT COUNT(*) FROM tasks t WHERE t.job_id=j.id AND t.idx>=0 AND t.state='done') AS levels_done,
          (SELECT COALESCE(SUM(t.seconds),0) FROM tasks t WHERE t.job_id=j.id AND t.state='done') AS task_seconds,
          (SELECT COALESCE(SUM(t.rays),0) FROM tasks t WHERE t.job_id=j.id AND t.state='done') AS rays,
          (SELECT MIN(t.idx) FROM tasks t WHERE t.job_id=j.id AND t.idx<=-2 AND t.state='done') AS preview_idx,
          (SELECT COUNT(*) FROM tasks t WHERE t.job_id=j.id AND t.idx<=-2) AS previews,
          (SELECT l.data FROM log l WHERE l.job_id=j.id AND l.event='assemble_done'
             ORDER BY l.seq DESC LIMIT 1) AS assembled
        FROM jobs j"""

    @staticmethod
    def _record(row) -> JobRecord:
        return JobRecord(
            id=row["id"], seq=row["seq"], state=JobState(row["state"]), created=row["created"],
            started=row["started"], finished=row["finished"], filename=row["filename"],
            plan=row["plan"], plan_hash=row["plan_hash"],
            isovalues=json.loads(row["isovalues"]), volume=json.loads(row["volume"]),
            n_levels=row["n_levels"], error=row["error"], levels_done=row["levels_done"],
            task_seconds=float(row["task_seconds"]), rays=int(row["rays"]),
            preview_round=None if row["preview_idx"] is None else preview_of(row["preview_idx"]),
            previews=int(row["previews"]), assembled=json.loads(row["assembled"]) if row["assembled"] else None,
            rounds=json.loads(row["rounds"]) if row["rounds"] else None)

    def get_job(self, job_id: str) -> JobRecord:
        """The job `job_id`; raises `UnknownJobError`."""
        with self._connect() as db:
            row = db.execute(self._JOB_SELECT + " WHERE j.id=?", (job_id,)).fetchone()
        if row is None:
            raise UnknownJobError(job_id)
        return self._record(row)

    def list_jobs(self, offset: int = 0, limit: int = 50) -> tuple[list[JobRecord], int]:
        """A page of jobs, newest first, and the number of jobs."""
        with self._connect() as db:
            rows = db.execute(self._JOB_SELECT + " ORDER BY j.seq DESC LIMIT ? OFFSET ?",
                              (limit, offset)).fetchall()
            total = db.execute("SELECT COUNT(*) FROM jobs").fetchone()[0]
        return [self._record(r) for r in rows], total

    def job_state(self, job_id: str) -> JobState:
        with self._connect() as db:
            row = db.execute("SELECT state FROM jobs WHERE id=?", (job_id,)).fetchone()
        if row is None:
            raise UnknownJobError(job_id)
        return JobState(row[0])

    def cancel_job(self, job_id: str) -> bool:
        """Mark an unfinished job cancelled and its open tasks with it; False if it had finished.

        Workers holding its tasks lose their lease at their next heartbeat and stop.
        """
        now = time.time()
        with self._write() as db:
            row = db.execute("SELECT state FROM jobs WHERE id=?", (job_id,)).fetchone()
            if row is None:
                raise UnknownJobError(job_id)
            if JobState(row[0]) not in ACTIVE_STATES:
                return False
            db.execute("UPDATE jobs SET state='cancelled', finished=? WHERE id=?", (now, job_id))
            db.execute("UPDATE tasks SET state='cancelled', lease_until=NULL"
                       " WHERE job_id=? AND state IN ('queued','running')", (job_id,))
            self._log(db, job_id, "cancelled", "job cancelled", now=now)
        return True

    def delete_job(self, job_id: str) -> None:
        """Remove a job's rows and its folder."""
        files = self.files(job_id)
        with self._write() as db:
            if db.execute("DELETE FROM jobs WHERE id=?", (job_id,)).rowcount == 0:
                raise UnknownJobError(job_id)
        shutil.rmtree(files.root, ignore_errors=True)

    def fail_job(self, job_id: str, message: str) -> None:
        """Mark an unfinished job failed with `message`."""
        with self._write() as db:
            self._fail_job(db, job_id, message, time.time())

    def _fail_job(self, db, job_id: str, message: str, now: float) -> None:
        n = db.execute("UPDATE jobs SET state='failed', finished=?, error=? WHERE id=?"
                       " AND state IN ('queued','running')", (now, message, job_id)).rowcount
        if n:
            db.execute("UPDATE tasks SET state='cancelled', lease_until=NULL"
                       " WHERE job_id=? AND state IN ('queued','running')", (job_id,))
            self._log(db, job_id, "failed", message, now=now)

    def log_entries(self, job_id: str) -> list[dict]:
        """The job's log, oldest first: dicts with time, event, task, message, data."""
        with self._connect() as db:
            if db.execute("SELECT 1 FROM jobs WHERE id=?", (job_id,)).fetchone() is None:
                raise UnknownJobError(job_id)
            rows = db.execute("SELECT time, event, task, message, data FROM log WHERE job_id=?"
                              " ORDER BY seq", (job_id,)).fetchall()
        return [dict(time=r["time"], event=r["event"], task=r["task"], message=r["message"],
                     data=json.loads(r["data"])) for r in rows]

    def log(self, job_id: str, event: str, message: str, task: int | None = None,
            data: dict | None = None) -> None:
        """Append a line to a job's log."""
        with self._write() as db:
            self._log(db, job_id, event, message, task, data)

    # ------------------------------------------------------------------ result files
    def result_path(self, job_id: str, idx: int) -> Path:
        """The result file of task `idx` of a job: a level's `.npz`, `grid.exr` for assemble, a
        preview round's partial grid."""
        files = self.files(job_id)
        if preview_of(idx) is not None:
            return files.preview_exr(preview_of(idx))
        return files.grid_exr if idx == ASSEMBLE else files.level_npz(idx)

    def verify_result(self, job_id: str, idx: int) -> bool:
        """Whether the done task's result file is whole: present and with the digest recorded.

        A task done without a recorded digest (a database of before) passes if its file exists.
        A digest is recomputed only when the file's size, mtime or inode changed since it last
        matched, so serving a file many times hashes it once.
        """
        path = self.result_path(job_id, idx)
        with self._connect() as db:
            row = db.execute("SELECT digest FROM tasks WHERE job_id=? AND idx=? AND state='done'",
                             (job_id, idx)).fetchone()
        if row is None:
            return False
        try:
            st = path.stat()
        except FileNotFoundError:
            return False
        if row[0] is None:
            return True
        key = (str(path), st.st_size, st.st_mtime_ns, st.st_ino)
        if self._verified.get(key) == row[0]:
            return True
        try:
            ok = file_digest(path) == row[0]
        except OSError:
            return False
        if ok:
            self._verified[key] = row[0]
        return ok

    def rebuild_grid(self, job_id: str, reason: str) -> bool:
        """Requeue a done job's assemble task (its grid file is damaged); False if not done.

        The job is running again until the grid is rewritten; damaged level results found on the
        way are recomputed first (see `claim`).
        """
        now = time.time()
        with self._write() as db:
            n = db.execute("UPDATE jobs SET state='running', finished=NULL WHERE id=? AND state='done'",
                           (job_id,)).rowcount
            if n:
                db.execute("UPDATE tasks SET state='queued', worker=NULL, lease_until=NULL,"
                           " attempts=0, digest=NULL WHERE job_id=? AND idx=?", (job_id, ASSEMBLE))
                self._log(db, job_id, "damaged", f"{reason}; assembling the grid again", ASSEMBLE,
                          now=now)
                # Under the write lock: no worker can hold this job's assemble task yet.
                self.files(job_id).grid_exr.unlink(missing_ok=True)
        return bool(n)

    # ------------------------------------------------------------------ lifecycle
    def expire_finished(self, older_than_s: float, now: float | None = None) -> list[str]:
        """Delete jobs finished (done, failed, cancelled) over `older_than_s` seconds ago, and
        their folders; returns their ids."""
        cutoff = (now or time.time()) - float(older_than_s)
        with self._write() as db:
            ids = [r[0] for r in db.execute(
                "SELECT id FROM jobs WHERE state IN ('done','failed','cancelled') AND finished < ?",
                (cutoff,))]
        # Files first, then the rows: a crash in between leaves a row the next sweep removes
        # again, never a folder no row points to.
        for job_id in ids:
            shutil.rmtree(self.files(job_id).root, ignore_errors=True)
        with self._write() as db:
            db.executemany("DELETE FROM jobs WHERE id=?", [(i,) for i in ids])
        self._disk = (self._disk[0], -float("inf"))
        return ids

    def sweep_incoming(self, older_than_s: float) -> int:
        """Remove uploads in `incoming/` untouched for `older_than_s` s (their server died)."""
        cutoff, n = time.time() - float(older_than_s), 0
        for entry in os.scandir(self.data_dir / "incoming"):
            try:
                if entry.is_file() and entry.stat().st_mtime < cutoff:
                    os.unlink(entry.path)
                    n += 1
            except FileNotFoundError:
                pass
        return n

    def disk_usage(self, max_age_s: float = 30.0) -> tuple[int, float]:
        """Bytes of the files under the data folder and the measurement's age in seconds.

        The folder is walked at most once per `max_age_s`; other calls get the cached figure.
        """
        with self._disk_lock:
            used, at = self._disk
            if time.monotonic() - at > max_age_s:
                used, at = _tree_bytes(self.data_dir), time.monotonic()
                self._disk = (used, at)
        return used, time.monotonic() - at

    def task_states(self, job_id: str) -> dict[int, str]:
        """State of each task of a job by index (-1: assemble)."""
        with self._connect() as db:
            rows = db.execute("SELECT idx, state FROM tasks WHERE job_id=?", (job_id,)).fetchall()
        return {r[0]: r[1] for r in rows}

    # ------------------------------------------------------------------ figures
    def queue_figures(self, window_seconds: float = 3600.0) -> dict:
        """Queue depth, running tasks, jobs by state and recent throughput."""
        now = time.time()
        with self._connect() as db:
            depth = db.execute(
                "SELECT COUNT(*) FROM tasks WHERE state='queued'"
                " OR (state='running' AND lease_until < ?)", (now,)).fetchone()[0]
            running = db.execute("SELECT COUNT(*) FROM tasks WHERE state='running'"
                                 " AND lease_until >= ?", (now,)).fetchone()[0]
            by_state = {s.value: 0 for s in JobState}
            for r in db.execute("SELECT state, COUNT(*) FROM jobs GROUP BY state"):
                by_state[r[0]] = r[1]
            minute = db.execute("SELECT COUNT(*) FROM tasks WHERE state='done' AND finished >= ?",
                                (now - 60,)).fetchone()[0]
            hour = db.execute("SELECT COUNT(*), COALESCE(SUM(rays),0), COALESCE(SUM(seconds),0)"
                              " FROM tasks WHERE state='done' AND finished >= ?",
                              (now - window_seconds,)).fetchone()
        return dict(queue_depth=depth, tasks_running=running, jobs_by_state=by_state,
                    tasks_done_last_minute=minute, tasks_done_last_hour=hour[0],
                    rays_last_hour=int(hour[1]),
                    rays_per_second_last_hour=float(hour[1] / hour[2]) if hour[2] > 0 else 0.0)


def _tree_bytes(root: Path) -> int:
    """Bytes of the regular files under `root` (files vanishing meanwhile are skipped)."""
    total, stack = 0, [str(root)]
    while stack:
        try:
            entries = list(os.scandir(stack.pop()))
        except (FileNotFoundError, NotADirectoryError):
            continue
        for e in entries:
            try:
                if e.is_dir(follow_symlinks=False):
                    stack.append(e.path)
                elif e.is_file(follow_symlinks=False):
                    total += e.stat(follow_symlinks=False).st_size
            except FileNotFoundError:
                pass
    return total


