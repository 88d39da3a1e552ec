"""The pages and figures of the service: the start page, the viewer, its favicon, `/healthz` and `/stats`."""
from __future__ import annotations

from fastapi import APIRouter, Depends, Query, Response
from fastapi.responses import FileResponse

from illumgrid.service.config import ServiceConfig
from illumgrid.service.dependencies import get_config, get_job, get_runner, get_store
from illumgrid.service.errors import ApiError
from illumgrid.service.models import ErrorBody, Health, Stats
from illumgrid.service.records import JobRecord
from illumgrid.service.store import Store
from illumgrid.worker.files import free_bytes

viewer = APIRouter(tags=["viewer"])


def _page(config: ServiceConfig, name: str = "index.html") -> FileResponse:
    page = config.web_dir / name
    if not page.is_file():
        raise ApiError(404, f"the web pages are not installed (no web/{name})")
    return FileResponse(page, media_type="text/html")


@viewer.get("/", response_class=FileResponse,
            summary="The start page: the jobs, and an upload that opens the viewer when baked")
def index(job: str | None = Query(None, description="open this job's viewer instead (as /view/{id})"),
          config: ServiceConfig = Depends(get_config)):
    return _page(config, "index.html" if job else "start.html")


@viewer.get("/view/{job_id}", response_class=FileResponse, summary="The viewer of one job",
            responses={404: {"model": ErrorBody}})
def view(rec: JobRecord = Depends(get_job), config: ServiceConfig = Depends(get_config)):
    return _page(config)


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
def stats(store: Store = Depends(get_store), config: ServiceConfig = Depends(get_config),
          runner=Depends(get_runner)) -> Stats:
    used, age = store.disk_usage(config.disk_usage_ttl_s)
    return Stats(**store.queue_figures(), workers_configured=runner.workers_configured,
                 workers_alive=runner.workers_alive(), worker_restarts=runner.restarts,
                 disk_bytes=used, disk_bytes_age_seconds=age,
                 disk_free_bytes=free_bytes(store.data_dir),
                 expire_after_seconds=config.expire_after_s)
