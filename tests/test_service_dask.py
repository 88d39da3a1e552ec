"""The service on a real Dask cluster (a `dask scheduler` and `dask worker`s on loopback): it bakes
the same grid as local workers, survives a killed Dask worker and a killed server, and cancels
its futures."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from illumgrid.service.tasks import JobGoneError, RunnerError
from tests.kit.support import TINY_SETTINGS, make_job_folder, sphere_values
from tests.kit.servers import free_port
from tests.kit.support import assert_completes_keeping, done, finished_levels, exr_pixels, level_events, submit, wait_until
from tests.kit.support import wait_for

# The dask command line of this interpreter, not the script beside it: a script's first line may
# name another environment's Python (a copied virtual environment), whose illumgrid differs.
DASK_CLI = [sys.executable, "-m", "dask"]

# ~0.05-1.5 s per level set on this machine: a job is still running when we act on it.
SLOW = dict(TINY_SETTINGS, isovalues={"method": "uniform", "count": 6, "range": [3.0, 10.0]},
            transport={"samples": 800, "max_bounces": 6})


def _env() -> dict:
    env = dict(os.environ)
    env.pop("ILLUMGRID_TOKEN", None)
    return env


def _kill_session(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory):
    """A `dask scheduler` on a free loopback port and a client of it for inspecting its state."""
    from distributed import Client

    port = free_port()
    log = tmp_path_factory.mktemp("dask") / "scheduler.log"
    # Dask gives up on a task at the first death of its worker, so the runner's own resubmission
    # (not Dask's retry) is what a killed worker exercises.
    env = dict(_env(), DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES="0")
    with open(log, "wb") as out:
        proc = subprocess.Popen([*DASK_CLI, "scheduler", "--host", "127.0.0.1", "--port",
                                 str(port), "--no-dashboard"], stdout=out, stderr=subprocess.STDOUT,
                                env=env, start_new_session=True)
    address = f"tcp://127.0.0.1:{port}"
    try:
        client = Client(address, timeout="30s")
    except OSError as e:
        _kill_session(proc)
        raise RuntimeError(f"the dask scheduler did not start: {e}\n{log.read_text()[-2000:]}") from None
    yield address, client
    client.close()
    _kill_session(proc)


@pytest.fixture
def dask_workers(scheduler, tmp_path):
    """Start `dask worker` processes (1 process, 1 thread each) with `start()`; killed at the end."""
    address, client = scheduler
    started: list[subprocess.Popen] = []

    def start() -> subprocess.Popen:
        log = open(tmp_path / f"worker-{len(started)}.log", "wb")
        proc = subprocess.Popen([*DASK_CLI, "worker", address, "--nworkers", "1", "--nthreads",
                                 "1", "--no-dashboard"], stdout=log, stderr=subprocess.STDOUT,
                                env=_env(), cwd=str(tmp_path), start_new_session=True)
        log.close()
        started.append(proc)
        alive = sum(p.poll() is None for p in started)
        client.wait_for_workers(alive, timeout=60)
        return proc

    yield start
    for p in started:
        _kill_session(p)
    deadline = time.monotonic() + 10
    while client.scheduler_info(n_workers=-1)["workers"] and time.monotonic() < deadline:
        time.sleep(0.1)


def illumgrid_tasks_on(client) -> list[str]:
    """Keys of illumgrid tasks the scheduler holds now."""
    return client.run_on_scheduler(
        lambda dask_scheduler: [str(k) for k in dask_scheduler.tasks if str(k).startswith("illumgrid-")])


# ----------------------------------------------------------------------------- on a real cluster

def test_dask_bake_equals_the_local_runners_grid(scheduler, dask_workers, server_factory, tmp_path):
    address, client = scheduler
    dask_workers()
    on_dask = server_factory(tmp_path / "dask-data", scheduler=address)
    local = server_factory(tmp_path / "local-data", workers=1)
    values = sphere_values(24)
    grids = {}
    for name, server in (("dask", on_dask), ("local", local)):
        with server.client() as c:
            created = submit(c, values, TINY_SETTINGS)
            wait_until(c, created["id"], done)
            r = c.get(created["links"]["grid"])
            assert r.status_code == 200, r.text
            (tmp_path / f"{name}.exr").write_bytes(r.content)
            grids[name] = exr_pixels(tmp_path / f"{name}.exr")
            if name == "dask":
                log = c.get(created["links"]["log"]).json()["entries"]
                holders = {e["data"]["worker"] for e in log if e["event"] == "level_done"}
                assert all(h.startswith("dask-") for h in holders), holders
    prefixes = client.run_on_scheduler(lambda dask_scheduler: list(dask_scheduler.task_prefixes))
    assert any(p.startswith("illumgrid") for p in prefixes), f"no illumgrid task reached Dask: {prefixes}"
    assert grids["dask"].keys() == grids["local"].keys()
    for channel, pixels in grids["local"].items():
        np.testing.assert_array_equal(grids["dask"][channel], pixels,
                                      err_msg=f"{channel} differs between Dask and local workers")


def test_a_dask_worker_killed_mid_job_is_replaced_and_the_job_completes(
        scheduler, dask_workers, server_factory):
    address, client = scheduler
    first = dask_workers()
    server = server_factory(scheduler=address)
    with server.client() as c:
        job_id = submit(c, sphere_values(24), SLOW)["id"]
        job = wait_until(c, job_id, lambda j: j["progress"]["levels_done"] >= 1)
        _kill_session(first)  # SIGKILL to the worker and its nanny
        assert job["progress"]["levels_done"] < 6, "the bake finished before the kill; make it slower"
        wait_for(lambda: not client.scheduler_info(n_workers=-1)["workers"], "the scheduler to lose its worker", 30)
        assert c.get(f"/jobs/{job_id}").json()["state"] == "running", "a job without workers waits for one"
        dask_workers()
        job = wait_until(c, job_id, done)
        assert sorted(level_events(c, job_id)) == list(range(6)), "each level set done exactly once"
        assert c.get(f"/jobs/{job_id}/grid.exr").status_code == 200
        requeued = [e for e in c.get(f"/jobs/{job_id}/log").json()["entries"]
                    if e["event"] == "requeued"]
        assert requeued and all("died" in e["message"] for e in requeued), \
            f"the task Dask gave up on (KilledWorker) is requeued and resubmitted: {requeued}"
        assert c.get("/stats").json()["worker_restarts"] >= 1, "the lost Dask worker is counted"


def test_a_killed_server_resubmits_unfinished_level_sets_and_keeps_finished_ones(
        scheduler, dask_workers, server_factory, tmp_path):
    address, _ = scheduler
    dask_workers()
    data = tmp_path / "data"
    first = server_factory(data, scheduler=address)
    with first.client() as c:
        job_id = submit(c, sphere_values(24), SLOW)["id"]
        job = wait_until(c, job_id, lambda j: j["progress"]["levels_done"] >= 2)
    first.stop(signal.SIGKILL)
    assert job["progress"]["levels_done"] < 6, "the bake finished before the kill; make it slower"
    kept = finished_levels(data, job_id)
    assert len(kept) >= 2

    assert_completes_keeping(server_factory(data, scheduler=address), data, job_id, kept, levels=6)


def test_cancel_cancels_the_jobs_futures_on_the_cluster(scheduler, dask_workers, server_factory):
    address, client = scheduler
    dask_workers()
    server = server_factory(scheduler=address)
    settings = dict(SLOW, isovalues={"method": "uniform", "count": 8, "range": [3.0, 10.0]})
    with server.client() as c:
        job_id = submit(c, sphere_values(24), settings)["id"]
        wait_until(c, job_id, lambda j: j["progress"]["levels_done"] >= 1)
        assert illumgrid_tasks_on(client), "the job has futures on the cluster while it runs"
        r = c.delete(f"/jobs/{job_id}")
        assert r.status_code == 200 and r.json()["state"] == "cancelled", r.text
        deadline = time.monotonic() + 10
        while (keys := illumgrid_tasks_on(client)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not keys, f"the scheduler still holds the cancelled job's tasks: {keys}"
        levels = server.data_dir / "jobs" / job_id / "levels"
        # A level set already running when its future was cancelled may finish (Dask cannot stop a
        # running task); once no worker executes anything, nothing of the job is left to write.
        wait_for(lambda: sum(client.run(lambda dask_worker: dask_worker.state.executing_count).values()) == 0,
                 "the workers to finish what they were running", 30)
        assert not illumgrid_tasks_on(client), "nothing of the cancelled job should start again"
        assert len(list(levels.glob("level_*.npz"))) < 8, "the cancelled job's level sets did not all finish"
        assert c.get(f"/jobs/{job_id}").json()["state"] == "cancelled"


def test_an_embedded_local_cluster_bakes_a_job(server_factory):
    server = server_factory(scheduler="local", workers=2)
    with server.client() as c:
        job_id = submit(c, sphere_values(16), TINY_SETTINGS)["id"]
        wait_until(c, job_id, done)
        stats = c.get("/stats").json()
    assert stats["workers_configured"] == 2 and stats["workers_alive"] == 2, stats


# ----------------------------------------------------------------------------- the task functions

def test_illuminate_task_writes_the_level_result_and_reuses_it(tmp_path):
    from illumgrid.service.dask_runner import illuminate_task
    from illumgrid.worker.bake import LevelResult, illuminate_level

    files, volume, plan = make_job_folder(tmp_path / "data", job_id="A" * 16)
    outcome = illuminate_task(str(files.root), plan.to_json(), 1)
    written = LevelResult.load(files.level_npz(1))
    expected = illuminate_level(volume, plan, 1)
    np.testing.assert_array_equal(written.total, expected.total)
    np.testing.assert_array_equal(written.wall_total, expected.wall_total)
    assert outcome.rays == expected.stats["rays"] > 0 and "reused" not in outcome.message
    mtime = files.level_npz(1).stat().st_mtime_ns
    again = illuminate_task(str(files.root), plan.to_json(), 1)
    assert "reused" in again.message and files.level_npz(1).stat().st_mtime_ns == mtime
    assert not list(files.level_npz(1).parent.glob(".*")), "no temporary file is left behind"


def test_a_task_of_a_deleted_job_writes_nothing(tmp_path):
    import shutil

    from illumgrid.service.dask_runner import illuminate_task

    files, _, plan = make_job_folder(tmp_path / "data", job_id="A" * 16)
    plan_json = plan.to_json()
    illuminate_task(str(files.root), plan_json, 0)
    shutil.rmtree(files.root)
    with pytest.raises(JobGoneError):
        illuminate_task(str(files.root), plan_json, 1)
    assert not files.root.exists(), "the deleted job's folder was recreated"


def test_scheduler_address_is_checked_before_serving():
    from illumgrid.service.dask_runner import check_scheduler_address

    with pytest.raises(RunnerError, match="tcp://HOST:PORT"):
        check_scheduler_address("http://127.0.0.1")
    with pytest.raises(RunnerError, match="no Dask scheduler answers"):
        check_scheduler_address(f"tcp://127.0.0.1:{free_port()}", timeout=2.0)


# ----------------------------------------------------------------------------- a volume read in slabs

# A 40^3 volume on an 8-point grid: extracted at a step of 2 (5.6 samples per grid cell).
COARSENED = dict(TINY_SETTINGS, isovalues={"method": "uniform", "count": 3, "range": [5.0, 15.0]})


def _on_disk(tmp_path, values, spacing=(0.5, 0.5, 1.0), origin=(-3.0, 1.0, 2.0)):
    from illumgrid.worker.formats import save_normalised
    from illumgrid.worker.volume import Volume
    from illumgrid.worker.formats.volumefile import NpyVolume

    volume = Volume(values, spacing, origin)
    np.save(tmp_path / "v.npy", volume.values)
    save_normalised(volume, tmp_path / "volume.npy")
    return volume, NpyVolume.open(tmp_path / "v.npy", spacing, origin), NpyVolume.open(tmp_path / "volume.npy", spacing, origin)


@pytest.mark.parametrize("whole_numbers", [False, True])
def test_a_volume_read_in_slabs_gives_the_block_mean_hash_and_plan_of_the_volume_in_memory(tmp_path, whole_numbers):
    from illumgrid.worker.bake import BakeSettings, bake_geometry, plan_bake
    from illumgrid.worker.levelset import block_mean

    values = sphere_values(40) * 7.3
    values = np.round(values) if whole_numbers else values
    volume, npy, npz = _on_disk(tmp_path, values)
    settings = BakeSettings.model_validate(dict(COARSENED, isovalues={"method": "uniform", "count": 5}))
    _, step = bake_geometry(npy.mapped(), settings)
    assert step[0] != step[2] and min(step) > 1, f"the test wants an anisotropic coarsening step, got {step}"
    expected = block_mean(volume, step)
    for stored in (npy, npz):
        coarse, summary = stored.block_mean(step, rows=3)  # pieces of 3 coarse rows
        np.testing.assert_array_equal(coarse.values, expected.values, err_msg="block mean read in slabs")
        assert (coarse.spacing, coarse.origin) == (expected.spacing, expected.origin)
        assert stored.content_hash() == volume.content_hash(), "the hash over slabs is the volume's"
        assert (summary.distinct is not None) == whole_numbers
        plan = plan_bake(stored.mapped(), settings, summary=summary, coarse=coarse, volume_hash=stored.content_hash())
        in_memory = plan_bake(volume, settings)
        assert plan.isovalues == in_memory.isovalues and plan.hash == in_memory.hash, \
            (plan.isovalues, in_memory.isovalues)
        lo, hi = volume.bounds()
        points = np.random.default_rng(0).uniform(lo - 2.0, hi + 2.0, size=(2000, 3))  # some outside
        np.testing.assert_array_equal(stored.mapped().sample_trilinear(points), volume.sample_trilinear(points),
                                      err_msg="look-ups read plane by plane from the file")


def test_a_volume_file_baked_on_dask_gives_the_grid_of_the_bake_in_memory(scheduler, dask_workers, tmp_path):
    from illumgrid.service.dask_runner import bake_file
    from illumgrid.worker.bake import BakeSettings
    from illumgrid.worker.driver import bake

    _, client = scheduler
    dask_workers()
    dask_workers()
    volume, npy, _ = _on_disk(tmp_path, sphere_values(40))
    settings = BakeSettings.model_validate(COARSENED)
    stages = []
    plan, on_dask = bake_file(client, npy, settings, rows=4, progress=lambda *a: stages.append(a))
    in_memory_plan, in_memory = bake(volume, settings, processes=1)
    assert max(plan.extraction_step) > 1 and plan.hash == in_memory_plan.hash
    rows = [a for a in stages if a[0] == "rows"]
    assert rows[-1][1] == rows[-1][2] > 1 and ("levels", 3, 3) in stages, stages
    pids = {r["pid"] for r in on_dask.meta["levels"]}
    assert len(pids) >= 1 and os.getpid() not in pids, "the level sets were lit on the workers"
    for name in ("total", "indirect"):
        np.testing.assert_array_equal(getattr(on_dask.grid, name), getattr(in_memory.grid, name),
                                      err_msg=f"grid {name}: Dask from the file against the bake in memory")
    np.testing.assert_array_equal(on_dask.walls.total, in_memory.walls.total)
    np.testing.assert_array_equal(on_dask.levels.values, in_memory.levels.values)
    assert on_dask.meta["error_estimate"] is not None, "the bake driver estimates every bake's error"
    assert on_dask.meta["error_estimate"] == in_memory.meta["error_estimate"]


def test_a_level_task_holds_only_the_block_mean_read_from_the_normalised_file(tmp_path):
    from illumgrid.service import dask_runner
    from illumgrid.worker.bake import LevelResult, illuminate_level

    files, volume, plan = make_job_folder(tmp_path / "data", settings=COARSENED, n=40, job_id="B" * 16)
    assert plan.extraction_step == (2, 2, 2)
    dask_runner.illuminate_task(str(files.root), plan.to_json(), 2)
    held = dask_runner._cached["level"][1]
    assert held.volume.values.shape == (20, 20, 20), "the worker keeps the block mean, not the volume"
    expected = illuminate_level(volume, plan, 2)
    written = LevelResult.load(files.level_npz(2))
    np.testing.assert_array_equal(written.total, expected.total)
    np.testing.assert_array_equal(written.points, expected.points)
    whole = dask_runner._job_inputs(files.root, plan.to_json(), level=False)[1]
    assert isinstance(whole.values.base, np.memmap) or isinstance(whole.values, np.memmap), \
        "the assembly reads the volume through a memory map"
