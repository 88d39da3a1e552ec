"""The job store: atomic claims, leases, scheduling order, cancel, durability across reopen."""
from __future__ import annotations

import threading
import time

import pytest

from illumgrid.service.models import JobState
from illumgrid.service.records import ASSEMBLE, UnknownJobError
from illumgrid.service.store import Store, is_job_id, new_job_id
from tests.kit.support import add_job, finish


def test_job_ids_are_unguessable_and_path_safe():
    ids = {new_job_id() for _ in range(1000)}
    assert len(ids) == 1000
    assert all(is_job_id(i) for i in ids)
    assert not is_job_id("../../etc/passwd")
    assert not is_job_id("a" * 15)


def test_assemble_is_claimable_only_after_every_level_set(tmp_path):
    store = Store(tmp_path)
    job = add_job(store, levels=2)
    a, b = store.claim("w1"), store.claim("w2")
    assert {a.idx, b.idx} == {0, 1}
    assert store.claim("w3") is None, "assemble must wait for the running level sets"
    finish(store, a)
    assert store.claim("w3") is None
    finish(store, b)
    c = store.claim("w3")
    assert c.idx == ASSEMBLE and c.job_id == job
    finish(store, c)
    rec = store.get_job(job)
    assert rec.state == JobState.done and rec.levels_done == 2 and rec.rays == 30


def test_concurrent_claims_never_hand_out_a_task_twice(tmp_path):
    store = Store(tmp_path)
    for _ in range(3):
        add_job(store, levels=10)
    got, lock = [], threading.Lock()

    def grab(name):
        while (c := store.claim(name)) is not None:
            with lock:
                got.append((c.job_id, c.idx))

    threads = [threading.Thread(target=grab, args=(f"w{n}",)) for n in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(got) == 30 and len(set(got)) == 30, "each level task exactly once (assembles wait)"


def test_two_oldest_jobs_share_the_workers(tmp_path):
    store = Store(tmp_path)
    first, second, third = add_job(store, 5), add_job(store, 5), add_job(store, 5)
    a, b = store.claim("w1"), store.claim("w2")
    assert (a.job_id, b.job_id) == (first, second), "a big first job must not starve the second"
    c = store.claim("w3")
    assert c.job_id == first, "ties go to the older job"
    assert third not in {a.job_id, b.job_id, c.job_id}


def test_expired_lease_is_claimed_again_and_logged(tmp_path):
    store = Store(tmp_path, lease_seconds=0.2)
    job = add_job(store, levels=1)
    dead = store.claim("dead-worker")
    assert store.claim("w2") is None
    time.sleep(0.3)
    again = store.claim("w2")
    assert (again.job_id, again.idx, again.attempt) == (job, dead.idx, 2)
    assert not store.heartbeat(dead), "the old holder's lease is gone"
    assert not store.complete(dead, seconds=1.0), "a stale holder cannot complete the task"
    assert store.complete(again, seconds=1.0)
    events = [e["event"] for e in store.log_entries(job)]
    assert "requeued" in events


def test_a_task_that_keeps_killing_workers_fails_its_job(tmp_path):
    store = Store(tmp_path, lease_seconds=0.05, max_attempts=2)
    job = add_job(store, levels=1)
    for _ in range(2):
        assert store.claim("w") is not None
        time.sleep(0.1)
    assert store.claim("w") is None
    rec = store.get_job(job)
    assert rec.state == JobState.failed and "never finished" in rec.error


def test_cancel_revokes_leases_and_stops_claims(tmp_path):
    store = Store(tmp_path)
    job = add_job(store, levels=3)
    held = store.claim("w1")
    assert store.cancel_job(job)
    assert not store.heartbeat(held), "a cancelled job's worker must learn it at its heartbeat"
    assert store.claim("w2") is None
    assert store.get_job(job).state == JobState.cancelled
    assert not store.cancel_job(job), "cancelling twice is a no-op"


def test_failed_task_fails_the_job_with_its_message(tmp_path):
    store = Store(tmp_path)
    job = add_job(store, levels=2)
    c = store.claim("w1")
    store.fail(c, "ValueError: boom")
    rec = store.get_job(job)
    assert rec.state == JobState.failed and "boom" in rec.error
    assert store.claim("w2") is None


def test_state_survives_reopening_and_release_requeues(tmp_path):
    store = Store(tmp_path, lease_seconds=60)
    job = add_job(store, levels=2)
    finish(store, store.claim("w1"))
    store.claim("w1")
    assert store.release("w1") == 1
    reopened = Store(tmp_path)
    assert reopened.task_states(job) == {0: "done", 1: "queued", ASSEMBLE: "queued"}
    assert reopened.claim("w2").idx == 1


def test_delete_removes_rows_and_folder(tmp_path):
    store = Store(tmp_path)
    job = add_job(store)
    store.files(job).root.mkdir(parents=True)
    (store.files(job).root / "x").write_text("y")
    store.delete_job(job)
    assert not store.files(job).root.exists()
    with pytest.raises(UnknownJobError):
        store.get_job(job)


def test_jobs_list_newest_first_with_paging(tmp_path):
    store = Store(tmp_path)
    ids = [add_job(store) for _ in range(5)]
    page, total = store.list_jobs(offset=1, limit=2)
    assert total == 5 and [r.id for r in page] == [ids[3], ids[2]]


def test_released_claims_count_only_when_the_worker_died(tmp_path):
    store = Store(tmp_path, max_attempts=2)
    stopped, died = add_job(store, levels=1), add_job(store, levels=1)
    for _ in range(3):  # graceful stops never use up the attempts
        c = store.claim("w")
        assert c.job_id == stopped
        store.release("w", count_attempt=False)
    store.cancel_job(stopped)
    for _ in range(2):
        assert store.claim("w").job_id == died
        store.release("w", count_attempt=True)
    assert store.claim("w") is None
    assert store.get_job(died).state == JobState.failed
    assert "died" in " ".join(e["message"] for e in store.log_entries(died))


def test_a_database_of_before_gets_each_job_plan_from_its_folder_and_keeps_its_settings_once(tmp_path):
    """Jobs queued before the plan moved into the row: reopened, each row holds its folder's
    plan.json (a job whose file is gone, an empty plan), and the settings column is dropped."""
    import json
    import sqlite3

    from illumgrid.service.records import SCHEMA
    from tests.kit.support import tiny_plan

    old = SCHEMA.replace("    plan TEXT NOT NULL,\n", "    settings TEXT NOT NULL,\n")
    assert old != SCHEMA
    (tmp_path / "jobs").mkdir()
    db = sqlite3.connect(tmp_path / "illumgrid.db")
    db.executescript(old)
    plan = tiny_plan(2)
    ids = [new_job_id(), new_job_id()]
    for job_id in ids:
        db.execute("INSERT INTO jobs(id, state, created, filename, settings, plan_hash, isovalues, volume, n_levels)"
                   " VALUES (?,?,?,?,?,?,?,?,?)", (job_id, "queued", time.time(), "v.npy", "{}", plan.hash,
                                                   json.dumps(list(plan.isovalues)), "{}", 2))
    db.commit()
    db.close()
    (tmp_path / "jobs" / ids[0]).mkdir()
    (tmp_path / "jobs" / ids[0] / "plan.json").write_text(plan.to_json())

    store = Store(tmp_path)
    kept, lost = store.get_job(ids[0]), store.get_job(ids[1])
    assert kept.plan == plan.to_json() and kept.settings == json.loads(plan.to_json())["settings"]
    assert lost.plan == "{}"
    with sqlite3.connect(tmp_path / "illumgrid.db") as db:
        columns = {r[1] for r in db.execute("PRAGMA table_info(jobs)")}
    assert "plan" in columns and "settings" not in columns, columns
    store.create_job(new_job_id(), filename="w.npy", plan=plan, volume={})  # a new job in the old file
    assert len(store.list_jobs()[0]) == 3
