"""The jobs resource: upload a volume (`POST /jobs`), follow, cancel or delete its bake, download
the grid and the normalised volume."""
from __future__ import annotations

import time
from typing import Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from illumgrid.service.config import ServiceConfig
from illumgrid.service.dependencies import get_config, get_job, get_store
from illumgrid.worker.formats.encodings import ENCODINGS, VOLUME_HEADERS, encode_volume, volume_headers
from illumgrid.service.errors import ApiError
from illumgrid.service.jobs import check_volume_file, grid_version, job_view, prepare_job
from illumgrid.worker.files import gzipped
from illumgrid.service.models import (
    ACTIVE_STATES,
    ErrorBody,
    Job,
    JobCreated,
    JobList,
    JobLog,
    JobState,
    LogEntry,
    UploadForm,
)
from illumgrid.service.records import ASSEMBLE, JobRecord, preview_task
from illumgrid.service.store import Store
from illumgrid.service.uploads import receive_upload

_ERRORS = {401: {"model": ErrorBody}, 404: {"model": ErrorBody}, 422: {"model": ErrorBody},
           503: {"model": ErrorBody, "description": "the job database is busy; retry after a while"}}
_UPLOAD_ERRORS = {400: {"model": ErrorBody}, 408: {"model": ErrorBody}, 413: {"model": ErrorBody},
                  415: {"model": ErrorBody},
                  507: {"model": ErrorBody, "description": "the server's disk is full"}}

_UPLOAD_BODY = {"requestBody": {"required": True, "content": {
    "multipart/form-data": {"schema": UploadForm.model_json_schema()}}}}

router = APIRouter(prefix="/jobs", tags=["jobs"], responses=_ERRORS)


@router.post("", status_code=202, response_model=JobCreated, openapi_extra=_UPLOAD_BODY,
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


@router.get("", response_model=JobList, summary="Jobs, newest first")
def list_jobs(offset: int = Query(0, ge=0, le=2**62), limit: int = Query(50, ge=1, le=500),
              store: Store = Depends(get_store)) -> JobList:
    records, total = store.list_jobs(offset, limit)
    now = time.time()
    return JobList(jobs=[job_view(r, now) for r in records], total=total, offset=offset, limit=limit)


@router.get("/{job_id}", response_model=Job, summary="A job's state and progress")
def read_job(rec: JobRecord = Depends(get_job)) -> Job:
    return job_view(rec)


@router.delete("/{job_id}", status_code=200, response_model=Job | None,
               responses={204: {"description": "the finished job and its files are deleted"}},
               summary="Cancel an unfinished job, or delete a finished one with its files (204)")
def delete_job(rec: JobRecord = Depends(get_job), store: Store = Depends(get_store)):
    if rec.state in ACTIVE_STATES and store.cancel_job(rec.id):
        return job_view(store.get_job(rec.id))
    store.delete_job(rec.id)
    return Response(status_code=204)


@router.get("/{job_id}/log", response_model=JobLog, summary="A job's log, oldest first")
def read_log(rec: JobRecord = Depends(get_job), store: Store = Depends(get_store)) -> JobLog:
    return JobLog(id=rec.id, entries=[LogEntry(**e) for e in store.log_entries(rec.id)])


GRID_HEADERS = {
    "etag": "the grid's version: the plan's hash, and the partial grid's version",
    "x-grid-version": "the version served (the job's `grid_version`)",
    "x-grid-partial": "1 on a partial grid of a running job; absent on the finished one",
}


def declared(headers: dict[str, str]) -> dict:
    """OpenAPI header objects of a response, from header names and their descriptions."""
    return {name: {"description": text, "schema": {"type": "string"}} for name, text in headers.items()}


@router.get("/{job_id}/grid.exr", response_class=FileResponse,
            summary="The baked grid (OpenEXR); while the job runs, the latest partial grid",
            description="`x-grid-version` names the version served (the job's `grid_version`); "
                        "`x-grid-partial: 1` marks a partial grid of a running job (409 before the first).",
            responses={200: {"content": {"image/x-exr": {}}, "headers": declared(GRID_HEADERS)},
                       409: {"model": ErrorBody}})
def read_grid(rec: JobRecord = Depends(get_job), store: Store = Depends(get_store)):
    version = grid_version(rec)
    if rec.state == JobState.running and rec.preview_round is not None:
        # A partial grid, checked like any result; one damaged is not served (the next round's will be).
        if not store.verify_result(rec.id, preview_task(rec.preview_round)):
            raise ApiError(409, "the job's latest partial grid is damaged on disk; wait for the next")
        return FileResponse(store.files(rec.id).preview_exr(rec.preview_round), media_type="image/x-exr",
                            filename=f"{rec.id}-preview{version}.exr",
                            headers={"etag": f'"{rec.plan_hash}-{version}"', "x-grid-version": str(version),
                                     "x-grid-partial": "1", "cache-control": "no-store"})
    if rec.state != JobState.done:
        raise ApiError(409, f"the job is {rec.state.value}; its grid exists once it is done")
    if not store.verify_result(rec.id, ASSEMBLE):
        # Never serve a damaged grid: rebuild it from the level results (checked in turn).
        store.rebuild_grid(rec.id, "grid.exr is missing or fails its checksum")
        raise ApiError(503, "the job's grid file was damaged on disk; it is being assembled again,"
                       " retry once the job is done", headers={"retry-after": "5"})
    return FileResponse(store.files(rec.id).grid_exr, media_type="image/x-exr",
                        filename=f"{rec.id}.exr", headers={"etag": f'"{rec.plan_hash}"',
                                                           "x-grid-version": str(version)})


@router.get("/{job_id}/volume", response_class=FileResponse,
            summary="The volume as .npy, C-order (z, y, x): float32, or 8/16 bits with "
                    "x-volume-scale and x-volume-offset (worker/formats/encodings.py); gzip if accepted",
            responses={200: {"content": {"application/octet-stream": {}},
                             "headers": declared({"etag": "the volume's content and encoding", **VOLUME_HEADERS})}})
def read_volume_file(request: Request, rec: JobRecord = Depends(get_job),
                     store: Store = Depends(get_store),
                     encoding: Literal[ENCODINGS] = Query(  # type: ignore[valid-type]
                         "f32", description="f32 (the normalised volume), u16, u8 or auto (u8 where "
                                            "exact, else u16): value = offset + scale * sample")):
    files = store.files(rec.id)
    check_volume_file(files, rec.volume.get("npy_sha256"))
    zipped = "gzip" in request.headers.get("accept-encoding", "").lower()
    tag = "" if encoding == "f32" else f"-{encoding}"
    etag = f'"{rec.volume.get("content_hash", rec.plan_hash)}{tag}{"-gz" if zipped else ""}"'
    # Encoded once, on the first request: a revalidation (304) finds its file and says its map.
    enc = None if encoding == "f32" else encode_volume(files.volume_npy, files.root, encoding)
    headers = {"etag": etag, "vary": "Accept-Encoding",
               **volume_headers(rec.volume["shape_zyx"], rec.volume["spacing"], rec.volume["origin"], enc)}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    path = files.volume_npy if enc is None else enc.path
    if zipped:
        # The small encodings are made on the viewer's first request: compress them fast.
        path = (gzipped(files.volume_npy, files.volume_npy_gz) if encoding == "f32"
                else gzipped(path, path.with_name(path.name + ".gz"), level=1))
        headers["content-encoding"] = "gzip"
    return FileResponse(path, media_type="application/octet-stream", filename=f"{rec.id}.npy",
                        headers=headers)
