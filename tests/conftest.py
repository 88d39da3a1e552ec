"""Fixtures: a real illumgrid server (uvicorn in a subprocess) on a free loopback port."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest

from service.client import ClientError, wait_healthy

REPO_ROOT = Path(__file__).resolve().parent.parent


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


def bake_tiny_job(client: httpx.Client, n: int = 24) -> str:
    """Post `sphere_values(n)` with TINY_SETTINGS through `client` and wait until the job is done
    (asserting it is accepted and does not fail); returns its id."""
    from tests.test_service_jobs import done, submit, wait_until

    job_id = submit(client, sphere_values(n), TINY_SETTINGS)["id"]
    wait_until(client, job_id, done)
    return job_id


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class RunningServer:
    """A server process and how to talk to it."""

    data_dir: Path
    url: str
    proc: subprocess.Popen
    log_path: Path
    token: str | None = None
    kwargs: dict = field(default_factory=dict)

    def client(self, token: str | None = "default", **kw) -> httpx.Client:
        """An httpx client for the server, sending the server's token unless told otherwise."""
        token = self.token if token == "default" else token
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=60.0, **kw)

    def log_tail(self, n: int = 4000) -> str:
        return self.log_path.read_text(errors="replace")[-n:] if self.log_path.exists() else ""

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 15.0) -> None:
        """Send `sig` to the server; then make sure it and its worker processes are gone."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
        try:  # the server's own session: the server and the workers it spawned, nothing else
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait()


def start_server(data_dir: Path, *, token: str | None = None, workers: int = 2,
                 lease_seconds: float = 3.0, timeout: float = 60.0, log_dir: Path | None = None,
                 **options) -> RunningServer:
    """Start `serve(...)` in a subprocess (its own session) and wait for /healthz.

    `options` go on to `serve` (`scheduler=`, `max_upload_bytes=`, further `ServiceConfig` fields
    such as `expire_after_s=`). The log goes to `log_dir` (default: beside `data_dir`), out of a
    data folder that may be a small disk.
    """
    port = free_port()
    kwargs = dict(host="127.0.0.1", port=port, data_dir=str(data_dir), workers=workers, token=token,
                  lease_seconds=lease_seconds, log_level="warning", **options)
    data_dir.mkdir(parents=True, exist_ok=True)
    log_path = (log_dir or data_dir.parent) / f"server-{port}.log"
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    env.pop("ILLUMGRID_TOKEN", None)
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-c", f"from service.app import serve; serve(**{kwargs!r})"],
            cwd=str(REPO_ROOT), env=env, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True)
    server = RunningServer(data_dir=data_dir, url=f"http://127.0.0.1:{port}", proc=proc,
                           log_path=log_path, token=token, kwargs=kwargs)
    try:
        wait_healthy(server.url, proc, timeout=timeout, token=token)
    except ClientError as e:
        server.stop(signal.SIGKILL)
        raise RuntimeError(f"{e}:\n{server.log_tail()}") from None
    return server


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
