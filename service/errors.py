"""Errors as the API answers them: `{"detail": "..."}` with a 4xx, 503 (database busy) or 507 (disk full)."""
from __future__ import annotations

import errno
import logging
import sqlite3
from typing import Iterable

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

_log = logging.getLogger("illumgrid.service")
_RETRY_AFTER_S = 2


class ApiError(HTTPException):
    """A 4xx (or 503) answer naming what was wrong with the request or the service."""


def validation_message(errors: Iterable[dict], root: str = "") -> str:
    """One line naming each failed field of a pydantic `errors()` list: `loc.path: message; ...`.

    `root` names the whole input where an error has an empty location.
    """
    return "; ".join(f"{'.'.join(map(str, e['loc'])) or root}: {e['msg']}" for e in errors)


def is_disk_full(exc: BaseException) -> bool:
    """Whether `exc` is a write that failed for want of disk space (or quota)."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    return isinstance(exc, sqlite3.OperationalError) and "full" in str(exc).lower()


def _disk_full(exc: BaseException) -> JSONResponse:
    _log.error("disk full: %s", exc)
    return JSONResponse({"detail": f"the server's disk is full, nothing was stored ({exc})"},
                        status_code=507)


def add_error_handlers(app: FastAPI) -> None:
    """Answer bad parameters with 422, a locked database with 503, a full disk with 507."""

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        return JSONResponse({"detail": validation_message(exc.errors())}, status_code=422)

    @app.exception_handler(sqlite3.OperationalError)
    async def database_error(request: Request, exc: sqlite3.OperationalError):
        if is_disk_full(exc):
            return _disk_full(exc)
        _log.warning("database unavailable for %s %s: %s", request.method, request.url.path, exc)
        return JSONResponse({"detail": f"the job database is unavailable ({exc}); retry in a few"
                                       " seconds"}, status_code=503,
                            headers={"retry-after": str(_RETRY_AFTER_S)})

    @app.exception_handler(OSError)
    async def os_error(request: Request, exc: OSError):
        if not is_disk_full(exc):
            raise exc
        return _disk_full(exc)
