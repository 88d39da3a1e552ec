"""The baking service's REST API: upload a volume, follow its bake, download the grid, view it.

`create_app(config)` builds the FastAPI app (one router per resource: jobs, viewer, service);
its lifespan requeues leases that expired while the server was down and starts the runner's
worker processes, and a sweeper that expires finished jobs. `serve(...)` runs it under uvicorn,
dropping clients that stall before their request head is complete. Every bad input is answered
with a 4xx and `{"detail": "..."}` naming the problem; a locked database with 503 and a full disk
with 507, both with a message; with a token set, every route wants `Authorization: Bearer <token>`
(or `?token=` for pages opened in a browser). Result files are checked against the digest
recorded when they were written before they are served (see `docs/reliability.md`).
"""
from __future__ import annotations

import asyncio
import errno
import gzip
import logging
import os
import secrets
import shutil
import sqlite3
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import unquote_to_bytes

import numpy as np
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import ValidationError
from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.concurrency import run_in_threadpool

from service.models import (
    ACTIVE_STATES,
    ErrorBody,
    Health,
    Job,
    JobCreated,
    JobLinks,
    JobList,
    JobLog,
    JobProgress,
    JobState,
    JobTimings,
    LogEntry,
    Stats,
    VolumeInfo,
)
from service.store import (
    ASSEMBLE,
    JobRecord,
    Store,
    UnknownJobError,
    file_digest,
    is_job_id,
    new_job_id,
)

_REPO_ROOT = Path(__file__).resolve().parent.parent
_log = logging.getLogger("illumgrid.service")
DEFAULT_MAX_UPLOAD_BYTES = 2 * 1024**3
DEFAULT_EXPIRE_AFTER_S = 7 * 86400.0
_RETRY_AFTER_S = 2
_MAX_FIELD_BYTES = 1 << 20
_DRAIN_BYTES = 64 << 20  # read (and drop) this much past the limit so the client sees the 413
_FILE_FIELDS = ("file", "volume")
# Suffixes that tell the format; the upload is stored under our own name with one of them.
_SUFFIXES = (".nii.gz", ".npy", ".nrrd", ".nhdr", ".nii", ".raw")


@dataclass(frozen=True)
class ServiceConfig:
    """How the service runs.

    Attributes
    ----------
    data_dir : Path
        Database and job folders.
    workers : int
        Local worker processes.
    token : str or None
        Bearer token every request must carry; None: no authentication.
    max_upload_bytes : int
        Largest accepted upload (the volume file), bytes.
    lease_seconds : float
        Task lease; a dead worker's task is redone after at most this long.
    scheduler : str or None
        Dask scheduler address (not available yet).
    web_dir : Path
        The viewer's static files.
    expire_after_s : float
        Finished jobs (done, failed, cancelled) are deleted with their files this many seconds
        after they finished.
    sweep_interval_s : float
        How often the sweeper looks for expired jobs and abandoned uploads.
    upload_idle_timeout_s : float
        An upload that sends nothing for this long is cut off (408).
    upload_timeout_s : float
        An upload that takes longer than this in all is cut off (408).
    header_timeout_s : float
        A connection whose request head is not complete this long after its first byte (or
        after it opened) is closed (used by `serve`).
    db_busy_timeout_s : float
        How long a request waits for a database write lock held elsewhere before a 503.
    disk_usage_ttl_s : float
        `/stats` walks the data folder at most once per this many seconds.
    """

    data_dir: Path
    workers: int = 2
    token: str | None = None
    max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES
    lease_seconds: float = 15.0
    scheduler: str | None = None
    web_dir: Path = field(default_factory=lambda: _REPO_ROOT / "web")
    expire_after_s: float = DEFAULT_EXPIRE_AFTER_S
    sweep_interval_s: float = 60.0
    upload_idle_timeout_s: float = 30.0
    upload_timeout_s: float = 3600.0
    header_timeout_s: float = 10.0
    db_busy_timeout_s: float = 5.0
    disk_usage_ttl_s: float = 30.0


class ApiError(HTTPException):
    """A 4xx (or 503) answer naming what was wrong with the request or the service."""


# ----------------------------------------------------------------------------- dependencies

def get_config(request: Request) -> ServiceConfig:
    return request.app.state.config


def get_store(request: Request) -> Store:
    return request.app.state.store


def get_job(job_id: str, store: Store = Depends(get_store)) -> JobRecord:
    """The job named in the path, or 404."""
    if not is_job_id(job_id):
        raise ApiError(404, "unknown job id")
    try:
        return store.get_job(job_id)
    except UnknownJobError:
        raise ApiError(404, "unknown job id") from None


TOKEN_COOKIE = "illumgrid_token"


class BearerTokenGuard:
    """ASGI middleware: refuse every request (static files and /openapi.json too) without the token.

    The token comes as `Authorization: Bearer <token>`, or for a page opened in a browser as
    `?token=<token>`; an answer to the latter sets an HttpOnly same-site cookie so the page's own
    requests (module scripts, styles, workers) carry it too.
    """

    def __init__(self, app, token: str):
        self.app = app
        self.expected = f"Bearer {token}".encode()
        self.token = token.encode()

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        how = self._authorised_by(scope)
        if how is None:
            response = JSONResponse(
                {"detail": "missing or wrong bearer token (Authorization: Bearer ...)"},
                status_code=401, headers={"WWW-Authenticate": "Bearer"})
            return await response(scope, receive, send)
        if how != "query":
            return await self.app(scope, receive, send)

        async def send_with_cookie(message):
            if message["type"] == "http.response.start":
                cookie = (f"{TOKEN_COOKIE}={self.token.decode()}; Path=/; HttpOnly; SameSite=Strict")
                message = dict(message, headers=[*message.get("headers", []),
                                                  (b"set-cookie", cookie.encode())])
            await send(message)

        await self.app(scope, receive, send_with_cookie)

    def _authorised_by(self, scope) -> str | None:
        for name, value in scope.get("headers", ()):
            if name == b"authorization" and secrets.compare_digest(value, self.expected):
                return "header"
            if name == b"cookie":
                for item in value.split(b";"):
                    key, _, v = item.strip().partition(b"=")
                    if key == TOKEN_COOKIE.encode() and secrets.compare_digest(v, self.token):
                        return "cookie"
        for pair in scope.get("query_string", b"").split(b"&"):
            key, _, value = pair.partition(b"=")
            if key == b"token" and secrets.compare_digest(unquote_to_bytes(value), self.token):
                return "query"
        return None


# ----------------------------------------------------------------------------- upload

@dataclass
class Upload:
    """A received `POST /jobs` body: the volume file on disk and the form's other fields."""

    path: Path
    filename: str = ""
    size: int = 0
    fields: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0


async def receive_upload(request: Request, dest: Path, max_bytes: int, *,
                         idle_timeout_s: float = 30.0, total_timeout_s: float = 3600.0) -> Upload:
    """Stream a multipart body to disk in chunks, the file part to `dest`, within `max_bytes`.

    Raises ApiError 413 as soon as the file part passes the limit (or the declared length does),
    415 for a body that is not multipart, 400 for a malformed one, 408 (and the connection is
    closed) when no data came for `idle_timeout_s` or the whole body took over `total_timeout_s`.
    A failed write (a full disk) leaves no file behind.
    """
    mime, params = parse_options_header(request.headers.get("content-type", ""))
    if mime != b"multipart/form-data" or not params.get(b"boundary"):
        raise ApiError(415, "POST /jobs wants a multipart/form-data body with the volume in a 'file' part")
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > max_bytes + _MAX_FIELD_BYTES:
        raise ApiError(413, f"upload of {int(declared)} bytes is over the limit of {max_bytes} bytes")

    up = Upload(path=dest)
    part: dict = {}
    problems: list[tuple[int, str]] = []
    out = None

    def on_part_begin():
        part.clear()
        part.update(headers={}, field=b"", name=None, file=False, hname=b"", hvalue=b"")

    def on_header_field(data, start, end):
        part["hname"] += data[start:end]

    def on_header_value(data, start, end):
        part["hvalue"] += data[start:end]

    def on_header_end():
        part["headers"][part["hname"].decode("latin-1").lower()] = part["hvalue"]
        part["hname"], part["hvalue"] = b"", b""

    def on_headers_finished():
        nonlocal out
        _, opts = parse_options_header(part["headers"].get("content-disposition", b""))
        name = opts.get(b"name", b"").decode("utf-8", "replace")
        part["name"] = name
        if name in _FILE_FIELDS:
            if out is not None or up.size:
                problems.append((400, "more than one volume file in the upload"))
                return
            part["file"] = True
            up.filename = _display_name(opts.get(b"filename", b"").decode("utf-8", "replace"))
            out = open(dest, "wb")

    def on_part_data(data, start, end):
        if problems:
            return
        if part.get("file"):
            up.size += end - start
            if up.size > max_bytes:
                problems.append((413, f"the volume file is over the limit of {max_bytes} bytes"))
                return
            out.write(data[start:end])
        else:
            part["field"] += data[start:end]
            if len(part["field"]) > _MAX_FIELD_BYTES:
                problems.append((413, f"form field {part['name']!r} is over {_MAX_FIELD_BYTES} bytes"))

    def on_part_end():
        nonlocal out
        if part.get("file"):
            if out is not None:
                out.close()
                out = None
        elif part.get("name"):
            up.fields[part["name"]] = part["field"].decode("utf-8", "replace")

    parser = MultipartParser(params[b"boundary"], {
        "on_part_begin": on_part_begin, "on_header_field": on_header_field,
        "on_header_value": on_header_value, "on_header_end": on_header_end,
        "on_headers_finished": on_headers_finished, "on_part_data": on_part_data,
        "on_part_end": on_part_end})
    try:
        drained = 0
        async for chunk in _timed_chunks(request, idle_timeout_s, total_timeout_s):
            if problems:
                drained += len(chunk)
                if drained > _DRAIN_BYTES:
                    break
                continue
            parser.write(chunk)
        if not problems:
            parser.finalize()
    except MultipartParseError as e:
        problems.append((400, f"malformed multipart body: {e}"))
    except BaseException:
        if out is not None:
            out.close()
            out = None
        dest.unlink(missing_ok=True)
        raise
    finally:
        if out is not None:
            out.close()
    if problems:
        dest.unlink(missing_ok=True)
        raise ApiError(*problems[0])
    if not dest.exists():
        raise ApiError(422, "the upload has no 'file' part (the volume file)")
    if up.size == 0:
        dest.unlink(missing_ok=True)
        raise ApiError(422, "the uploaded volume file is empty")
    return up


async def _timed_chunks(request: Request, idle_timeout_s: float, total_timeout_s: float):
    """The body's chunks; ApiError 408 (closing the connection) when the client stalls."""
    chunks = request.stream().__aiter__()
    deadline = time.monotonic() + total_timeout_s
    while True:
        left = deadline - time.monotonic()
        wait = min(idle_timeout_s, left)
        try:
            chunk = await asyncio.wait_for(chunks.__anext__(), timeout=max(wait, 0.0))
        except StopAsyncIteration:
            return
        except (TimeoutError, asyncio.TimeoutError):
            what = (f"no data for {idle_timeout_s:g} s" if wait < left
                    else f"the body took over {total_timeout_s:g} s")
            raise ApiError(408, f"upload cut off: {what}", headers={"connection": "close"}) from None
        yield chunk


def _display_name(name: str) -> str:
    """The uploaded file's base name, for display only (it never becomes a path)."""
    name = name.replace("\\", "/").rsplit("/", 1)[-1]
    return "".join(c for c in name if c.isprintable())[:200]


def _triple(fields: dict[str, str], key: str, kind):
    text = fields.get(key)
    if text is None or not text.strip():
        return None
    try:
        values = tuple(kind(p) for p in text.replace(" ", ",").split(",") if p)
    except ValueError:
        raise ApiError(422, f"field {key!r} wants three comma-separated numbers, got {text[:80]!r}") from None
    if len(values) != 3:
        raise ApiError(422, f"field {key!r} wants three comma-separated numbers, got {text[:80]!r}")
    return values


def _upload_format(up: Upload) -> str | None:
    """The format the form names (field `format`), or None to let the file's name decide."""
    fmt = up.fields.get("format", "").strip().lower().lstrip(".")
    if fmt:
        return {"nii": "nifti", "nii.gz": "nifti"}.get(fmt, fmt)
    if "shape" in up.fields:
        return "raw"
    return None


def _raw_layout(up: Upload, fmt: str | None):
    """The raw layout from the form's fields (or the file name's `name_NXxNYxNZ_dtype.raw`)."""
    from service.volumes import RawLayout, raw_layout_from_name

    shape = _triple(up.fields, "shape", int)
    if shape is None:
        return raw_layout_from_name(up.filename) if fmt in (None, "raw") else None
    return RawLayout(shape_xyz=shape, dtype=up.fields.get("dtype", "float32").strip(),
                     byte_order=up.fields.get("byte_order", "little").strip().lower(),
                     spacing=_triple(up.fields, "spacing", float) or (1.0, 1.0, 1.0),
                     origin=_triple(up.fields, "origin", float) or (0.0, 0.0, 0.0))


def _volume_error_status(e) -> int:
    from service.volumes import UnknownFormatError, VolumeTooLargeError

    if isinstance(e, UnknownFormatError):
        return 415
    if isinstance(e, VolumeTooLargeError):
        return 413
    return 422


def read_upload(up: Upload, config: ServiceConfig):
    """Parse and validate the uploaded volume; 4xx naming the problem (415 format, 413 size, 422)."""
    from service.volumes import VolumeError, read_volume

    # Read from our own file name with the upload's suffix, so the name never becomes a path.
    suffix = next((s for s in _SUFFIXES if up.filename.lower().endswith(s)), "")
    path = up.path.with_name(up.path.stem + suffix)
    os.replace(up.path, path)
    up.path = path
    fmt = _upload_format(up)
    try:
        raw = _raw_layout(up, fmt)
        spacing = _triple(up.fields, "spacing", float) if raw is None else None
        origin = _triple(up.fields, "origin", float) if raw is None else None
        return read_volume(path, fmt=fmt, raw=raw, spacing=spacing, origin=origin,
                           max_bytes=config.max_upload_bytes)
    except VolumeError as e:
        message = str(e).replace(path.name, up.filename or "the volume file")
        raise ApiError(_volume_error_status(e), message) from None
    except Exception as e:  # noqa: BLE001 - a reader's unforeseen failure is still bad input
        _log.exception("reading an upload failed")
        message = f"{type(e).__name__}: {e}".replace(path.name, up.filename or "the volume file")
        raise ApiError(422, f"cannot read the volume: {message}") from None


def parse_settings(text: str | None):
    """The form's `settings` JSON as `BakeSettings`; 422 naming the offending field."""
    from worker.bake import BakeSettings

    if text is None or not text.strip():
        return BakeSettings()
    try:
        return BakeSettings.model_validate_json(text)
    except ValidationError as e:
        errs = "; ".join(f"{'.'.join(map(str, x['loc'])) or 'settings'}: {x['msg']}" for x in e.errors())
        raise ApiError(422, f"invalid settings: {errs}") from None


def prepare_job(store: Store, up: Upload, config: ServiceConfig) -> JobCreated:
    """Validate, normalise and save the volume, plan the bake and queue its tasks."""
    from service.volumes import save_normalised
    from worker.bake import plan_bake

    t0 = time.perf_counter()
    settings = parse_settings(up.fields.get("settings"))
    volume = read_upload(up, config)
    t_read = time.perf_counter() - t0
    try:
        plan = plan_bake(volume, settings)
    except Exception as e:  # noqa: BLE001 - the input made planning fail: say so, log the trace
        _log.exception("planning a bake failed")
        raise ApiError(422, f"cannot plan a bake of this volume: {type(e).__name__}: {e}") from None
    if not plan.isovalues:
        raise ApiError(422, "the plan has no isovalues: the volume has no level sets to bake")
    t_plan = time.perf_counter() - t0 - t_read
    job_id = new_job_id()
    files = store.files(job_id)
    files.root.mkdir(parents=True)
    try:
        save_normalised(volume, files.volume_npz)
        tmp = files.root / ".volume.npy.tmp"
        with open(tmp, "wb") as f:
            np.save(f, volume.values)
        os.replace(tmp, files.volume_npy)
        npy_digest = file_digest(files.volume_npy)
        _write_atomic(files.plan_json, plan.to_json().encode())
        lo, hi = float(volume.values.min()), float(volume.values.max())
        info = VolumeInfo(shape_zyx=volume.values.shape, spacing=volume.spacing, origin=volume.origin,
                          value_range=(lo, hi), filename=up.filename,
                          content_hash=plan.volume_hash, npy_sha256=npy_digest)
        store.create_job(job_id, filename=up.filename, settings=settings.model_dump(mode="json"),
                         plan_hash=plan.hash, isovalues=list(plan.isovalues),
                         volume=info.model_dump(mode="json"),
                         data={"upload_bytes": up.size, "seconds_upload": up.seconds,
                               "seconds_read": t_read, "seconds_plan": t_plan,
                               "seconds_save": time.perf_counter() - t0 - t_read - t_plan,
                               "isovalue_method": plan.report.get("method")})
    except BaseException:
        shutil.rmtree(files.root, ignore_errors=True)
        raise
    return JobCreated(id=job_id, state=JobState.queued, levels_total=len(plan.isovalues),
                      isovalues=list(plan.isovalues), links=links_of(job_id))


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


# ----------------------------------------------------------------------------- views of jobs

def links_of(job_id: str) -> JobLinks:
    return JobLinks(status=f"/jobs/{job_id}", log=f"/jobs/{job_id}/log",
                    grid=f"/jobs/{job_id}/grid.exr", volume=f"/jobs/{job_id}/volume",
                    viewer=f"/view/{job_id}")


def job_view(rec: JobRecord, now: float | None = None) -> Job:
    """The API's view of a job record: progress with ETA, timings."""
    now = now or time.time()
    total, done = rec.n_levels, rec.levels_done
    end = rec.finished or now
    eta = None
    if rec.state == JobState.done:
        fraction, eta = 1.0, 0.0
    else:
        fraction = done / total if total else 0.0
        if rec.state == JobState.running and rec.started and done:
            eta = (end - rec.started) / done * (total - done)
    timings = JobTimings(
        created=rec.created, started=rec.started, finished=rec.finished,
        queued_seconds=(rec.started - rec.created) if rec.started else None,
        run_seconds=(end - rec.started) if rec.started else None,
        task_seconds=rec.task_seconds)
    return Job(id=rec.id, state=rec.state,
               progress=JobProgress(levels_done=done, levels_total=total, fraction=fraction,
                                    eta_seconds=eta),
               timings=timings, settings=rec.settings, isovalues=rec.isovalues,
               plan_hash=rec.plan_hash, volume=VolumeInfo(**rec.volume), rays=rec.rays,
               error=rec.error, links=links_of(rec.id))


# ----------------------------------------------------------------------------- routers

_ERRORS = {401: {"model": ErrorBody}, 404: {"model": ErrorBody}, 422: {"model": ErrorBody},
           503: {"model": ErrorBody, "description": "the job database is busy; retry after a while"}}
_UPLOAD_ERRORS = {400: {"model": ErrorBody}, 408: {"model": ErrorBody}, 413: {"model": ErrorBody},
                  415: {"model": ErrorBody},
                  507: {"model": ErrorBody, "description": "the server's disk is full"}}

_UPLOAD_BODY = {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
    "type": "object", "required": ["file"],
    "properties": {
        "file": {"type": "string", "format": "binary",
                 "description": "the volume: .npy, .nrrd, .nii, .nii.gz, or raw bytes"},
        "settings": {"type": "string", "description": "BakeSettings as a JSON string (defaults if absent)"},
        "format": {"type": "string", "description": "npy, nrrd, nii, nii.gz or raw (default: from the file name)"},
        "shape": {"type": "string", "description": "raw only: sample counts x,y,z"},
        "dtype": {"type": "string", "description": "raw only: numpy dtype name (default float32)"},
        "byte_order": {"type": "string", "enum": ["little", "big"], "description": "raw only"},
        "spacing": {"type": "string", "description": "raw only: spacing x,y,z in world units"},
    }}}}}}

jobs = APIRouter(prefix="/jobs", tags=["jobs"], responses=_ERRORS)


@jobs.post("", status_code=202, response_model=JobCreated, openapi_extra=_UPLOAD_BODY,
           responses=_UPLOAD_ERRORS, summary="Upload a volume and queue its bake")
async def create_job(request: Request, response: Response, config: ServiceConfig = Depends(get_config),
                     store: Store = Depends(get_store)) -> JobCreated:
    t0 = time.perf_counter()
    up = await receive_upload(request, store.incoming_path(), config.max_upload_bytes,
                              idle_timeout_s=config.upload_idle_timeout_s,
                              total_timeout_s=config.upload_timeout_s)
    up.seconds = time.perf_counter() - t0
    try:
        created = await run_in_threadpool(prepare_job, store, up, config)
    finally:
        up.path.unlink(missing_ok=True)
    response.headers["Location"] = created.links.status
    return created


@jobs.get("", response_model=JobList, summary="Jobs, newest first")
def list_jobs(offset: int = Query(0, ge=0, le=2**62), limit: int = Query(50, ge=1, le=500),
              store: Store = Depends(get_store)) -> JobList:
    records, total = store.list_jobs(offset, limit)
    now = time.time()
    return JobList(jobs=[job_view(r, now) for r in records], total=total, offset=offset, limit=limit)


@jobs.get("/{job_id}", response_model=Job, summary="A job's state and progress")
def read_job(rec: JobRecord = Depends(get_job)) -> Job:
    return job_view(rec)


@jobs.delete("/{job_id}", status_code=200, response_model=Job | None,
             responses={204: {"description": "the finished job and its files are deleted"}},
             summary="Cancel an unfinished job, or delete a finished one with its files (204)")
def delete_job(rec: JobRecord = Depends(get_job), store: Store = Depends(get_store)):
    if rec.state in ACTIVE_STATES and store.cancel_job(rec.id):
        return job_view(store.get_job(rec.id))
    store.delete_job(rec.id)
    return Response(status_code=204)


@jobs.get("/{job_id}/log", response_model=JobLog, summary="A job's log, oldest first")
def read_log(rec: JobRecord = Depends(get_job), store: Store = Depends(get_store)) -> JobLog:
    return JobLog(id=rec.id, entries=[LogEntry(**e) for e in store.log_entries(rec.id)])


@jobs.get("/{job_id}/grid.exr", response_class=FileResponse, summary="The baked grid (OpenEXR)",
          responses={200: {"content": {"image/x-exr": {}}}, 409: {"model": ErrorBody}})
def read_grid(rec: JobRecord = Depends(get_job), store: Store = Depends(get_store)):
    if rec.state != JobState.done:
        raise ApiError(409, f"the job is {rec.state.value}; its grid exists once it is done")
    if not store.verify_result(rec.id, ASSEMBLE):
        # Never serve a damaged grid: rebuild it from the level results (checked in turn).
        store.rebuild_grid(rec.id, "grid.exr is missing or fails its checksum")
        raise ApiError(503, "the job's grid file was damaged on disk; it is being assembled again,"
                       " retry once the job is done", headers={"retry-after": "5"})
    return FileResponse(store.files(rec.id).grid_exr, media_type="image/x-exr",
                        filename=f"{rec.id}.exr", headers={"etag": f'"{rec.plan_hash}"'})


@jobs.get("/{job_id}/volume", response_class=FileResponse,
          summary="The normalised float32 volume as .npy, C-order (z, y, x); gzip if accepted",
          responses={200: {"content": {"application/octet-stream": {}}}})
def read_volume_file(request: Request, rec: JobRecord = Depends(get_job),
                     store: Store = Depends(get_store)):
    files = store.files(rec.id)
    _check_volume_file(files, rec.volume.get("npy_sha256"))
    zipped = "gzip" in request.headers.get("accept-encoding", "").lower()
    etag = f'"{rec.volume.get("content_hash", rec.plan_hash)}{"-gz" if zipped else ""}"'
    headers = {"etag": etag, "vary": "Accept-Encoding",
               "x-volume-spacing": ",".join(map(repr, rec.volume["spacing"])),
               "x-volume-origin": ",".join(map(repr, rec.volume["origin"])),
               "x-volume-shape-zyx": ",".join(map(str, rec.volume["shape_zyx"]))}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    path = files.volume_npy
    if zipped:
        path = _gzipped(files.volume_npy, files.volume_npy_gz)
        headers["content-encoding"] = "gzip"
    return FileResponse(path, media_type="application/octet-stream", filename=f"{rec.id}.npy",
                        headers=headers)


def _check_volume_file(files, digest: str | None) -> None:
    """Make sure `volume.npy` is whole, rewriting it from `volume.npz` if it is not; or 404."""
    from service.volumes import VolumeError, load_normalised

    try:
        if files.volume_npy.exists() and (digest is None or file_digest(files.volume_npy) == digest):
            return
    except OSError:
        pass
    _log.warning("%s is missing or fails its checksum; rewriting it", files.volume_npy)
    try:
        values = load_normalised(files.volume_npz).values
    except VolumeError:
        raise ApiError(404, "the job's volume file is gone or damaged and cannot be rebuilt") from None
    tmp = files.root / f".volume.npy.{secrets.token_hex(4)}.tmp"
    with open(tmp, "wb") as f:
        np.save(f, values)
    if digest is not None and file_digest(tmp) != digest:
        tmp.unlink()
        raise ApiError(404, "the job's volume file is damaged and its copy disagrees with it")
    files.volume_npy_gz.unlink(missing_ok=True)
    os.replace(tmp, files.volume_npy)


def _gzipped(src: Path, dst: Path) -> Path:
    """`dst`, the gzip of `src`, made once on first request (atomically)."""
    if not dst.exists():
        tmp = dst.with_name(f".{dst.name}.{secrets.token_hex(4)}.tmp")
        with open(src, "rb") as fin, gzip.open(tmp, "wb", compresslevel=6) as fout:
            shutil.copyfileobj(fin, fout, 1 << 20)
        os.replace(tmp, dst)
    return dst


viewer = APIRouter(tags=["viewer"])


def _index(config: ServiceConfig) -> FileResponse:
    page = config.web_dir / "index.html"
    if not page.is_file():
        raise ApiError(404, "the viewer is not installed (no web/index.html)")
    return FileResponse(page, media_type="text/html")


@viewer.get("/", response_class=FileResponse, summary="The viewer's start page")
def index(config: ServiceConfig = Depends(get_config)):
    return _index(config)


@viewer.get("/view/{job_id}", response_class=FileResponse, summary="The viewer of one job",
            responses={404: {"model": ErrorBody}})
def view(rec: JobRecord = Depends(get_job), config: ServiceConfig = Depends(get_config)):
    return _index(config)


@viewer.get("/favicon.ico", include_in_schema=False)
def favicon(config: ServiceConfig = Depends(get_config)):
    icon = config.web_dir / "favicon.ico"
    return FileResponse(icon) if icon.is_file() else Response(status_code=204)


system = APIRouter(tags=["service"])


@system.get("/healthz", response_model=Health)
def healthz() -> Health:
    return Health()


@system.get("/stats", response_model=Stats, summary="Queue depth, workers, throughput, disk use",
            responses={503: {"model": ErrorBody}})
def stats(request: Request, store: Store = Depends(get_store),
          config: ServiceConfig = Depends(get_config)) -> Stats:
    runner = request.app.state.runner
    used, age = store.disk_usage(config.disk_usage_ttl_s)
    return Stats(**store.queue_figures(), workers_configured=runner.workers_configured,
                 workers_alive=runner.workers_alive(), worker_restarts=runner.restarts,
                 disk_bytes=used, disk_bytes_age_seconds=age,
                 disk_free_bytes=shutil.disk_usage(store.data_dir).free,
                 expire_after_seconds=config.expire_after_s)


# ----------------------------------------------------------------------------- the app

def _detail_of_validation(exc: RequestValidationError) -> str:
    return "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())


def _is_disk_full(exc: BaseException) -> bool:
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    return isinstance(exc, sqlite3.OperationalError) and "full" in str(exc).lower()


def sweep(store: Store, config: ServiceConfig) -> list[str]:
    """One pass of the sweeper: expire finished jobs, drop abandoned uploads; the expired ids."""
    expired = store.expire_finished(config.expire_after_s)
    store.sweep_incoming(config.upload_timeout_s + 60.0)
    store.restore_reserve()
    if expired:
        _log.info("expired %d finished jobs: %s", len(expired), ", ".join(expired))
    return expired


async def _sweeper(store: Store, config: ServiceConfig) -> None:
    while True:
        try:
            await run_in_threadpool(sweep, store, config)
        except (sqlite3.OperationalError, OSError):  # locked or full: try again next time
            _log.exception("the sweeper's pass failed")
        await asyncio.sleep(config.sweep_interval_s)


def create_app(config: ServiceConfig, runner=None) -> FastAPI:
    """The service's app. `runner` defaults to `make_runner` of the config (started by the lifespan)."""
    from service.runner import make_runner

    store = Store(config.data_dir, lease_seconds=config.lease_seconds,
                  busy_timeout_s=config.db_busy_timeout_s)
    runner = runner or make_runner(config.data_dir, workers=config.workers,
                                   scheduler=config.scheduler, lease_seconds=config.lease_seconds,
                                   busy_timeout_s=config.db_busy_timeout_s)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        store.requeue_expired()
        runner.start()
        sweeper = asyncio.create_task(_sweeper(store, config))
        try:
            yield
        finally:
            sweeper.cancel()
            await run_in_threadpool(runner.stop)

    app = FastAPI(title="illumgrid", version="0.1.0", lifespan=lifespan,
                  description="Bake global illumination of a volume's isosurfaces into a 3D grid.")
    app.state.config, app.state.store, app.state.runner = config, store, runner

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        return JSONResponse({"detail": _detail_of_validation(exc)}, status_code=422)

    @app.exception_handler(sqlite3.OperationalError)
    async def database_error(request: Request, exc: sqlite3.OperationalError):
        if _is_disk_full(exc):
            return _disk_full(exc)
        _log.warning("database unavailable for %s %s: %s", request.method, request.url.path, exc)
        return JSONResponse({"detail": f"the job database is unavailable ({exc}); retry in a few"
                                       " seconds"}, status_code=503,
                            headers={"retry-after": str(_RETRY_AFTER_S)})

    @app.exception_handler(OSError)
    async def os_error(request: Request, exc: OSError):
        if not _is_disk_full(exc):
            raise exc
        return _disk_full(exc)

    app.include_router(jobs)
    app.include_router(viewer)
    app.include_router(system)
    app.mount("/web", StaticFiles(directory=config.web_dir, check_dir=False), name="web")
    if config.token:
        app.add_middleware(BearerTokenGuard, token=config.token)
    return app


def _disk_full(exc: BaseException) -> JSONResponse:
    _log.error("disk full: %s", exc)
    return JSONResponse({"detail": f"the server's disk is full, nothing was stored ({exc})"},
                        status_code=507)


def header_guarded_protocol(header_timeout_s: float):
    """uvicorn's HTTP protocol class, closing connections whose request head stalls.

    uvicorn times out idle keep-alive connections but not a client that opens a connection, or
    sends part of a request head, and then stalls; this one closes such a connection
    `header_timeout_s` after it opened or after the first byte of the head.
    """
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    class HeaderGuardedProtocol(HttpToolsProtocol):
        _head_timer = None

        def _arm(self):
            if self._head_timer is None:
                self._head_timer = self.loop.call_later(header_timeout_s, self._head_timed_out)

        def _disarm(self):
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timed_out(self):
            self._head_timer = None
            if not self.transport.is_closing():
                _log.warning("closing a connection from %s: no complete request head in %g s",
                             self.client, header_timeout_s)
                self.transport.close()

        def connection_made(self, transport):
            super().connection_made(transport)
            self._arm()

        def data_received(self, data: bytes) -> None:
            if self.cycle is None or self.cycle.response_complete:
                self._arm()  # the start of a new request head
            super().data_received(data)

        def on_headers_complete(self) -> None:
            self._disarm()
            super().on_headers_complete()

        def connection_lost(self, exc):
            self._disarm()
            super().connection_lost(exc)

    return HeaderGuardedProtocol


def serve(host: str = "127.0.0.1", port: int = 8000, data_dir: str | os.PathLike = "data",
          workers: int = 2, token: str | None = None, scheduler: str | None = None, *,
          max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES, lease_seconds: float = 15.0,
          log_level: str = "info", **options) -> None:
    """Run the service under uvicorn until interrupted (the token defaults to $ILLUMGRID_TOKEN).

    `options` are further `ServiceConfig` fields (`expire_after_s`, `upload_idle_timeout_s`,
    `header_timeout_s`, ...).
    """
    import uvicorn

    config = ServiceConfig(data_dir=Path(data_dir), workers=workers,
                           token=token or os.environ.get("ILLUMGRID_TOKEN") or None,
                           max_upload_bytes=max_upload_bytes, lease_seconds=lease_seconds,
                           scheduler=scheduler, **options)
    uvicorn.run(create_app(config), host=host, port=port, log_level=log_level,
                http=header_guarded_protocol(config.header_timeout_s))


def _main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(description="run the illumgrid service (see also `illumgrid serve`)")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--data-dir", default="data")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--max-upload-bytes", type=int, default=DEFAULT_MAX_UPLOAD_BYTES)
    ap.add_argument("--lease-seconds", type=float, default=15.0)
    ap.add_argument("--expire-after-s", type=float, default=DEFAULT_EXPIRE_AFTER_S)
    ap.add_argument("--log-level", default="warning")
    a = ap.parse_args(argv)
    serve(a.host, a.port, a.data_dir, a.workers, max_upload_bytes=a.max_upload_bytes,
          lease_seconds=a.lease_seconds, log_level=a.log_level, expire_after_s=a.expire_after_s)


if __name__ == "__main__":
    _main()
