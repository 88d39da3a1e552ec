"""A server stopped mid-job (gracefully or with SIGKILL) resumes it on restart, keeping the level
sets it had finished."""
from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest

from tests.kit.support import TINY_SETTINGS, sphere_values
from tests.kit.support import assert_completes_keeping, finished_levels, submit, wait_failed, wait_until, worker_pids

SLOW = dict(TINY_SETTINGS, isovalues={"method": "uniform", "count": 6, "range": [3.0, 10.0]},
            transport={"samples": 2000, "max_bounces": 6})  # ~0.1-1 s per level set


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_restart_resumes_without_redoing_finished_level_sets(server_factory, tmp_path, sig):
    data = tmp_path / "data"
    first = server_factory(data)
    with first.client() as c:
        job_id = submit(c, sphere_values(24), SLOW)["id"]
        job = wait_until(c, job_id, lambda j: j["progress"]["levels_done"] >= 2)
    workers = worker_pids(first)
    first.proc.send_signal(sig)
    first.proc.wait(15)
    p = job["progress"]
    assert p["levels_done"] < 6, "the bake finished before the stop; make it slower"
    assert p["fraction"] == p["levels_done"] / 6 and p["eta_seconds"] > 0, p
    deadline = time.monotonic() + 5
    while any(alive(p) for p in workers):
        assert time.monotonic() < deadline, "worker processes outlived their server by 5 s"
        time.sleep(0.1)
    first.stop()
    kept = finished_levels(data, job_id)
    assert len(kept) >= 2

    assert_completes_keeping(server_factory(data), data, job_id, kept, levels=6)


def test_a_task_that_raises_fails_its_job_with_the_reason(server_factory, tmp_path):
    data = tmp_path / "data"
    first = server_factory(data, workers=0)
    with first.client() as c:
        job_id = submit(c, sphere_values(16), TINY_SETTINGS)["id"]
    first.stop()
    (data / "jobs" / job_id / "volume.npy").write_bytes(b"not a volume")  # the disk lost it

    second = server_factory(data)
    with second.client() as c:
        job = wait_failed(c, job_id)
        assert "volume.npy" in job["error"] and "level set" in job["error"], job["error"]
        assert c.get(f"/jobs/{job_id}/grid.exr").status_code == 409
        events = [e["event"] for e in c.get(f"/jobs/{job_id}/log").json()["entries"]]
        assert events[-1] == "failed"
        assert c.get("/stats").json()["workers_alive"] == 2, "a failing task must not kill workers"
