"""Talking to a running service from the command line: `illumgrid submit | status | demo`.

The functions return the command's exit status (0 done / ok, 1 the job failed or was cancelled,
2 a bad request or an unreachable server) and print one line per fact. The bearer token comes from
`token=` or $ILLUMGRID_TOKEN.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

FINAL_STATES = ("done", "failed", "cancelled")


class ClientError(RuntimeError):
    """The server refused the request or could not be reached; the message says why."""


def connect(server: str, token: str | None = None, timeout: float = 600.0) -> httpx.Client:
    """An HTTP client for `server` (e.g. http://127.0.0.1:8000) with the bearer token if any."""
    token = token or os.environ.get("ILLUMGRID_TOKEN")
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(base_url=server.rstrip("/"), headers=headers, timeout=timeout)


def _checked(r: httpx.Response) -> dict:
    if r.status_code >= 400:
        try:
            detail = r.json().get("detail", r.text)
        except ValueError:
            detail = r.text
        raise ClientError(f"{r.request.method} {r.request.url.path}: {r.status_code} {detail}")
    return r.json()


def submit_volume(client: httpx.Client, path: str | os.PathLike, settings: dict | None = None,
                  **fields: str) -> dict:
    """Upload the volume file at `path` (streamed) with bake `settings`; the 202 body (JobCreated).

    `fields` are the form's other fields (format, shape, dtype, byte_order, spacing, origin).
    """
    path = Path(path)
    data = {k: str(v) for k, v in fields.items() if v is not None}
    if settings is not None:
        data["settings"] = json.dumps(settings)
    with open(path, "rb") as f:
        return _checked(client.post("/jobs", files={"file": (path.name, f)}, data=data))


def job_status(client: httpx.Client, job_id: str) -> dict:
    """`GET /jobs/{id}` (the Job model as a dict)."""
    return _checked(client.get(f"/jobs/{job_id}"))


def wait_for(client: httpx.Client, job_id: str, *, timeout: float | None = None,
             poll_seconds: float = 0.5, progress=None) -> dict:
    """Poll the job until it is done, failed or cancelled; `progress(job)` after each poll."""
    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        job = job_status(client, job_id)
        if progress:
            progress(job)
        if job["state"] in FINAL_STATES:
            return job
        if deadline is not None and time.monotonic() > deadline:
            raise ClientError(f"job {job_id} still {job['state']} after {timeout} s")
        time.sleep(poll_seconds)


def _bar():
    from tqdm import tqdm

    state = {}

    def progress(job):
        p = job["progress"]
        if "bar" not in state:
            state["bar"] = tqdm(total=p["levels_total"], unit="level set", file=sys.stderr)
        bar = state["bar"]
        bar.total = p["levels_total"]  # a bake to a tolerance adds level sets in rounds
        bar.update(p["levels_done"] - bar.n)
        bar.set_postfix_str(job["state"])
        if job["state"] in FINAL_STATES:
            bar.close()

    return progress


def _summary(server: str, job: dict) -> str:
    p, t = job["progress"], job["timings"]
    line = (f"{job['id']}: {job['state']}, {p['levels_done']}/{p['levels_total']} level sets")
    if p.get("eta_seconds") and job["state"] == "running":
        line += f", about {p['eta_seconds']:.0f} s left"
    if t.get("run_seconds") is not None:
        line += f", {t['run_seconds']:.1f} s running"
    if job.get("rays"):
        line += f", {job['rays'] / 1e6:.2f} M rays"
    if job.get("error"):
        line += f"\n  error: {job['error']}"
    if tol := job.get("tolerance"):
        est = tol["rounds"][-1]["estimate"] if tol["rounds"] else None
        line += (f"\n  tolerance {tol['tolerance']:.1%}: round {tol['round']}"
                 + ("" if est is None else f", estimated error {est:.1%}")
                 + (f", stopped: {tol['stopped']}" if tol.get("stopped") else ""))
    if job["state"] == "done":
        line += f"\n  grid:   {server.rstrip('/')}{job['links']['grid']}"
    line += f"\n  viewer: {server.rstrip('/')}{job['links']['viewer']}"
    return line


def submit(path: str | os.PathLike, server: str = "http://127.0.0.1:8000", wait: bool = False,
           settings_path: str | os.PathLike | None = None, token: str | None = None,
           **fields: str) -> int:
    """Send a volume file to the service; with `wait`, follow it with a progress bar until it ends."""
    try:
        settings = json.loads(Path(settings_path).read_text()) if settings_path else None
    except (OSError, json.JSONDecodeError) as e:
        print(f"illumgrid submit: cannot read the settings file {settings_path}: {e}", file=sys.stderr)
        return 2
    if not Path(path).is_file():
        print(f"illumgrid submit: no such volume file: {path}", file=sys.stderr)
        return 2
    try:
        with connect(server, token) as client:
            created = submit_volume(client, path, settings, **fields)
            print(f"submitted {created['id']}: {created['levels_total']} level sets, "
                  f"viewer {server.rstrip('/')}{created['links']['viewer']}")
            if not wait:
                return 0
            job = wait_for(client, created["id"], progress=_bar())
            print(_summary(server, job))
            return 0 if job["state"] == "done" else 1
    except (ClientError, httpx.HTTPError) as e:
        print(f"illumgrid submit: {e}", file=sys.stderr)
        return 2


def status(id: str, server: str = "http://127.0.0.1:8000", token: str | None = None) -> int:
    """Print a job's state, progress and links."""
    try:
        with connect(server, token) as client:
            job = job_status(client, id)
    except (ClientError, httpx.HTTPError) as e:
        print(f"illumgrid status: {e}", file=sys.stderr)
        return 2
    print(_summary(server, job))
    return 0 if job["state"] != "failed" else 1


def wait_healthy(server: str, proc: subprocess.Popen | None = None, timeout: float = 60.0,
                 token: str | None = None) -> None:
    """Wait until `server` answers /healthz (raises ClientError if `proc` exits or time runs out)."""
    deadline = time.monotonic() + timeout
    with connect(server, token, timeout=2.0) as client:
        while time.monotonic() < deadline:
            if proc is not None and proc.poll() is not None:
                raise ClientError(f"the server exited with status {proc.returncode}")
            try:
                if client.get("/healthz").status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
    raise ClientError(f"{server} did not answer /healthz within {timeout} s")


def run_demo(host: str = "127.0.0.1", port: int = 8000, data_dir: str | os.PathLike = "data",
             demo: str = "head", size: int = 100) -> int:
    """Start the service, bake a demo volume through it, print the viewer URL, serve until Ctrl-C."""
    import numpy as np

    from illumgrid.worker.demos import make_demo

    server = f"http://{host}:{port}"
    with tempfile.TemporaryDirectory() as tmp:
        volume = make_demo(demo, size=size)
        path = Path(tmp) / f"{demo}.npy"
        np.save(path, volume.values)
        proc = subprocess.Popen([sys.executable, "-m", "illumgrid.cli.main", "serve", "--host", host, "--port",
                                 str(port), "--data-dir", str(data_dir), "--log-level", "warning"])
        try:
            wait_healthy(server, proc)
            spacing = ",".join(map(repr, volume.spacing))
            code = submit(path, server=server, wait=True, spacing=spacing)
            if code != 0:
                return code
            print("serving; open the viewer URL above (Ctrl-C stops)")
            proc.wait()
            return 0
        except ClientError as e:
            print(f"illumgrid demo: {e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            return 0
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(15)
                except subprocess.TimeoutExpired:
                    proc.kill()
