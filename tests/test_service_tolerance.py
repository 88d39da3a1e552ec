"""A job submitted with a tolerance (and a budget) bakes in rounds through the service as
`worker.driver.bake_to_tolerance` does in one process: the same isovalues, estimate and reason to
stop, reported by `GET /jobs/{id}` and in the grid file's header; bad values are refused by name,
and a worker and the server killed in a later round leave a job that completes the same."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from illumgrid.service.records import ASSEMBLE
from illumgrid.service.store import Store
from illumgrid.service.tasks import compute_task, write_tolerance
from illumgrid.worker.bake import BakeSettings, plan_bake
from illumgrid.worker.gridfile import read_grid
from illumgrid.worker.rounds import Budget
from illumgrid.worker.driver import bake_to_tolerance
from illumgrid.worker.volume import Volume
from tests.kit.support import done, make_job_folder, npy_bytes, sphere_values, wait_until, worker_pids

# Balls (normals out) at 5 isovalues, few paths: round 0 traces in well under a second.
BALL = {"isovalues": {"method": "uniform", "count": 5, "range": [-7.5, -2.5]},
        "transport": {"samples": 32, "max_bounces": 3}, "grid": {"resolution": 12, "level_resolution": 8},
        "wall_resolution": 2, "wall_samples": 8}
OUT_OF_REACH = 1e-4  # a tolerance no round meets: the budget or the rounds end the bake


def ball() -> Volume:
    return Volume(-sphere_values(16), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))


def submit(c, settings: dict = BALL, **fields) -> dict:
    r = c.post("/jobs", files={"file": ("ball.npy", npy_bytes(ball().values))},
               data={"settings": json.dumps(settings), **fields})
    assert r.status_code == 202, r.text
    return r.json()


def reference(settings: dict, tolerance: float, budget_rays_per_round0: float):
    """`bake_to_tolerance` in this process, its ray budget a multiple of round 0's rays; and that budget."""
    s = BakeSettings.model_validate(settings)
    first = bake_to_tolerance(ball(), s, tolerance=tolerance, processes=1, max_rounds=1)
    budget = budget_rays_per_round0 * first.rounds[0]["rays"]
    return bake_to_tolerance(ball(), s, tolerance=tolerance, budget=Budget(rays=budget), processes=1), budget


def header(c, job_id: str, tmp_path):
    r = c.get(f"/jobs/{job_id}/grid.exr")
    assert r.status_code == 200, r.text
    path = tmp_path / f"{job_id}.exr"
    path.write_bytes(r.content)
    return read_grid(path)


def assert_same_bake(job: dict, ref, gf) -> None:
    """The job's report, its grid file's header and the one-process bake `ref` agree."""
    tol = job["tolerance"]
    assert tol["stopped"] == ref.stopped == gf.bake_meta["stopped"], (tol, ref.stopped)
    assert job["isovalues"] == pytest.approx(list(ref.plan.isovalues)) == list(gf.isovalues)
    assert [r["round"] for r in tol["rounds"]] == [r["round"] for r in ref.rounds] == \
        [r["round"] for r in gf.bake_meta["rounds"]]
    assert [r["estimate"] for r in tol["rounds"]] == pytest.approx([r["estimate"] for r in ref.rounds])
    assert tol["rounds"][-1]["estimate"] == pytest.approx(gf.error_overall, rel=1e-6)
    assert job["error_estimate"]["overall"] == pytest.approx(ref.estimate.overall, rel=1e-6)
    assert [r["rays"] for r in tol["rounds"]] == [r["rays"] for r in ref.rounds], "rays are the seed's"


def test_a_tolerance_out_of_reach_adds_rounds_as_the_one_process_bake_does(server, tmp_path):
    ref, budget = reference(BALL, OUT_OF_REACH, 3.0)
    assert len(ref.rounds) >= 2, "the reference should need more than round 0"
    with server.client() as c:
        created = submit(c, tolerance=f"{OUT_OF_REACH:g}", budget=f"{budget:.0f}rays")
        assert created["levels_total"] == 5
        seen, job = [], None
        while not job or job["state"] != "done":
            job = c.get(f"/jobs/{created['id']}").json()
            assert job["state"] in ("queued", "running", "done"), job
            seen.append((job["progress"]["fraction"], job["grid_version"], job["tolerance"]["round"]))
            time.sleep(0.05)
        gf = header(c, created["id"], tmp_path)
    assert job["plan_hash"] == plan_bake(ball(), BakeSettings.model_validate(BALL)).hash
    assert_same_bake(job, ref, gf)
    tol = job["tolerance"]
    assert tol["tolerance"] == OUT_OF_REACH and tol["budget_rays"] == pytest.approx(budget, abs=1)
    assert tol["round"] == len(tol["rounds"]) - 1 >= 1
    assert tol["rounds"][0]["added"] + tol["rounds"][0]["traced_again"] > 0
    assert job["progress"]["levels_total"] > 5, "later rounds are level tasks of their own"
    assert len(job["isovalues"]) > 5 or tol["rounds"][0]["traced_again"] > 0
    assert job["grid_versions"] == len(tol["rounds"]), "a partial grid after each round but the last"
    for a, b in zip(seen, seen[1:]):
        assert b[0] >= a[0] and b[1] >= a[1] and b[2] >= a[2], f"progress went back: {a} -> {b}"


def test_a_tolerance_met_stops_after_round_0_and_a_small_budget_before_round_1(server, tmp_path):
    (tmp_path / "ball.npy").write_bytes(npy_bytes(ball().values))
    (tmp_path / "ball.json").write_text(json.dumps(BALL))
    with server.client() as c:
        poor = submit(c, tolerance="0.01%", budget="1rays")["id"]
        plain = submit(c)["id"]
        cli = subprocess.run([sys.executable, "-m", "illumgrid.cli.main", "submit", str(tmp_path / "ball.npy"),
                              "--server", server.url, "--settings", str(tmp_path / "ball.json"),
                              "--tolerance", "50%", "--wait"], capture_output=True, text=True, timeout=120)
        assert cli.returncode == 0, cli.stderr
        assert "tolerance 50.0%: round 0, estimated error" in cli.stdout and "stopped: met" in cli.stdout, cli.stdout
        met = cli.stdout.split()[1].rstrip(":")
        jobs = {k: wait_until(c, j, done) for k, j in (("met", met), ("budget", poor), ("plain", plain))}
        files = {k: header(c, jobs[k]["id"], tmp_path) for k in jobs}
    for why in ("met", "budget"):
        job, gf = jobs[why], files[why]
        tol = job["tolerance"]
        assert tol["stopped"] == why == gf.bake_meta["stopped"], tol
        assert [r["round"] for r in tol["rounds"]] == [0] and job["progress"]["levels_total"] == 5
        assert tol["rounds"][0]["estimate"] == pytest.approx(gf.error_overall, rel=1e-6)
        assert job["grid_versions"] == 1 and job["progress"]["fraction"] == 1.0
    assert jobs["met"]["tolerance"]["budget_rays"] is None and jobs["budget"]["tolerance"]["budget_rays"] == 1
    assert jobs["plain"]["tolerance"] is None and "stopped" not in files["plain"].bake_meta
    assert files["met"].error_overall == pytest.approx(files["plain"].error_overall), \
        "round 0 of a bake to a tolerance is the plain bake"


BAD = [({"tolerance": "lots"}, "tolerance"), ({"tolerance": "300%"}, "tolerance"), ({"tolerance": "0"}, "tolerance"),
       ({"tolerance": "3%", "budget": "fast"}, "budget"), ({"tolerance": "3%", "budget": "-5min"}, "budget"),
       ({"budget": "300s"}, "budget"),
       ({"tolerance": "3%", "settings": json.dumps({"grid": {"level_resolution": 0}})}, "tolerance")]


def test_a_bad_tolerance_or_budget_is_refused_naming_the_field(server):
    with server.client() as c:
        for fields, named in BAD:
            r = c.post("/jobs", files={"file": ("ball.npy", npy_bytes(ball().values))}, data=fields)
            assert r.status_code == 422, (fields, r.text)
            assert r.json()["detail"].startswith(f"invalid {named}:"), (fields, r.json())
        assert c.get("/jobs").json()["total"] == 0, "a refused job leaves nothing queued"


# More paths: a later round's level sets take long enough to be killed in the middle of.
SLOWER = dict(BALL, transport={"samples": 600, "max_bounces": 3})


def test_a_worker_and_the_server_killed_in_a_later_round_leave_a_job_that_completes_the_same(
        server_factory, tmp_path):
    ref, budget = reference(SLOWER, OUT_OF_REACH, 2.5)
    assert len(ref.rounds) >= 2, "the reference should need more than round 0"
    data = tmp_path / "data"
    first = server_factory(data)
    with first.client() as c:
        job_id = submit(c, SLOWER, tolerance=f"{OUT_OF_REACH:g}", budget=f"{budget:.0f}rays")["id"]
        deadline = time.monotonic() + 60
        while not ((at_kill := c.get(f"/jobs/{job_id}").json())["tolerance"]["round"] >= 1
                   and at_kill["progress"]["levels_done"] < at_kill["progress"]["levels_total"]):
            assert at_kill["state"] in ("queued", "running") and time.monotonic() < deadline, \
                f"the job left round 1 before it could be killed there: {at_kill}"
            time.sleep(0.02)  # round 1 traces for well under a second
    os.kill(worker_pids(first)[0], signal.SIGKILL)
    time.sleep(0.2)
    first.stop(signal.SIGKILL)
    assert at_kill["state"] == "running", at_kill

    second = server_factory(data)
    with second.client() as c:
        job = wait_until(c, job_id, done, timeout=60)
        gf = header(c, job_id, tmp_path)
        requeued = [e for e in c.get(f"/jobs/{job_id}/log").json()["entries"] if e["event"] == "requeued"]
    assert requeued, "the killed round's tasks should have been requeued"
    assert_same_bake(job, ref, gf)


def test_an_assembly_that_died_before_reporting_decides_the_same_when_claimed_again(tmp_path):
    settings = dict(BALL, seed=3)
    files, volume, plan = make_job_folder(tmp_path / "data", settings, values=ball().values)
    store = Store(tmp_path / "data")
    spec = write_tolerance(files, OUT_OF_REACH, Budget(), max_rounds=2)
    job_id = files.root.name
    store.create_job(job_id, filename="v.npy", plan=plan, volume={}, tolerance=spec)
    died = None
    while (claim := store.claim("host:1")) is not None:
        outcome = compute_task(files, volume, plan, claim.idx)
        if claim.idx == ASSEMBLE and died is None:  # its worker dies: the round file and partial grid are left
            died = outcome.rounds
            assert files.round_json(1).exists(), died
            store.release("host:1", count_attempt=True)
            continue
        if claim.idx == ASSEMBLE and outcome.rounds.get("next"):
            assert outcome.rounds == died, "the assembly claimed again decided otherwise"
        assert store.complete(claim, **outcome.fields())
    job = store.get_job(job_id)
    assert job.state.value == "done", job.error
    assert [h["round"] for h in job.rounds["history"]] == [0, 1] and job.rounds["stopped"] == "rounds"
    assert job.rounds["history"][0] == died["report"]
