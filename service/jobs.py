"""Jobs: an upload made into a queued job, the API's view of a job, its files served, the sweep."""
from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path


from illumgrid.service.config import ServiceConfig
from illumgrid.service.errors import ApiError
from illumgrid.service.models import (ErrorEstimate, JobCreated, JobLinks, JobProgress, JobState, JobTimings, Job,
                                      ToleranceRounds, VolumeInfo)
from illumgrid.service.records import JobFiles, JobRecord, file_digest
from illumgrid.service.store import Store, new_job_id
from illumgrid.service.tasks import write_tolerance
from illumgrid.service.uploads import Upload, parse_settings, parse_tolerance_fields, read_upload, upload_fields
from illumgrid.worker.bake import plan_bake
from illumgrid.worker.formats import save_normalised
from illumgrid.worker.rounds import MAX_ROUNDS

_log = logging.getLogger("illumgrid.service")


def prepare_job(store: Store, up: Upload, config: ServiceConfig) -> JobCreated:
    """Validate, normalise and save the volume, plan the bake and queue its tasks."""
    t0 = time.perf_counter()
    form = upload_fields(up)
    settings = parse_settings(form.settings)
    tolerance = parse_tolerance_fields(form)
    if tolerance is not None and settings.grid.level_resolution == 0:
        raise ApiError(422, "invalid tolerance: a bake to a tolerance needs the per-level cubes its error "
                            "estimate is made from (settings grid.level_resolution > 0)")
    volume = read_upload(up, form, config)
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
        save_normalised(volume, files.volume_npy)
        npy_digest = file_digest(files.volume_npy)
        spec = None if tolerance is None else write_tolerance(files, *tolerance, MAX_ROUNDS)
        lo, hi = float(volume.values.min()), float(volume.values.max())
        info = VolumeInfo(shape_zyx=volume.values.shape, spacing=volume.spacing, origin=volume.origin,
                          value_range=(lo, hi), filename=up.filename,
                          content_hash=plan.volume_hash, npy_sha256=npy_digest)
        store.create_job(job_id, filename=up.filename, plan=plan, volume=info.model_dump(mode="json"),
                         data={"upload_bytes": up.size, "seconds_upload": up.seconds,
                               "seconds_read": t_read, "seconds_plan": t_plan,
                               "seconds_save": time.perf_counter() - t0 - t_read - t_plan,
                               "isovalue_method": plan.report.get("method")}, tolerance=spec)
    except BaseException:
        shutil.rmtree(files.root, ignore_errors=True)
        raise
    return JobCreated(id=job_id, state=JobState.queued, levels_total=len(plan.isovalues),
                      isovalues=list(plan.isovalues), links=links_of(job_id))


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
    elif rec.rounds:  # round r fills half of what is left (JobProgress)
        start = rec.rounds.get("start", 0)
        part = max(done - start, 0) / max(total - start, 1)
        fraction = 1.0 - 2.0 ** -rec.rounds.get("round", 0) * (1.0 - part / 2.0)
        if rec.state == JobState.running and rec.started and fraction > 0:
            eta = (end - rec.started) * (1.0 - fraction) / fraction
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
               error=rec.error, error_estimate=_error_estimate(rec), grid_version=grid_version(rec),
               grid_versions=rec.previews + 1, tolerance=_tolerance(rec), warnings=_warnings(rec),
               links=links_of(rec.id))


def _tolerance(rec: JobRecord) -> ToleranceRounds | None:
    r = rec.rounds
    if not r:
        return None
    return ToleranceRounds(tolerance=r["tolerance"], budget_seconds=r["budget"]["seconds"],
                           budget_rays=r["budget"]["rays"], max_rounds=r["max_rounds"], round=r["round"],
                           rounds=r["history"], stopped=r["stopped"] if rec.state == JobState.done else None)


def grid_version(rec: JobRecord) -> int:
    """The version of the grid `GET /jobs/{id}/grid.exr` serves now: the finished grid's
    (previews + 1) once done, else the latest partial's (0: none yet)."""
    if rec.state == JobState.done:
        return rec.previews + 1
    return 0 if rec.preview_round is None else rec.preview_round + 1


def _warnings(rec: JobRecord) -> list[str]:
    return list((rec.assembled or {}).get("warnings") or []) if rec.state == JobState.done else []


def _error_estimate(rec: JobRecord) -> ErrorEstimate | None:
    est = (rec.assembled or {}).get("error_estimate") if rec.state == JobState.done else None
    return ErrorEstimate(**{k: est[k] for k in ("overall", "per_level", "exponent")}) if est else None


def check_volume_file(files: JobFiles, digest: str | None) -> None:
    """Serve `volume.npy` only whole: a file missing or failing its checksum is a 404."""
    try:
        if files.volume_npy.exists() and (digest is None or file_digest(files.volume_npy) == digest):
            return
    except OSError:
        pass
    _log.warning("%s is missing or fails its checksum", files.volume_npy)
    files.volume_npy_gz.unlink(missing_ok=True)
    raise ApiError(404, "the job's volume file is gone or damaged on disk")


def sweep(store: Store, config: ServiceConfig) -> list[str]:
    """One pass of the sweeper: expire finished jobs, drop abandoned uploads; the expired ids."""
    expired = store.expire_finished(config.expire_after_s)
    store.sweep_incoming(config.upload_timeout_s + 60.0)
    store.restore_reserve()
    if expired:
        _log.info("expired %d finished jobs: %s", len(expired), ", ".join(expired))
    return expired
