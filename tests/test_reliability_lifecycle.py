"""Data lifecycle: finished jobs expire with their files after `expire_after_s`, active ones stay;
abandoned uploads are swept; disk use in /stats is a cached figure, not a walk per call."""
from __future__ import annotations

import os
import time

from illumgrid.service.models import JobState
from illumgrid.service.store import RESERVE_NAME, Store
from tests.kit.support import TINY_SETTINGS, sphere_values
from tests.kit.support import done, submit, wait_until
from tests.kit.support import add_job, fill, finish, small_disk


def finish_job(store: Store, job_id: str) -> None:
    while (claim := store.claim("w")) is not None:
        assert claim.job_id == job_id
        finish(store, claim)
    assert store.job_state(job_id) == JobState.done


def test_only_jobs_finished_longer_ago_than_the_expiry_are_removed_with_their_files(tmp_path):
    store = Store(tmp_path)
    finished = add_job(store, levels=1)
    finish_job(store, finished)
    cancelled = add_job(store, levels=1)
    store.cancel_job(cancelled)
    running = add_job(store, levels=1)
    store.claim("w")
    for job_id in (finished, cancelled, running):
        store.files(job_id).root.mkdir(parents=True)
        (store.files(job_id).root / "volume.npy").write_bytes(b"x" * 100)
    assert store.expire_finished(3600) == [], "jobs finished just now expired"
    expired = store.expire_finished(3600, now=time.time() + 3601)
    assert sorted(expired) == sorted([finished, cancelled]), expired
    assert store.job_state(running) == JobState.running
    for job_id in (finished, cancelled):
        assert not store.files(job_id).root.exists(), "an expired job's folder was left"
    assert store.files(running).root.exists()


def test_expiry_keeps_jobs_finished_within_the_window(tmp_path):
    store = Store(tmp_path)
    job_id = add_job(store, levels=1)
    finish_job(store, job_id)
    assert store.expire_finished(60) == []
    assert store.get_job(job_id).state == JobState.done


def test_abandoned_uploads_are_swept_and_recent_ones_kept(tmp_path):
    store = Store(tmp_path)
    old, new = store.incoming_path(), store.incoming_path()
    old.write_bytes(b"x")
    new.write_bytes(b"y")
    os.utime(old, (time.time() - 7200, time.time() - 7200))
    assert store.sweep_incoming(3600) == 1
    assert not old.exists() and new.exists()


def test_disk_use_is_measured_at_most_once_per_max_age(tmp_path):
    store = Store(tmp_path, reserve_bytes=0)
    t0 = time.monotonic()
    first, first_age = store.disk_usage(max_age_s=60)
    (tmp_path / "jobs" / "big.bin").write_bytes(bytes(1 << 20))
    cached, age = store.disk_usage(max_age_s=60)
    since = time.monotonic() - t0
    assert cached == first, "a call within max_age must not walk the folder again"
    assert first_age <= age <= since, f"the cached figure's age {age:.4f} s should count from its walk, {since:.4f} s ago at most"
    fresh, age = store.disk_usage(max_age_s=0)
    assert fresh >= first + (1 << 20) and age < 1


def test_reserve_file_is_given_up_when_the_disk_is_nearly_full_and_put_back(tmp_path):
    with small_disk(tmp_path / "disk", 4 << 20) as disk:
        store = Store(disk, reserve_bytes=512 << 10)
        reserve = disk / RESERVE_NAME
        assert reserve.stat().st_size == 512 << 10
        filler = fill(disk, leave_bytes=24 << 10)  # the disk all but full
        job_id = add_job(store)
        assert not reserve.exists(), "a write on a nearly full disk must give up the reserve first"
        assert store.task_states(job_id), "the job was recorded with the reserve's room"
        assert not store.restore_reserve(), "no room for the reserve yet"
        filler.unlink()
        assert store.restore_reserve() and reserve.stat().st_size == 512 << 10


def test_server_sweeper_expires_finished_jobs_and_stats_shows_disk_use(server_factory):
    s = server_factory(workers=1, expire_after_s=3.0, sweep_interval_s=0.3, disk_usage_ttl_s=0.0)
    with s.client() as c:
        job_id = submit(c, sphere_values(12), TINY_SETTINGS)["id"]
        wait_until(c, job_id, done)
        stats = c.get("/stats").json()
        assert stats["disk_bytes"] > 0 and stats["expire_after_seconds"] == 3.0, stats
        deadline = time.monotonic() + 10
        while c.get(f"/jobs/{job_id}").status_code != 404:
            assert time.monotonic() < deadline, "the finished job did not expire"
            time.sleep(0.2)
        assert not (s.data_dir / "jobs" / job_id).exists()
        assert c.get("/stats").json()["jobs_by_state"]["done"] == 0
