"""The service's API contract: pydantic models of every JSON body it sends (OpenAPI at /openapi.json)."""
from __future__ import annotations

from enum import Enum
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from illumgrid.worker.formats.arrays import RAW_DTYPES
from illumgrid.worker.bake import BakeSettings


class JobState(str, Enum):
    """Life of a job: queued -> running -> done | failed; cancelled at any point before done."""

    queued = "queued"
    running = "running"
    done = "done"
    failed = "failed"
    cancelled = "cancelled"


ACTIVE_STATES = (JobState.queued, JobState.running)


class JobLinks(BaseModel):
    """Where to find a job's parts (paths relative to the server)."""

    status: str = Field(description="GET: the job's state and progress")
    log: str = Field(description="GET: the job's log")
    grid: str = Field(description="GET: the baked illumination grid (OpenEXR), once done")
    volume: str = Field(description="GET: the normalised float32 volume as .npy, C-order (z, y, x)")
    viewer: str = Field(description="the WebGL viewer page of this job")


class JobProgress(BaseModel):
    """How far the bake is: level sets illuminated out of the plan's total.

    A bake to a tolerance does not know how many rounds it will take: round r (0 first) fills the
    half of what is left, ``fraction = 1 - 2**-r * (1 - d / (2 t))`` with d of its t level tasks
    done, so the fraction never falls when a round is added and reaches 1 only when the job is
    done; `levels_total` counts the level tasks of the rounds so far and grows with each.
    """

    levels_done: int = Field(ge=0)
    levels_total: int = Field(ge=0)
    fraction: float = Field(ge=0.0, le=1.0, description="levels_done / levels_total (1 when done); for a "
                            "bake to a tolerance, each round fills half of what is left")
    eta_seconds: float | None = Field(None, description="estimated seconds to finish; null if unknown")


class JobTimings(BaseModel):
    """Wall-clock times of a job, Unix seconds (UTC) and durations in seconds."""

    created: float
    started: float | None = None
    finished: float | None = None
    queued_seconds: float | None = Field(None, description="from created to the first task claimed")
    run_seconds: float | None = Field(None, description="from the first task claimed to finished (or now)")
    task_seconds: float = Field(0.0, description="sum of the seconds spent in finished tasks")


class VolumeInfo(BaseModel):
    """The normalised volume of a job (frames as in docs/design.md)."""

    shape_zyx: tuple[int, int, int] = Field(description="(D, H, W) of the C-order float32 array")
    spacing: tuple[float, float, float] = Field(description="sample spacing x, y, z in world units")
    origin: tuple[float, float, float] = Field(description="world xyz of sample [0, 0, 0]")
    value_range: tuple[float, float]
    content_hash: str = Field(description="digest of values, spacing and origin (the volume's ETag)")
    filename: str = Field(description="the uploaded file's name, for display only")
    npy_sha256: str | None = Field(None, description="SHA-256 of the served .npy file (checked before serving)")


class ErrorEstimate(BaseModel):
    """The bake's own estimate of the hybrid viewer's error (worker/crossval.py), from each baked
    level set predicted by the others: relative RMS error of luminance, as fractions (0.05 = 5 %),
    the measure of docs/accuracy.md."""

    overall: float | None = Field(description="the whole range of isovalues")
    per_level: list[float | None] = Field(description="around each baked isovalue (the job's `isovalues`); "
                                          "null for a level set without samples")
    exponent: float = Field(description="how the error in value grows with the gap between baked levels")


class RoundReport(BaseModel):
    """One assembled round of a bake to a tolerance."""

    round: int = Field(ge=0, description="0 the plan's own level sets, then each round added")
    levels: int = Field(ge=0, description="isovalues of the grid assembled after the round")
    estimate: float | None = Field(description="the grid's estimated error after the round (fraction)")
    rays: int = Field(ge=0, description="rays traced by all rounds so far")
    seconds: float = Field(ge=0.0, description="seconds the level sets of all rounds so far took to "
                           "trace, summed over workers (what a seconds budget counts)")
    added: int = Field(0, ge=0, description="isovalues the next round adds")
    traced_again: int = Field(0, ge=0, description="isovalues the next round traces with more paths")


class ToleranceRounds(BaseModel):
    """A bake to a tolerance (`worker.rounds`): rounds of level sets added where the estimated
    error is over `tolerance` and paths where it is noise, until it is met or the budget ends."""

    tolerance: float = Field(gt=0.0, lt=1.0, description="the asked relative RMS error (0.03 = 3 %)")
    budget_seconds: float | None = Field(None, description="trace seconds the rounds may spend (summed over "
                                         "workers); null: no limit")
    budget_rays: float | None = Field(None, description="rays the rounds may trace; null: no limit")
    max_rounds: int = Field(ge=1, description="rounds at most, round 0 included")
    round: int = Field(ge=0, description="the round being baked now (the last one once done)")
    rounds: list[RoundReport] = Field(description="a report per round assembled, oldest first")
    stopped: Literal["met", "budget", "rounds", "converged"] | None = Field(
        None, description="once done, why: the estimate met the tolerance, the next round would overrun the "
        "budget, the most rounds ran, or no level set was left to add")


class Job(BaseModel):
    """A bake job as `GET /jobs/{id}` reports it."""

    id: str
    state: JobState
    progress: JobProgress
    timings: JobTimings
    settings: BakeSettings = Field(description="the job's bake settings, every field")
    isovalues: list[float]
    plan_hash: str
    volume: VolumeInfo
    rays: int = Field(0, description="rays traced by the finished level sets")
    error: str | None = None
    error_estimate: ErrorEstimate | None = Field(None, description="once done: the bake's estimate of "
                                                 "the viewer's error (null for a bake without per-level cubes)")
    grid_version: int = Field(0, ge=0, description="version of the grid `links.grid` serves now: 0 none yet, "
                              "1.. partial grids published while the job runs (coarse to fine in value), "
                              "`grid_versions` the finished one")
    grid_versions: int = Field(1, ge=1, description="the version of the finished grid (preview rounds + 1); "
                               "a bake to a tolerance adds one per round")
    tolerance: ToleranceRounds | None = Field(None, description="a bake to a tolerance: its rounds")
    warnings: list[str] = Field(default_factory=list, description="once done: what the bake found wrong, "
                                "each naming the setting to change (e.g. an object lit from its solid side: "
                                "settings.scene.solid)")
    links: JobLinks


class JobCreated(BaseModel):
    """The answer to `POST /jobs` (202): the job is queued; follow `links.status`."""

    id: str
    state: JobState
    levels_total: int
    isovalues: list[float]
    links: JobLinks


class JobList(BaseModel):
    """A page of jobs, newest first."""

    jobs: list[Job]
    total: int
    offset: int
    limit: int


class LogEntry(BaseModel):
    """One line of a job's log."""

    time: float = Field(description="Unix seconds")
    event: str = Field(description="created, level_done, preview_done, round_done (a bake to a tolerance "
                       "goes on), assemble_done, task_failed, requeued, cancelled, ...")
    task: int | None = Field(None, description="level-set index, or null for the assemble task / the job")
    message: str
    data: dict = Field(default_factory=dict, description="figures of the event (seconds, rays, points, ...)")


class JobLog(BaseModel):
    """A job's log, oldest first."""

    id: str
    entries: list[LogEntry]


class Health(BaseModel):
    status: str = "ok"


class Stats(BaseModel):
    """The service at a glance."""

    queue_depth: int = Field(description="tasks waiting (queued or with an expired lease)")
    tasks_running: int
    jobs_by_state: dict[str, int]
    workers_configured: int
    workers_alive: int
    worker_restarts: int
    tasks_done_last_minute: int
    tasks_done_last_hour: int
    rays_last_hour: int
    rays_per_second_last_hour: float = Field(description="rays of the level sets done in the last hour / task seconds")
    disk_bytes: int = Field(description="bytes under the data directory (measured at most every few seconds)")
    disk_bytes_age_seconds: float = Field(0.0, description="how old the disk_bytes figure is")
    disk_free_bytes: int
    expire_after_seconds: float = Field(description="finished jobs are deleted this long after they finished")


class UploadFields(BaseModel):
    """The `POST /jobs` form's fields besides the file, as the route validates them
    (`service.uploads.upload_fields`; a field it does not know is a 422 naming it)."""

    model_config = ConfigDict(extra="forbid")
    settings: str = Field("", description="BakeSettings as a JSON string (defaults if absent)")
    format: str = Field("", description="npy, nrrd, nii, nii.gz, raw, tiff, dicom, omezarr, metaimage or "
                        "zip (default: from the file name)")
    level: str = Field("", description="OME-Zarr only: the multiscale level, 0 the finest (default: "
                       "the finest within the size limit)")
    shape: str = Field("", description="raw only: sample counts x,y,z")
    dtype: Literal[RAW_DTYPES] = Field(  # type: ignore[valid-type]
        "float32", description="raw only: numpy dtype name (default float32)")
    byte_order: Literal["little", "big"] = Field("little", description="raw only")
    spacing: str = Field("", description="spacing x,y,z in world units: a raw volume's samples' (default "
                         "1,1,1), or in place of the spacing another format's file gives")
    origin: str = Field("", description="world x,y,z of the first sample: a raw volume's (default 0,0,0), "
                        "or in place of the origin another format's file gives")
    tolerance: str = Field("", description="bake in rounds until the estimated error meets this: 3% or 0.03 "
                           "(default: one round)")
    budget: str = Field("", description="with tolerance: stop before a round that would overrun this: trace "
                        "seconds (300, 300s, 5min) or rays (2e9rays)")


class UploadForm(UploadFields):
    """The `POST /jobs` multipart form: the volume file and `UploadFields` (the body is streamed
    to disk by `service.uploads`, the fields validated by the same model)."""

    file: bytes = Field(description="the volume: .npy, .nrrd, .nii, .nii.gz, raw bytes, a .tif / .tiff "
                        "stack (OME-TIFF, ImageJ), a .mha MetaImage, or a .zip of a DICOM series, TIFF "
                        "slices or an OME-Zarr")


class ErrorBody(BaseModel):
    """Every 4xx answer: what was wrong."""

    detail: str
