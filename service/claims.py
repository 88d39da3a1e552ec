"""The task queue of the job store: claims with leases, heartbeats, results and requeues.

`TaskQueue` is the part of `service.store.Store` that workers use. It works through the store's
own transactions (`_write`, `_connect`), job log (`_log`, `_fail_job`), `result_path`,
`lease_seconds` and `max_attempts`, so each change is one transaction like the rest of the
store's. The scheduling rule and the lease semantics are in `service.store`'s docstring.
"""
from __future__ import annotations

import json
import time

from illumgrid.service.records import ASSEMBLE, Claim, file_digest, preview_of, preview_task, task_name

FAIR_WINDOW = 2


class TaskQueue:
    """Claiming, heartbeating, completing and requeueing tasks (a base of `Store`)."""

    _CLAIMABLE = """
        (t.state='queued' OR (t.state='running' AND t.lease_until < :now))
        AND (t.idx >= 0 OR NOT EXISTS (SELECT 1 FROM tasks l WHERE l.job_id=t.job_id
                                       AND l.idx >= 0 AND l.state != 'done'
                                       AND (t.idx = -1 OR l.round <= t.round)))"""

    def claim(self, worker: str) -> Claim | None:
        """Atomically take the next task for `worker` (see the module's scheduling rule), or None.

        A task taken over from an expired lease is logged as requeued; one claimed more than
        `max_attempts` times fails its job instead.
        """
        while True:
            with self._write() as db:
                now = time.time()
                jobs = db.execute(
                    f"""SELECT j.id, j.seq,
                          (SELECT COUNT(*) FROM tasks r WHERE r.job_id=j.id AND r.state='running'
                             AND r.lease_until >= :now) AS busy
                        FROM jobs j WHERE j.state IN ('queued','running')
                          AND EXISTS (SELECT 1 FROM tasks t WHERE t.job_id=j.id AND {self._CLAIMABLE})
                        ORDER BY j.seq LIMIT {FAIR_WINDOW}""", {"now": now}).fetchall()
                if not jobs:
                    return None
                job = min(jobs, key=lambda r: (r["busy"], r["seq"]))
                task = db.execute(
                    f"""SELECT t.idx, t.state, t.attempts, t.worker FROM tasks t
                        WHERE t.job_id=:job AND {self._CLAIMABLE}
                        ORDER BY t.round, (t.idx < 0), t.idx LIMIT 1""", {"now": now, "job": job["id"]}).fetchone()
                job_id, idx = job["id"], task["idx"]
                if idx == ASSEMBLE and self._requeue_damaged_levels(db, job_id, now):
                    continue
                if task["state"] == "running":
                    self._log(db, job_id, "requeued", f"{task_name(idx)}: lease of {task['worker']}"
                              " expired, task requeued", idx, now=now)
                if task["attempts"] >= self.max_attempts:
                    self._fail_job(db, job_id, f"{task_name(idx)} was started {task['attempts']} times"
                                   " and never finished (its worker died each time)", now)
                    continue
                db.execute("UPDATE tasks SET state='running', worker=?, lease_until=?,"
                           " attempts=attempts+1, started=? WHERE job_id=? AND idx=?",
                           (worker, now + self.lease_seconds, now, job_id, idx))
                db.execute("UPDATE jobs SET state='running', started=COALESCE(started, ?)"
                           " WHERE id=? AND state='queued'", (now, job_id))
                return Claim(job_id=job_id, idx=idx, worker=worker, attempt=task["attempts"] + 1)

    def heartbeat(self, claim: Claim) -> bool:
        """Extend the claim's lease; False when it is no longer the holder's (cancelled or taken)."""
        with self._connect() as db:
            n = db.execute("UPDATE tasks SET lease_until=? WHERE job_id=? AND idx=? AND worker=?"
                           " AND state='running'",
                           (time.time() + self.lease_seconds, claim.job_id, claim.idx,
                            claim.worker)).rowcount
        return n == 1

    def complete(self, claim: Claim, *, seconds: float, rays: int = 0, message: str = "",
                 data: dict | None = None, rounds: dict | None = None) -> bool:
        """Mark the claimed task done (its result file is already in place) and record its digest.

        The assemble task finishes its job, unless its `rounds` (a bake to a tolerance,
        `service.tasks`) say another round follows: then `_next_round`. Returns False (and changes
        nothing) if the claim had been lost meanwhile.
        """
        if claim.is_assemble and rounds and rounds.get("next"):
            return self._next_round(claim, seconds, message, data, rounds)
        result = self.result_path(claim.job_id, claim.idx)
        digest = file_digest(result) if result.exists() else None
        now = time.time()
        with self._write() as db:
            n = db.execute("UPDATE tasks SET state='done', finished=?, seconds=?, rays=?, digest=?,"
                           " lease_until=NULL WHERE job_id=? AND idx=? AND worker=? AND state='running'",
                           (now, seconds, rays, digest, claim.job_id, claim.idx, claim.worker)).rowcount
            if n == 0:
                return False
            event = ("assemble_done" if claim.is_assemble else
                     "preview_done" if preview_of(claim.idx) is not None else "level_done")
            self._log(db, claim.job_id, event, message or f"{task_name(claim.idx)} done",
                      claim.idx, dict(data or {}, seconds=seconds, rays=rays, worker=claim.worker), now)
            if claim.is_assemble:
                db.execute("UPDATE jobs SET state='done', finished=? WHERE id=? AND state='running'",
                           (now, claim.job_id))
                if rounds:
                    self._record_round(db, claim.job_id, rounds)
                self._cancel_queued_previews(db, claim.job_id)
                self._log(db, claim.job_id, "done", "job done", now=now)
        return True

    def _next_round(self, claim: Claim, seconds: float, message: str, data: dict | None, rounds: dict) -> bool:
        """The assembly of a round that is not the last, in one transaction: its partial grid is
        recorded as a done preview task (a newer `grid_version`), the next round's level tasks
        are queued after the job's others, the assemble task waits for them again and the job
        stays running. A crash before this leaves the assembly to be claimed again; it decides
        the same (`worker.rounds.decide_round` on the recorded level results)."""
        nxt = rounds["next"]
        preview = preview_task(nxt["preview"])
        partial = self.result_path(claim.job_id, preview)
        digest = file_digest(partial)
        now = time.time()
        with self._write() as db:
            row = db.execute("SELECT round FROM tasks WHERE job_id=? AND idx=? AND worker=? AND state='running'",
                             (claim.job_id, ASSEMBLE, claim.worker)).fetchone()
            if row is None:
                return False
            db.execute("UPDATE tasks SET state='queued', worker=NULL, lease_until=NULL, attempts=0, digest=NULL"
                       " WHERE job_id=? AND idx=?", (claim.job_id, ASSEMBLE))
            self._cancel_queued_previews(db, claim.job_id)
            db.execute("INSERT INTO tasks(job_id, idx, state, round, started, finished, seconds, rays, digest)"
                       " VALUES (?,?,'done',?,?,?,?,0,?)", (claim.job_id, preview, row[0], now - seconds, now,
                                                           seconds, digest))
            db.executemany("INSERT INTO tasks(job_id, idx, state, round) VALUES (?,?,'queued',?)",
                           [(claim.job_id, k, row[0]) for k in range(nxt["start"], nxt["start"] + nxt["tasks"])])
            db.execute("UPDATE jobs SET n_levels=? WHERE id=?", (nxt["start"] + nxt["tasks"], claim.job_id))
            self._record_round(db, claim.job_id, rounds)
            self._log(db, claim.job_id, "round_done", message, claim.idx,
                      dict(data or {}, seconds=seconds, worker=claim.worker), now)
        return True

    @staticmethod
    def _cancel_queued_previews(db, job_id: str) -> None:
        """A partial grid not yet made is no longer worth making once a newer grid is in place."""
        db.execute("UPDATE tasks SET state='cancelled' WHERE job_id=? AND idx<=-2 AND state='queued'", (job_id,))

    @staticmethod
    def _record_round(db, job_id: str, rounds: dict) -> None:
        """Put an assembled round into the job's `rounds`: its report (replacing one of the same
        round: a grid assembled again), the grid's isovalues, the next round or why it stopped."""
        row = db.execute("SELECT rounds FROM jobs WHERE id=?", (job_id,)).fetchone()
        state = json.loads(row[0]) if row and row[0] else {}
        report, nxt = rounds["report"], rounds.get("next")
        state["history"] = [h for h in state.get("history", []) if h["round"] != report["round"]] + [report]
        state["stopped"] = rounds.get("stopped")
        if nxt:
            state.update(round=report["round"] + 1, start=nxt["start"])
        db.execute("UPDATE jobs SET rounds=?, isovalues=? WHERE id=?",
                   (json.dumps(state), json.dumps(rounds["isovalues"]), job_id))

    def fail(self, claim: Claim, message: str) -> None:
        """The claimed task raised: the task and its job fail with `message`."""
        now = time.time()
        with self._write() as db:
            n = db.execute("UPDATE tasks SET state='failed', finished=?, lease_until=NULL"
                           " WHERE job_id=? AND idx=? AND worker=? AND state='running'",
                           (now, claim.job_id, claim.idx, claim.worker)).rowcount
            if n:
                self._fail_job(db, claim.job_id, f"{task_name(claim.idx)} failed: {message}", now)

    def release(self, worker: str, *, count_attempt: bool = False) -> int:
        """Requeue every task `worker` holds now; returns how many.

        `count_attempt=False` for a worker stopped on purpose (its claim is not held against the
        task); True for one that died, so a task that kills every worker still fails its job.
        """
        now = time.time()
        with self._write() as db:
            rows = db.execute("SELECT job_id, idx FROM tasks WHERE worker=? AND state='running'",
                              (worker,)).fetchall()
            for r in rows:
                db.execute("UPDATE tasks SET state='queued', worker=NULL, lease_until=NULL,"
                           " attempts=MAX(attempts-?, 0) WHERE job_id=? AND idx=?",
                           (0 if count_attempt else 1, r[0], r[1]))
                why = "died" if count_attempt else "stopped"
                self._log(db, r[0], "requeued", f"{task_name(r[1])}: worker {worker} {why},"
                          " task requeued", r[1], now=now)
        return len(rows)

    def _requeue_damaged_levels(self, db, job_id: str, now: float) -> int:
        """Requeue done level sets whose result file is gone or fails its digest (before assembly)."""
        rows = db.execute("SELECT idx, digest FROM tasks WHERE job_id=? AND idx>=0 AND state='done'"
                          " AND digest IS NOT NULL", (job_id,)).fetchall()
        damaged = []
        for r in rows:
            path = self.result_path(job_id, r[0])
            try:
                whole = file_digest(path) == r[1]
            except OSError:
                whole = False
            if not whole:
                path.unlink(missing_ok=True)
                damaged.append(r[0])
        for idx in damaged:
            db.execute("UPDATE tasks SET state='queued', worker=NULL, lease_until=NULL, attempts=0,"
                       " digest=NULL WHERE job_id=? AND idx=?", (job_id, idx))
            self._log(db, job_id, "damaged", f"{task_name(idx)}: result file missing or failing its"
                      " checksum, recomputing it", idx, now=now)
        return len(damaged)

    def holders(self) -> list[str]:
        """Names of the workers holding a task now."""
        with self._connect() as db:
            return [r[0] for r in db.execute(
                "SELECT DISTINCT worker FROM tasks WHERE state='running' AND worker IS NOT NULL")]

    def requeue_expired(self) -> int:
        """Requeue tasks whose lease ran out (at server start: their workers died with it)."""
        now = time.time()
        with self._write() as db:
            rows = db.execute("SELECT job_id, idx, worker FROM tasks WHERE state='running'"
                              " AND lease_until < ?", (now,)).fetchall()
            for r in rows:
                db.execute("UPDATE tasks SET state='queued', worker=NULL, lease_until=NULL"
                           " WHERE job_id=? AND idx=?", (r[0], r[1]))
                self._log(db, r[0], "requeued", f"{task_name(r[1])}: lease of {r[2]} expired,"
                          " task requeued", r[1], now=now)
        return len(rows)
