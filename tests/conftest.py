"""Fixtures: a real illumgrid server (uvicorn in a subprocess) on a free loopback port, small
volumes, headless Chromium and pages of the viewer in it (servers: `service.testing`)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.testing import CHROMIUM, CHROMIUM_ARGS, REPO_ROOT, RunningServer, free_port, start_server  # noqa: F401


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
    from tests.test_service_jobs import done, submit, wait_until

    job_id = submit(client, sphere_values(n), TINY_SETTINGS)["id"]
    wait_until(client, job_id, done)
    return job_id


def make_job_folder(data_dir: Path, settings: dict = TINY_SETTINGS, n: int = 16,
                    job_id: str | None = None, queue: bool = False):
    """A job's folder as the API leaves it: the normalised `sphere_values(n)` volume (unit spacing,
    origin 0) and its plan; with `queue`, the job is also queued in the store.

    Returns (files, volume, plan); the job's id is `files.root.name`.
    """
    from service.store import Store, new_job_id
    from service.volumes import save_normalised
    from worker.bake import BakeSettings, plan_bake
    from worker.volume import Volume

    volume = Volume(sphere_values(n), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    plan = plan_bake(volume, BakeSettings.model_validate(settings))
    store = Store(data_dir)
    job_id = job_id or new_job_id()
    files = store.files(job_id)
    files.root.mkdir(parents=True)
    save_normalised(volume, files.volume_npz)
    files.plan_json.write_text(plan.to_json())
    if queue:
        store.create_job(job_id, filename="v.npy", settings=settings, plan_hash=plan.hash,
                         isovalues=list(plan.isovalues), volume={})
    return files, volume, plan


@pytest.fixture
def server_factory(tmp_path):
    """Start servers with `factory(data_dir=None, **kw)` (`kw` as `start_server` takes them); all
    are stopped at the end. Logs go to tmp_path."""
    started: list[RunningServer] = []

    def factory(data_dir: Path | None = None, **kw) -> RunningServer:
        kw.setdefault("log_dir", tmp_path)
        s = start_server(data_dir or tmp_path / "data", **kw)
        started.append(s)
        return s

    yield factory
    for s in started:
        s.stop()


@pytest.fixture
def server(server_factory) -> RunningServer:
    """One server with 2 workers and a temporary data folder."""
    return server_factory()


@pytest.fixture(scope="module")
def shared_server(tmp_path_factory):
    """One server for a whole test module (tests that only read or add independent jobs)."""
    s = start_server(tmp_path_factory.mktemp("svc") / "data")
    yield s
    s.stop()


# ------------------------------------------------------------------------------- the browser

HAS_MC_WORKER = (REPO_ROOT / "web" / "mc-worker.js").exists()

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


@pytest.fixture(scope="module")
def browser():
    """Headless Chromium (SwiftShader WebGL2), one per test module."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield b
        b.close()


def open_page(browser, url: str):
    """A page on `url` collecting console errors; `window.__meshEngines` lists the engine of each
    mesh its marching-cubes workers send."""
    page = browser.new_page(viewport={"width": 800, "height": 560})
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.add_init_script(RECORD_ENGINES)
    page.goto(url)
    return page, errors


def canvas_pixels(page) -> np.ndarray:
    """The canvas as an (h, w, 3) uint8 array, from a screenshot."""
    import io

    import matplotlib.image as mpimg

    png = page.locator("#view").screenshot()
    return (mpimg.imread(io.BytesIO(png), format="png")[..., :3] * 255).astype(np.uint8)
