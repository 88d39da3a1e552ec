"""Jobs end to end over real HTTP: the served grid equals an in-process bake; cancel, restarts,
killed workers and many small jobs all end where they should."""
from __future__ import annotations

import gzip
import io
import os
import signal
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from illumgrid.service.store import Store
from tests.kit.support import done, exr_pixels, level_events, submit, wait_for, wait_until, worker_pids
from tests.kit.support import TINY_SETTINGS, sphere_values


def test_served_grid_equals_an_in_process_bake(server, tmp_path):
    from illumgrid.worker.bake import BakeSettings, assemble, illuminate_level, plan_bake, write_bake
    from illumgrid.worker.volume import Volume

    values = sphere_values(24)
    with server.client() as c:
        created = submit(c, values, TINY_SETTINGS)
        assert created["levels_total"] == 3
        job = wait_until(c, created["id"], done)
        assert job["progress"] == {"levels_done": 3, "levels_total": 3, "fraction": 1.0,
                                   "eta_seconds": 0.0}
        assert job["rays"] > 0 and job["timings"]["finished"] >= job["timings"]["started"]
        r = c.get(created["links"]["grid"])
        assert r.status_code == 200 and r.headers["content-type"] == "image/x-exr"
        assert int(r.headers["content-length"]) == len(r.content) and r.headers.get("etag")
        served = tmp_path / "served.exr"
        served.write_bytes(r.content)
        log = c.get(created["links"]["log"]).json()["entries"]
    assert sorted(e["task"] for e in log if e["event"] == "level_done") == [0, 1, 2]
    assert all(e["data"]["rays"] > 0 for e in log if e["event"] == "level_done")
    # The job's figures by value: its timings from its own times, its sums those of its tasks' reports.
    t = job["timings"]
    assert t["created"] <= t["started"] <= t["finished"], t
    assert t["queued_seconds"] == pytest.approx(t["started"] - t["created"], abs=1e-6), t
    assert t["run_seconds"] == pytest.approx(t["finished"] - t["started"], abs=1e-6), t
    tasks = [e for e in log if e["task"] is not None and "worker" in e["data"]]
    assert len(tasks) == 4, f"3 level sets and the assembly report once each: {tasks}"
    assert t["task_seconds"] == pytest.approx(sum(e["data"]["seconds"] for e in tasks), rel=1e-9), t
    assert 0 < t["task_seconds"] and job["rays"] == sum(e["data"]["rays"] for e in log if e["event"] == "level_done")

    volume = Volume(values)
    plan = plan_bake(volume, BakeSettings.model_validate(TINY_SETTINGS))
    assert list(plan.isovalues) == job["isovalues"]
    results = [illuminate_level(volume, plan, k) for k in range(len(plan.isovalues))]
    direct = tmp_path / "direct.exr"
    write_bake(direct, volume, plan, assemble(volume, plan, results))
    a, b = exr_pixels(served), exr_pixels(direct)
    assert a.keys() == b.keys() and {"0/total", "0/indirect"} <= a.keys(), sorted(a)
    assert np.any(a["0/total"] > 0), "the served grid is empty"
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=f"channel {name} differs")


def test_volume_download_is_the_normalised_npy_with_gzip_and_etag(shared_server):
    import httpx

    values = sphere_values(16)
    with shared_server.client() as c:
        created = submit(c, values, TINY_SETTINGS)
        url = created["links"]["volume"]
        with httpx.stream("GET", shared_server.url + url, headers={"accept-encoding": "gzip"}) as r:
            body = b"".join(r.iter_raw())
            assert r.headers["content-encoding"] == "gzip"
            assert int(r.headers["content-length"]) == len(body)
        plain = c.get(url, headers={"accept-encoding": "identity"})
        assert "content-encoding" not in plain.headers
        assert int(plain.headers["content-length"]) == len(plain.content)
        assert gzip.decompress(body) == plain.content
        np.testing.assert_array_equal(np.load(io.BytesIO(plain.content)), values)
        zipped = c.get(url, headers={"accept-encoding": "gzip"})  # httpx inflates it
        np.testing.assert_array_equal(np.load(io.BytesIO(zipped.content)), values)
        etag = plain.headers["etag"]
        assert c.get(url, headers={"accept-encoding": "identity", "if-none-match": etag}).status_code == 304
        c.delete(f"/jobs/{created['id']}")


def test_cancel_stops_running_work_within_seconds(server):
    slow = dict(TINY_SETTINGS, isovalues={"method": "uniform", "count": 6, "range": [3.0, 10.0]},
                transport={"samples": 20000, "max_bounces": 8})  # seconds per level set
    with server.client() as c:
        created = submit(c, sphere_values(24), slow)
        job_id = created["id"]
        wait_until(c, job_id, lambda j: j["state"] == "running", timeout=60)
        # a level set done means the workers are tracing the next ones (a task only claimed may
        # still be dropped without a worker's restart)
        wait_for(lambda: len(level_events(c, job_id)) >= 1 and c.get("/stats").json()["tasks_running"] >= 1,
                 "a worker to be tracing a level set")
        r = c.delete(f"/jobs/{job_id}")
        assert r.status_code == 200 and r.json()["state"] == "cancelled"
        t0 = time.monotonic()
        while (stats := c.get("/stats").json())["tasks_running"] > 0 or stats["workers_alive"] < 2 \
                or stats["worker_restarts"] < 1:
            assert time.monotonic() - t0 < 5, f"cancelled work still running after 5 s: {stats}"
            time.sleep(0.1)
        assert len(level_events(c, job_id)) < 6, "the bake finished before the cancel"
        # Nothing of the job is left to run, so no level set can finish after this.
        left = {k: v for k, v in Store(server.data_dir).task_states(job_id).items() if v in ("queued", "running")}
        assert not left, f"a cancelled job's tasks are still open: {left}"
        assert c.get(f"/jobs/{job_id}").json()["state"] == "cancelled"
        assert c.get(f"/jobs/{job_id}/grid.exr").status_code == 409
        assert c.delete(f"/jobs/{job_id}").status_code == 204
        assert c.get(f"/jobs/{job_id}").status_code == 404
    assert not (server.data_dir / "jobs" / job_id).exists()


def test_worker_killed_mid_task_is_replaced_and_the_job_completes(server):
    settings = dict(TINY_SETTINGS, isovalues={"method": "uniform", "count": 4, "range": [3.0, 10.0]},
                    transport={"samples": 5000, "max_bounces": 6})  # ~0.3-3 s per level set
    with server.client() as c:
        job_id = submit(c, sphere_values(24), settings)["id"]
        wait_until(c, job_id, lambda j: j["state"] == "running", timeout=60)
        wait_for(lambda: c.get("/stats").json()["tasks_running"] >= 1, "a worker to hold a level set")
        victims = worker_pids(server)
        assert len(victims) == 2
        for pid in victims:
            os.kill(pid, signal.SIGKILL)
        job = wait_until(c, job_id, done)
        stats = c.get("/stats").json()
        log = c.get(f"/jobs/{job_id}/log").json()["entries"]
    assert stats["worker_restarts"] >= 2 and stats["workers_alive"] == 2
    assert not set(victims) & set(worker_pids(server))
    assert job["progress"]["levels_done"] == 4
    assert any(e["event"] == "requeued" for e in log), "the killed workers' tasks were not requeued"


def test_twenty_concurrent_small_jobs_all_complete(server):
    tiny = dict(TINY_SETTINGS, isovalues={"method": "uniform", "count": 1, "range": [3.0, 3.0]},
                transport={"samples": 1, "max_bounces": 2}, grid={"resolution": 4})
    vols = [sphere_values(10) * (1 + 0.01 * n) for n in range(20)]
    with server.client() as c, ThreadPoolExecutor(8) as pool:
        created = list(pool.map(lambda v: submit(c, v, tiny), vols))
        ids = [j["id"] for j in created]
        assert len(set(ids)) == 20
        jobs = [wait_until(c, i, done, timeout=180) for i in ids]
        listing = c.get("/jobs", params={"limit": 50}).json()
    assert all(j["state"] == "done" for j in jobs)
    assert listing["total"] >= 20
    created = [j["timings"]["created"] for j in listing["jobs"]]
    assert created == sorted(created, reverse=True), "GET /jobs lists newest first"
    by_age = sorted(jobs, key=lambda j: j["timings"]["created"])
    first_done = min(jobs, key=lambda j: j["timings"]["finished"])
    assert first_done["id"] in [j["id"] for j in by_age[:4]], "the oldest jobs are served first"


