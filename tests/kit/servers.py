"""What the tests and the benchmarks share: the service in a subprocess on a free loopback port,
and a stand-in for the routes the viewer page uses whose JSON is built from `service.models`.

Neither a test nor a benchmark imports the other; both import this module.
"""
from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import numpy as np

from illumgrid.browser import CHROMIUM, CHROMIUM_ARGS  # noqa: F401  (re-exported for the tests)
from illumgrid.cli.client import ClientError, wait_healthy
from illumgrid.worker.formats.encodings import volume_headers
from illumgrid.service.jobs import links_of
from illumgrid.service.models import ErrorBody, Job, JobProgress, JobState, JobTimings, VolumeInfo

REPO_ROOT = Path(__file__).resolve().parents[2]
WEB = REPO_ROOT / "web"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------------- the real service


@dataclass
class RunningServer:
    """A server process and how to talk to it."""

    data_dir: Path
    url: str
    proc: subprocess.Popen
    log_path: Path | None
    token: str | None = None
    kwargs: dict = field(default_factory=dict)

    def client(self, token: str | None = "default", **kw) -> httpx.Client:
        """An httpx client for the server, sending the server's token unless told otherwise."""
        token = self.token if token == "default" else token
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=60.0, **kw)

    def log_tail(self, n: int = 4000) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(errors="replace")[-n:]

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
                 log: bool = True, **options) -> RunningServer:
    """Start `serve(...)` in a subprocess (its own session) on a free port and wait for /healthz.

    `options` go on to `serve` (`scheduler=`, `max_upload_bytes=`, further `ServiceConfig` fields
    such as `expire_after_s=`). The log goes to `log_dir` (default: beside `data_dir`), out of a
    data folder that may be a small disk; with `log=False` it goes to this process's output.
    """
    port = free_port()
    kwargs = dict(host="127.0.0.1", port=port, data_dir=str(data_dir), workers=workers, token=token,
                  lease_seconds=lease_seconds, log_level="warning", **options)
    data_dir.mkdir(parents=True, exist_ok=True)
    log_path = (log_dir or data_dir.parent) / f"server-{port}.log" if log else None
    env = dict(os.environ)
    env.pop("ILLUMGRID_TOKEN", None)
    out = open(log_path, "wb") if log_path else None
    try:
        proc = subprocess.Popen(
            [sys.executable, "-c", f"from illumgrid.service.app import serve; serve(**{kwargs!r})"],
            cwd=str(REPO_ROOT), env=env, stdout=out, stderr=subprocess.STDOUT if out else None,
            start_new_session=True)
    finally:
        if out:
            out.close()
    server = RunningServer(data_dir=data_dir, url=f"http://127.0.0.1:{port}", proc=proc,
                           log_path=log_path, token=token, kwargs=kwargs)
    try:
        wait_healthy(server.url, proc, timeout=timeout, token=token)
    except ClientError as e:
        server.stop(signal.SIGKILL)
        raise RuntimeError(f"{e}:\n{server.log_tail()}") from None
    return server


# ------------------------------------------------------------------------------- a stand-in service


def fake_job(job_id: str, *, state: JobState = JobState.done, levels_done: int | None = None,
             levels_total: int = 4, eta_seconds: float | None = None, error: str | None = None,
             isovalues: list[float] | None = None, volume: VolumeInfo | None = None) -> Job:
    """A `Job` as `GET /jobs/{id}` would report it; `levels_done` defaults to all when done, else 0."""
    if levels_done is None:
        levels_done = levels_total if state == JobState.done else 0
    if state == JobState.done:
        eta_seconds = 0.0
    now = time.time()
    started = None if state == JobState.queued else now - 1.0
    return Job(
        id=job_id, state=state,
        progress=JobProgress(levels_done=levels_done, levels_total=levels_total,
                             fraction=1.0 if state == JobState.done else levels_done / max(levels_total, 1),
                             eta_seconds=eta_seconds),
        timings=JobTimings(created=now - 2.0, started=started,
                           finished=now if state in (JobState.done, JobState.failed) else None),
        settings={}, isovalues=isovalues or [], plan_hash="fake", error=error, links=links_of(job_id),
        volume=volume or VolumeInfo(shape_zyx=(1, 1, 1), spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0),
                                    value_range=(0.0, 1.0), content_hash="fake", filename="fake.npy"))


@dataclass
class FakeJob:
    """A job of the stand-in service: its `Job`, its files by route (`grid.exr`, `volume`) and any
    response headers of a route (e.g. the volume's `x-volume-scale`, `x-volume-offset`)."""

    job: Job
    files: dict[str, bytes] = field(default_factory=dict)
    headers: dict[str, dict[str, str]] = field(default_factory=dict)


_WEB_TYPES = {".js": "text/javascript", ".css": "text/css", ".html": "text/html", ".wasm": "application/wasm"}


def web_file(parts: list[str]) -> Path | None:
    """The file under web/ (subfolders included: web/mc/wasm/mc.wasm) a URL's path parts after
    /web/ name, or None for one outside web/ or missing."""
    file = WEB.joinpath(*parts).resolve()
    return file if file.is_file() and file.is_relative_to(WEB.resolve()) else None


def _served_headers(job: Job, key: str, body: bytes) -> dict[str, str]:
    """The headers the service sends with a job's `grid.exr` or `volume` (GRID_HEADERS,
    VOLUME_HEADERS), for these bytes: the volume's shape and encoding from its .npy header."""
    if key == "grid.exr":
        version = job.grid_version or job.grid_versions
        partial = {"x-grid-partial": "1"} if job.state == JobState.running else {}
        return {"etag": f'"{job.plan_hash}-{version}"', "x-grid-version": str(version), **partial}
    if key == "volume":
        buf = io.BytesIO(body)
        try:
            major, _ = np.lib.format.read_magic(buf)
            shape, _, dtype = (np.lib.format.read_array_header_1_0 if major == 1
                               else np.lib.format.read_array_header_2_0)(buf)
        except ValueError:  # not an .npy: a test of a broken volume
            return {}
        encoded = {"|u1": "u8", "<u2": "u16"}.get(dtype.str)
        v = job.volume
        headers = volume_headers(shape, v.spacing, v.origin)
        if encoded:
            headers.update({"x-volume-encoding": encoded, "x-volume-scale": "1.0", "x-volume-offset": "0.0",
                            "x-volume-exact": "1"})
        return {"etag": f'"{v.content_hash}"', **headers}
    return {}


class _Handler(BaseHTTPRequestHandler):
    service: FakeService

    def log_message(self, *args):  # keep test and benchmark output clean
        pass

    def send(self, code: int, body: bytes, ctype: str, headers: dict[str, str] | None = None):
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        for name, value in (headers or {}).items():
            self.send_header(name, value)
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self):
        path = self.path.split("?")[0]
        parts = [p for p in path.split("/") if p]
        jobs, files = self.service.jobs, self.service.files
        if path == "/favicon.ico":  # as the service: no content where web/ has no icon
            return self.send(204, b"", "image/x-icon")
        if len(parts) == 2 and parts[0] == "view":
            return self.send(200, (WEB / "index.html").read_bytes(), "text/html")
        if len(parts) >= 2 and parts[0] == "web":
            file = web_file(parts[1:])
            if file is not None:
                return self.send(200, file.read_bytes(), _WEB_TYPES.get(file.suffix, "application/octet-stream"))
        if parts and parts[0] == "files" and path in files:
            return self.send(200, files[path], "application/octet-stream")
        if len(parts) >= 2 and parts[0] == "jobs" and parts[1] in jobs:
            job = jobs[parts[1]]
            if len(parts) == 2:
                return self.send(200, job.job.model_dump_json().encode(), "application/json")
            key = "/".join(parts[2:])
            if key in job.files:
                headers = {**_served_headers(job.job, key, job.files[key]), **job.headers.get(key, {})}
                return self.send(200, job.files[key], "application/octet-stream", headers)
        return self.send(404, ErrorBody(detail="not found").model_dump_json().encode(), "application/json")


class FakeService:
    """The service's routes for the page (`/view/{id}`, `/web/*`, `/jobs/{id}`,
    `/jobs/{id}/grid.exr`, `/jobs/{id}/volume`) over fixed jobs, served from a thread on a
    loopback port; `files` are further bytes served at their paths (`/files/...`).

    Use as a context manager, or call `close()`; `jobs` and `files` may change while it serves.
    """

    def __init__(self, jobs: list[FakeJob] | tuple[FakeJob, ...] = (), files: dict[str, bytes] | None = None):
        self.jobs: dict[str, FakeJob] = {j.job.id: j for j in jobs}
        self.files: dict[str, bytes] = dict(files or {})
        handler = type("FakeServiceHandler", (_Handler,), {"service": self})
        self._server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self._server.server_port}"

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()

    def __enter__(self) -> FakeService:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

