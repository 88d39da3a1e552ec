"""Faults the service survives: a full disk, a database locked by another process, result files
damaged on disk. (Workers and the server killed mid-job: tests/test_service_jobs.py and
tests/test_service_restart.py.)"""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from tests.kit.support import database_locked, done, exr_pixels, submit, wait_failed, wait_until
from tests.kit.support import fill, small_disk
from tests.kit.support import TINY_SETTINGS, npy_bytes, sphere_values


def expect(r, status: int, *words: str) -> dict:
    assert r.status_code == status, f"expected {status}, got {r.status_code}: {r.text}"
    body = r.json()
    for w in words:
        assert w.lower() in body["detail"].lower(), f"{w!r} not named in {body['detail']!r}"
    return body


# ----------------------------------------------------------------------------- a full disk

def test_full_disk_fails_the_bake_with_a_message_and_the_server_keeps_answering(tmp_path, server_factory):
    with small_disk(tmp_path / "disk", 8 << 20) as disk:
        full_disk_case(disk, server_factory)


def full_disk_case(small_disk: Path, server_factory) -> None:
    """An 8 MiB disk: a job whose level result does not fit fails with a message, an upload
    that does not fit is a 507, and with room again the service bakes."""
    data = small_disk / "data"
    big = dict(TINY_SETTINGS, isovalues={"method": "uniform", "count": 1, "range": [28.0, 28.0]},
               grid={"resolution": 96})  # a level result of ~1 MB
    first = server_factory(data, workers=0)
    with first.client() as c:
        job_id = submit(c, sphere_values(64), big)["id"]
    first.stop()
    filler = fill(small_disk, leave_bytes=400 << 10)  # room for the database, not for the result

    second = server_factory(data)
    with second.client() as c:
        job = wait_failed(c, job_id)
        assert "no space left" in job["error"].lower(), job["error"]
        left = list((data / "jobs" / job_id).rglob(".*"))
        assert not left, f"the failed write left its temporary files: {left}"
        expect(c.get(f"/jobs/{job_id}/grid.exr"), 409)
        # An upload that does not fit is refused with a message and leaves nothing behind.
        expect(c.post("/jobs", files={"file": ("v.npy", npy_bytes(sphere_values(64)))},
                      data={"settings": json.dumps(TINY_SETTINGS)}), 507, "disk is full")
        assert not list((data / "incoming").iterdir()), "a refused upload left its part file"
        assert c.get("/healthz").status_code == 200 and c.get("/jobs").status_code == 200
        assert c.get("/stats").status_code == 200
        filler.unlink()
        # With room again the service works: the new job bakes and its grid is served.
        again = submit(c, sphere_values(16), TINY_SETTINGS)["id"]
        wait_until(c, again, done, timeout=60)
        assert c.get(f"/jobs/{again}/grid.exr").status_code == 200
        # Whatever lies under a result's own name is whole (written to a temporary file first).
        from illumgrid.worker.bake import LevelResult

        for path in (data / "jobs" / job_id / "levels").glob("level_*.npz"):
            LevelResult.load(path)


# ----------------------------------------------------------------------------- a locked database


def test_database_locked_by_another_process_is_503_with_a_message_never_500(server_factory, tmp_path):
    s = server_factory(workers=0, db_busy_timeout_s=0.5)
    with s.client() as c:
        job_id = submit(c, sphere_values(12), TINY_SETTINGS)["id"]
        with database_locked(s.data_dir / "illumgrid.db", 4):
            r = c.post("/jobs", files={"file": ("v.npy", npy_bytes(sphere_values(12)))},
                       data={"settings": json.dumps(TINY_SETTINGS)})
            expect(r, 503, "database", "locked")
            assert int(r.headers["retry-after"]) > 0
            expect(c.delete(f"/jobs/{job_id}"), 503, "locked")
            # Reads go on: the WAL lets readers past a writer.
            assert c.get(f"/jobs/{job_id}").json()["state"] == "queued"
            assert c.get("/jobs").status_code == 200 and c.get("/stats").status_code == 200
        assert not list((s.data_dir / "incoming").iterdir())
        assert [p.name for p in (s.data_dir / "jobs").iterdir()] == [job_id], \
            "the refused upload left a job folder"
        assert c.post("/jobs", files={"file": ("v.npy", npy_bytes(sphere_values(12)))},
                      data={"settings": json.dumps(TINY_SETTINGS)}).status_code == 202
        assert c.delete(f"/jobs/{job_id}").status_code == 200


# ----------------------------------------------------------------------------- damaged results

def garble(path: Path, at: float = 0.5) -> None:
    """Flip a run of bytes in the middle of a file, keeping its size."""
    data = bytearray(path.read_bytes())
    k = int(len(data) * at)
    data[k:k + 64] = bytes(b ^ 0x5A for b in data[k:k + 64])
    path.write_bytes(bytes(data))


def assert_same_grid(a: bytes, b: bytes, tmp_path: Path) -> None:
    """Two grid files hold the same pixels (headers differ in their timings)."""
    (tmp_path / "a.exr").write_bytes(a)
    (tmp_path / "b.exr").write_bytes(b)
    pa, pb = exr_pixels(tmp_path / "a.exr"), exr_pixels(tmp_path / "b.exr")
    assert pa.keys() == pb.keys()
    for name in pa:
        np.testing.assert_array_equal(pa[name], pb[name], err_msg=f"rebuilt grid: {name} differs")


def log_events(c, job_id: str) -> list[tuple[str, int | None]]:
    return [(e["event"], e["task"]) for e in c.get(f"/jobs/{job_id}/log").json()["entries"]]


def test_damaged_grid_is_not_served_but_assembled_again(server, tmp_path):
    with server.client() as c:
        job_id = submit(c, sphere_values(20), TINY_SETTINGS)["id"]
        wait_until(c, job_id, done)
        good = c.get(f"/jobs/{job_id}/grid.exr").content
        grid = server.data_dir / "jobs" / job_id / "grid.exr"
        with open(grid, "r+b") as f:
            f.truncate(len(good) // 2)
        r = c.get(f"/jobs/{job_id}/grid.exr")
        expect(r, 503, "damaged")
        assert "retry-after" in r.headers
        wait_until(c, job_id, done, timeout=60)
        assert_same_grid(c.get(f"/jobs/{job_id}/grid.exr").content, good, tmp_path)
        events = log_events(c, job_id)
    assert ("damaged", -1) in events and events.count(("assemble_done", -1)) == 2, events
    assert events.count(("level_done", 0)) == 1, "intact level sets must not be recomputed"


def test_garbled_level_result_is_recomputed_before_the_grid_is_assembled(server, tmp_path):
    with server.client() as c:
        job_id = submit(c, sphere_values(20), TINY_SETTINGS)["id"]
        wait_until(c, job_id, done)
        good = c.get(f"/jobs/{job_id}/grid.exr").content
        root = server.data_dir / "jobs" / job_id
        garble(root / "levels" / "level_0001.npz")
        garble(root / "grid.exr")
        expect(c.get(f"/jobs/{job_id}/grid.exr"), 503, "damaged")
        wait_until(c, job_id, done, timeout=60)
        assert_same_grid(c.get(f"/jobs/{job_id}/grid.exr").content, good, tmp_path)
        events = log_events(c, job_id)
    assert ("damaged", 1) in events, events
    assert events.count(("level_done", 1)) == 2 and events.count(("level_done", 0)) == 1, events


def test_a_damaged_volume_file_is_never_served_nor_baked(shared_server):
    """The job's one volume file: served only while it matches its checksum, baked only while it
    matches the plan's hash; damaged, the download is a 404 naming it and a queued level fails."""
    from illumgrid.service.store import Store
    from illumgrid.service.tasks import load_job
    from illumgrid.service.records import JobFiles
    from illumgrid.worker.formats import VolumeFormatError

    values = sphere_values(12)
    with shared_server.client() as c:
        created = submit(c, values, TINY_SETTINGS)
        npy = shared_server.data_dir / "jobs" / created["id"] / "volume.npy"
        got = c.get(created["links"]["volume"], headers={"accept-encoding": "identity"})
        assert got.status_code == 200, got.text
        np.testing.assert_array_equal(np.load(io.BytesIO(got.content)), values)
        garble(npy, at=0.9)
        got = c.get(created["links"]["volume"], headers={"accept-encoding": "identity"})
        assert got.status_code == 404 and "volume file" in got.json()["detail"], got.text
        with pytest.raises(VolumeFormatError, match="volume.npy.*damaged"):
            load_job(JobFiles(npy.parent), Store(shared_server.data_dir).get_job(created["id"]).plan)
        npy.unlink()
        got = c.get(created["links"]["volume"], headers={"accept-encoding": "identity"})
        assert got.status_code == 404, got.text
        c.delete(f"/jobs/{created['id']}")
