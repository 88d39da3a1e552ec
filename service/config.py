"""How the service runs: `ServiceConfig`, the settings `create_app` and `serve` take."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from illumgrid.worker.formats.checks import DEFAULT_MAX_VOXELS

_REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MAX_UPLOAD_BYTES = 2 * 1024**3
DEFAULT_EXPIRE_AFTER_S = 7 * 86400.0
# Defined once here; the store, the runners and the worker command read them.
LEASE_SECONDS = 15.0  # a task's lease: a dead worker's task is claimed again at most this long after
DB_BUSY_TIMEOUT_S = 5.0  # a database write waits this long for a lock held elsewhere, then fails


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
    max_voxels : int
        Largest accepted volume, in samples (x * y * z); larger ones are refused with a 413.
    lease_seconds : float
        Task lease; a dead worker's task is redone after at most this long.
    scheduler : str or None
        Where the level sets run: None on local worker processes, ``tcp://HOST:PORT`` on that Dask
        scheduler's cluster, ``local`` on an embedded one (`service.app.make_runner`).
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
    max_voxels: int = DEFAULT_MAX_VOXELS
    lease_seconds: float = LEASE_SECONDS
    scheduler: str | None = None
    web_dir: Path = field(default_factory=lambda: _REPO_ROOT / "web")
    expire_after_s: float = DEFAULT_EXPIRE_AFTER_S
    sweep_interval_s: float = 60.0
    upload_idle_timeout_s: float = 30.0
    upload_timeout_s: float = 3600.0
    header_timeout_s: float = 10.0
    db_busy_timeout_s: float = DB_BUSY_TIMEOUT_S
    disk_usage_ttl_s: float = 30.0
