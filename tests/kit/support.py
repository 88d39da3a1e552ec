"""What the tests share (fixtures stay in conftest.py): small volumes and settings, submitting
and waiting for jobs, reading their files, small store jobs and grid files, a database held
locked by another process, opening a page in Chromium, and reading hostile volume files
without hanging."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
import numpy as np
from illumgrid.service.store import Store, new_job_id
from illumgrid.worker.grid import GridSpec, IlluminationGrid
from illumgrid.worker.files import DISK_LIMIT_ENV, free_bytes
from illumgrid.worker.gridfile import WallSamples
import subprocess
import sys
from contextlib import contextmanager
import signal

from hypothesis import HealthCheck, settings


FINAL = ("done", "failed", "cancelled")


def submit(client, values: np.ndarray, settings: dict) -> dict:
    r = client.post("/jobs", files={"file": ("sphere.npy", npy_bytes(values))},
                    data={"settings": json.dumps(settings)})
    assert r.status_code == 202, r.text
    return r.json()


def wait_until(client, job_id: str, pred, timeout: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/jobs/{job_id}").json()
        if pred(job):
            return job
        assert time.monotonic() < deadline, f"timed out; job is {job['state']}: {job}"
        assert not (job["state"] in FINAL and job["state"] != "done"), f"job ended badly: {job}"
        time.sleep(0.2)


def wait_for(condition, what: str, timeout: float = 60.0):
    """Poll `condition()` until it returns a true value (returned), failing after `timeout` s
    with what was awaited: a wait on an event, not a fixed sleep."""
    deadline = time.monotonic() + timeout
    while not (value := condition()):
        assert time.monotonic() < deadline, f"timed out after {timeout:g} s waiting for {what}"
        time.sleep(0.05)
    return value


def wait_failed(client, job_id: str, timeout: float = 60.0) -> dict:
    """Poll until the job has failed; it may only be queued or running before."""
    deadline = time.monotonic() + timeout
    while (job := client.get(f"/jobs/{job_id}").json())["state"] != "failed":
        assert job["state"] in ("queued", "running") and time.monotonic() < deadline, job
        time.sleep(0.2)
    return job


def done(job) -> bool:
    return job["state"] == "done"


def level_events(client, job_id: str) -> list[int]:
    return [e["task"] for e in client.get(f"/jobs/{job_id}/log").json()["entries"]
            if e["event"] == "level_done"]


def worker_pids(server) -> list[int]:
    """The server's child processes (its workers), from /proc."""
    path = Path(f"/proc/{server.proc.pid}/task/{server.proc.pid}/children")
    return [int(p) for p in path.read_text().split()]


def exr_pixels(path) -> dict[str, np.ndarray]:
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        return {f"{n}/{name}": np.array(ch.pixels) for n, part in enumerate(f.parts)
                for name, ch in part.channels.items()}


def finished_levels(data: Path, job_id: str) -> dict:
    """Level results already on disk, with their modification times (ns)."""
    return {p.name: p.stat().st_mtime_ns for p in (data / "jobs" / job_id / "levels").glob("level_*.npz")}


def assert_completes_keeping(server, data: Path, job_id: str, kept: dict, levels: int) -> None:
    """The restarted `server` finishes the job, doing each level set once, leaving `kept` untouched."""
    with server.client() as c:
        wait_until(c, job_id, done)
        events = level_events(c, job_id)
        assert c.get(f"/jobs/{job_id}/grid.exr").status_code == 200
    assert sorted(events) == list(range(levels)), f"each level set done exactly once, got {events}"
    now = finished_levels(data, job_id)
    for name, mtime in kept.items():
        assert now[name] == mtime, f"{name} was recomputed"


def tiny_plan(levels: int = 3):
    """A real `BakePlan` of `levels` explicit isovalues on an 8^3 ramp (nothing traced): what a
    store test queues when only the job's tasks matter."""
    from illumgrid.worker.bake import BakeSettings, plan_bake
    from illumgrid.worker.volume import Volume

    ramp = np.broadcast_to(np.arange(8, dtype=np.float32), (8, 8, 8)).copy()
    values = [0.5 + 6.0 * (k + 0.5) / levels for k in range(levels)]
    return plan_bake(Volume(ramp), BakeSettings.model_validate({"isovalues": {"method": "explicit", "values": values}}))


def add_job(store: Store, levels: int = 3) -> str:
    job_id = new_job_id()
    store.create_job(job_id, filename="v.npy", plan=tiny_plan(levels),
                     volume={"shape_zyx": [4, 4, 4], "spacing": [1, 1, 1], "origin": [0, 0, 0],
                             "value_range": [0, 1], "filename": "v.npy", "content_hash": "x"})
    return job_id


def finish(store: Store, claim):
    assert store.complete(claim, seconds=0.1, rays=10)


def sample_bake(rng, dims=(5, 4, 3), n=7, levels=3):
    spec = GridSpec(dims, (-1.0, 2.0, 0.5), (0.5, 0.25, 1.5))
    rgb = rng.uniform(0, 20, spec.shape + (3,))
    alpha = rng.uniform(0, 1, spec.shape)
    grid = IlluminationGrid.from_rgb(rgb, 0.3 * rgb, alpha, spec)
    walls = WallSamples(
        vertices=rng.normal(size=(n, 3)), normals=rng.normal(size=(n, 3)), albedo=rng.uniform(size=(n, 3)),
        faces=rng.integers(0, n, (4, 3)), total=rng.uniform(0, 5, (levels, n, 3)), indirect=rng.uniform(0, 1, (levels, n, 3)),
    )
    meta = {"isovalues": np.linspace(0.1, 0.9, levels), "scene": json.dumps({"up": "+z"}), "bake": {"method": "bracket", "hash": "ab12"},
            "volume_dims": (40, 30, 20), "volume_origin": (-1.0, 2.0, 0.5), "volume_spacing": (0.05, 0.0333, 0.225)}
    return grid, walls, meta


LOCKER = """
import sqlite3, sys, time
db = sqlite3.connect(sys.argv[1], isolation_level=None)
db.execute("BEGIN IMMEDIATE")
print("locked", flush=True)
time.sleep(float(sys.argv[2]))
db.execute("ROLLBACK")
"""


@contextmanager
def database_locked(db_path: Path, seconds: float):
    """Another process holds the write lock of the database for `seconds` from entry; the block
    runs while it does, and leaving it waits for the lock to end."""
    locker = subprocess.Popen([sys.executable, "-c", LOCKER, str(db_path), str(seconds)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert locker.stdout.readline().strip() == "locked", "the locking process did not start"
        yield
    finally:
        locker.wait(seconds + 10)


def sphere_values(n: int = 24) -> np.ndarray:
    """(n, n, n) float32 distance from the centre (voxel units): its level sets are spheres."""
    k, j, i = np.mgrid[0:n, 0:n, 0:n].astype(np.float32)
    c = (n - 1) / 2
    return np.sqrt((i - c) ** 2 + (j - c) ** 2 + (k - c) ** 2).astype(np.float32)


def npy_bytes(values: np.ndarray) -> bytes:
    """The bytes of `values` saved as a .npy file."""
    import io

    buf = io.BytesIO()
    np.save(buf, values)
    return buf.getvalue()


# A bake of seconds: 3 uniform level sets, few paths, a coarse grid.
TINY_SETTINGS = {"isovalues": {"method": "uniform", "count": 3, "range": [4.0, 9.0]},
                 "transport": {"samples": 2, "max_bounces": 4}, "grid": {"resolution": 8},
                 "wall_resolution": 2, "seed": 7}


def bake_tiny_job(client, n: int = 24) -> str:
    """Post `sphere_values(n)` with TINY_SETTINGS through `client` and wait until the job is done
    (asserting it is accepted and does not fail); returns its id."""
    from tests.kit.support import done, submit, wait_until

    job_id = submit(client, sphere_values(n), TINY_SETTINGS)["id"]
    wait_until(client, job_id, done)
    return job_id


def make_job_folder(data_dir: Path, settings: dict = TINY_SETTINGS, n: int = 16,
                    job_id: str | None = None, queue: bool = False, values: np.ndarray | None = None):
    """A job's folder as the API leaves it: the normalised `sphere_values(n)` volume (or `values`;
    unit spacing, origin 0) and its plan; with `queue`, the job is also queued in the store.

    Returns (files, volume, plan); the job's id is `files.root.name`.
    """
    from illumgrid.service.store import Store, new_job_id
    from illumgrid.worker.formats import save_normalised
    from illumgrid.worker.bake import BakeSettings, plan_bake
    from illumgrid.worker.volume import Volume

    volume = Volume(sphere_values(n) if values is None else values, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    plan = plan_bake(volume, BakeSettings.model_validate(settings))
    store = Store(data_dir)
    job_id = job_id or new_job_id()
    files = store.files(job_id)
    files.root.mkdir(parents=True)
    save_normalised(volume, files.volume_npy)
    if queue:
        store.create_job(job_id, filename="v.npy", plan=plan, volume={})
    return files, volume, plan


# Every mesh message a page's workers send, with its engine: a Worker that listens to its own replies.
RECORD_ENGINES = """
  window.__meshEngines = [];
  const PageWorker = window.Worker;
  window.Worker = class extends PageWorker {
    constructor(...args) {
      super(...args);
      this.addEventListener('message', (e) => {
        if (e.data && e.data.type === 'mesh') window.__meshEngines.push(e.data.engine);
      });
    }
  };
"""


def open_page(browser, url: str, viewport: tuple[int, int] = (800, 560)):
    """A page on `url` (`viewport` CSS pixels wide, high) collecting console errors;
    `window.__meshEngines` lists the engine of each mesh its marching-cubes workers send."""
    page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.add_init_script(RECORD_ENGINES)
    page.goto(url)
    return page, errors


@contextmanager
def static_server(folder: Path):
    """`python -m http.server` serving `folder` on a loopback port; yields its URL."""
    import httpx

    from tests.kit.servers import free_port

    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1",
                             "--directory", str(folder)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        url = f"http://127.0.0.1:{port}"
        for _ in range(100):
            try:
                httpx.get(url + "/manifest.json", timeout=1.0)
                break
            except httpx.HTTPError:
                assert proc.poll() is None, "http.server exited"
                time.sleep(0.1)
        yield url
    finally:
        proc.terminate()
        proc.wait(10)


def converged_frame(page, iso: float, mode: str) -> dict:
    """The viewer's resting frame (its `readFrame()`: linear radiance, coverage) at isovalue `iso`
    in `mode`, once the page is ready and has averaged every light set."""
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    page.evaluate("(c) => window.illumgrid.setIsovalue(c)", iso)
    page.evaluate("(m) => window.illumgrid.setMode(m)", mode)
    page.evaluate("window.illumgrid.converged()")
    return page.evaluate("window.illumgrid.readFrame()")


def canvas_pixels(page) -> np.ndarray:
    """The canvas as an (h, w, 3) uint8 array, from a screenshot."""
    import io

    import matplotlib.image as mpimg

    png = page.locator("#view").screenshot()
    return (mpimg.imread(io.BytesIO(png), format="png")[..., :3] * 255).astype(np.uint8)


# --- reading hostile volume files ---------------------------------------------------------

HANG_S = 10  # a read still running after this long is a hang
FUZZ_LIMITS = dict(max_bytes=4 << 20, max_voxels=1 << 20)
FUZZ = settings(max_examples=200, deadline=None, database=None,  # the volume readers' fuzz tests
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


class Hang(BaseException):
    """Raised in a read that runs too long; a BaseException, so no reader's net catches it."""


@contextmanager
def no_hang(seconds: int = HANG_S):
    def alarm(*_):
        raise Hang(f"reading the volume hung for {seconds} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def read_or_refuse(data: bytes, fmt: str | None, name: str, **kw):
    """Read `data` (within FUZZ_LIMITS); a VolumeError is a refusal; anything else escaping fails
    the test, and so does a read that hangs."""
    from illumgrid.worker.formats import VolumeError, detect_format, read_volume_bytes

    with no_hang():
        try:
            fmt = fmt or detect_format(name, head=data[:352])  # as read_volume does for a file
            vol = read_volume_bytes(data, fmt, name=name, **FUZZ_LIMITS, **kw)
        except VolumeError as e:
            assert str(e), "a refusal must say why"
            return None
    assert vol.values.ndim == 3 and vol.values.dtype == np.float32
    assert np.all(np.isfinite(vol.values)) and min(vol.values.shape) >= 2
    assert all(s > 0 for s in vol.spacing)
    return vol


def serve_bake(folder: Path, volume, settings, job_id: str = "baked"):
    """`volume` baked with `settings` (a `BakeSettings`), written to `folder/grid.exr` and served
    with its volume as job `job_id` by a `FakeService`; returns (service, plan, grid path)."""
    from tests.kit.servers import FakeJob, FakeService, fake_job
    from illumgrid.worker.bake import write_bake
    from illumgrid.worker.driver import bake

    plan, assembled = bake(volume, settings, processes=1)
    path = Path(folder) / "grid.exr"
    write_bake(path, volume, plan, assembled)
    service = FakeService([FakeJob(fake_job(job_id, isovalues=list(plan.isovalues)),
                                   {"grid.exr": path.read_bytes(), "volume": npy_bytes(volume.values)})])
    return service, plan, path


@contextmanager
def small_disk(path: Path, size_bytes: int):
    """`path` (created) as a disk of `size_bytes` while the block runs: a disk limit
    (`worker.files.DISK_LIMIT_ENV`) in this process and in every server and worker started in the
    block, so its writes fail with ENOSPC once the files under `path` pass `size_bytes`. Needs no
    mount, so a full disk is tested wherever the suite runs."""
    path.mkdir(parents=True, exist_ok=True)
    before = os.environ.get(DISK_LIMIT_ENV)
    os.environ[DISK_LIMIT_ENV] = f"{os.path.abspath(path)}:{int(size_bytes)}"
    try:
        yield path
    finally:
        if before is None:
            os.environ.pop(DISK_LIMIT_ENV, None)
        else:
            os.environ[DISK_LIMIT_ENV] = before


def fill(disk: Path, leave_bytes: int) -> Path:
    """A file on a `small_disk` taking all its free space but `leave_bytes` (never more than the
    disk's size, so a limit not in force cannot fill the real disk)."""
    filler = disk / "filler"
    size = free_bytes(disk) - leave_bytes
    assert 0 < size <= int(os.environ[DISK_LIMIT_ENV].rpartition(":")[2]), f"{size} bytes to fill on {disk}"
    with open(filler, "wb") as f:
        for _ in range(size >> 16):
            f.write(bytes(1 << 16))
        f.write(bytes(size & 0xFFFF))
    return filler


def cli(*args, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run the package's command line (`illumgrid ...`) in this interpreter: its exit code, stdout
    and stderr as text."""
    return subprocess.run([sys.executable, "-m", "illumgrid.cli.main", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)
