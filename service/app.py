"""The baking service's app: upload a volume, follow its bake, download the grid, view it.

`create_app(config)` builds the FastAPI app from its routers (`service.routes`: jobs, the viewer
pages, the service's figures); its lifespan requeues leases that expired while the server was
down and starts the runner's worker processes, and a sweeper that expires finished jobs.
`serve(...)` runs it under uvicorn (`illumgrid serve` on the command line), dropping clients that
stall before their request head is complete. Every bad input is answered with a 4xx and
`{"detail": "..."}` naming the problem; a locked database with 503 and a full disk with 507, both
with a message; with a token set, every route wants `Authorization: Bearer <token>` (or
`?token=` for pages opened in a browser). Result files are checked against the digest recorded
when they were written before they are served (see `docs/reliability.md`).
"""
from __future__ import annotations

import asyncio
import logging
import os
import sqlite3
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool

from illumgrid.service.auth import BearerTokenGuard
from illumgrid.service.config import DB_BUSY_TIMEOUT_S, DEFAULT_MAX_UPLOAD_BYTES, LEASE_SECONDS, ServiceConfig
from illumgrid.service.errors import add_error_handlers
from illumgrid.service.guards import header_guarded_protocol
from illumgrid.service.jobs import sweep
from illumgrid.service.routes import jobs, pages
from illumgrid.service.runner import LocalRunner
from illumgrid.service.store import Store
from illumgrid.service.tasks import Runner

_log = logging.getLogger("illumgrid.service")


def make_runner(data_dir: str | os.PathLike, *, workers: int = 2, scheduler: str | None = None,
                lease_seconds: float = LEASE_SECONDS, busy_timeout_s: float = DB_BUSY_TIMEOUT_S) -> Runner:
    """The runner for `serve`: local worker processes, or a Dask cluster.

    Parameters
    ----------
    data_dir : path
        The store's folder. With a Dask scheduler it must be on a file system every Dask worker
        reads and writes at the same absolute path.
    workers : int
        Local worker processes; with `scheduler="local"`, the embedded cluster's worker processes.
    scheduler : str or None
        None: local worker processes (the default). `tcp://HOST:PORT`: the Dask scheduler whose
        workers run the tasks. `"local"`: an embedded Dask `LocalCluster` of `workers` processes.
    lease_seconds : float
        Task lease in the store.
    busy_timeout_s : float
        How long the local workers' writes wait for a lock on the database before they fail and
        are tried again.
    """
    if scheduler:
        from illumgrid.service.dask_runner import DaskRunner  # imports distributed: only when asked for

        return DaskRunner(data_dir, scheduler, workers=workers, lease_seconds=lease_seconds)
    return LocalRunner(data_dir, workers=workers, lease_seconds=lease_seconds,
                       busy_timeout_s=busy_timeout_s)


async def _sweeper(store: Store, config: ServiceConfig) -> None:
    while True:
        try:
            await run_in_threadpool(sweep, store, config)
        except (sqlite3.OperationalError, OSError):  # locked or full: try again next time
            _log.exception("the sweeper's pass failed")
        await asyncio.sleep(config.sweep_interval_s)


def create_app(config: ServiceConfig, runner=None) -> FastAPI:
    """The service's app. `runner` defaults to `make_runner` of the config (started by the lifespan)."""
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

    add_error_handlers(app)
    app.include_router(jobs.router)
    app.include_router(pages.viewer)
    app.include_router(pages.system)
    app.mount("/web", StaticFiles(directory=config.web_dir, check_dir=False), name="web")
    if config.token:
        app.add_middleware(BearerTokenGuard, token=config.token)
    return app


def serve(host: str = "127.0.0.1", port: int = 8000, data_dir: str | os.PathLike = "data",
          workers: int = 2, token: str | None = None, scheduler: str | None = None, *,
          max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES, lease_seconds: float = LEASE_SECONDS,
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
