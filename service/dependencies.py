"""What the routes depend on: the config, the store and the job a path names."""
from __future__ import annotations

from fastapi import Depends, Request

from illumgrid.service.config import ServiceConfig
from illumgrid.service.errors import ApiError
from illumgrid.service.records import JobRecord, UnknownJobError
from illumgrid.service.store import Store, is_job_id


def get_config(request: Request) -> ServiceConfig:
    return request.app.state.config


def get_store(request: Request) -> Store:
    return request.app.state.store


def get_runner(request: Request):
    """The app's `Runner` (local worker processes or a Dask cluster)."""
    return request.app.state.runner


def get_job(job_id: str, store: Store = Depends(get_store)) -> JobRecord:
    """The job named in the path, or 404."""
    if not is_job_id(job_id):
        raise ApiError(404, "unknown job id")
    try:
        return store.get_job(job_id)
    except UnknownJobError:
        raise ApiError(404, "unknown job id") from None
