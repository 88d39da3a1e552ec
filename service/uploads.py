"""Uploads: the `POST /jobs` multipart body streamed to disk within limits, and its form read.

The form is the model `service.models.UploadForm`; `receive_upload` writes the volume file part
to the data folder in chunks (413 past the size limit, 408 when the client stalls),
`upload_fields` validates the other fields as `UploadFields`, and `read_upload` /
`parse_settings` turn them into a validated `Volume` and `BakeSettings` (4xx naming the problem).
"""
from __future__ import annotations

import asyncio
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from fastapi import Request
from pydantic import ValidationError
from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header

from illumgrid.service.config import ServiceConfig
from illumgrid.service.errors import ApiError, validation_message
from illumgrid.service.models import UploadFields
from illumgrid.worker.bake import BakeSettings
from illumgrid.worker.files import check_room
from illumgrid.worker.formats import (RawLayout, UnknownFormatError, VolumeError, VolumeTooLargeError,
                                      raw_layout_from_name, read_volume)
from illumgrid.worker.rounds import Budget, BudgetError, parse_tolerance

_log = logging.getLogger("illumgrid.service")
_MAX_FIELD_BYTES = 1 << 20
_DRAIN_BYTES = 64 << 20  # read (and drop) this much past the limit so the client sees the 413
_FILE_FIELDS = ("file", "volume")
# Suffixes that tell the format; the upload is stored under our own name with one of them. Not
# .mhd: only a header read from a path named .mhd may open a data file beside it.
_SUFFIXES = (".nii.gz", ".npy", ".nrrd", ".nhdr", ".nii", ".raw", ".tiff", ".tif", ".dcm", ".zip", ".mha")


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

    Python-multipart's streaming parser, driven by hand: Starlette's `request.form()` spools the
    whole body to a temporary folder before the route runs, with no limit on a file part's size
    and no idle or total timeout, so it could not answer 413 or 408 mid-stream.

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
            check_room(dest)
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


def upload_fields(up: Upload) -> UploadFields:
    """The form's fields besides the file, validated as `UploadFields`; 422 naming each bad one."""
    try:
        return UploadFields.model_validate(up.fields)
    except ValidationError as e:
        problems = []
        for err in e.errors():
            name = ".".join(map(str, err["loc"]))
            if err["type"] == "extra_forbidden":
                problems.append(f"unknown field {name!r} (the form takes file, {', '.join(UploadFields.model_fields)})")
            else:
                problems.append(f"field {name!r}: {err['msg']}, got {str(err.get('input'))[:80]!r}")
        raise ApiError(422, "invalid form: " + "; ".join(problems)) from None


def _triple(form: UploadFields, key: str, kind):
    text = getattr(form, key)
    if not text.strip():
        return None
    try:
        values = tuple(kind(p) for p in text.replace(" ", ",").split(",") if p)
    except ValueError:
        raise ApiError(422, f"field {key!r} wants three comma-separated numbers, got {text[:80]!r}") from None
    if len(values) != 3:
        raise ApiError(422, f"field {key!r} wants three comma-separated numbers, got {text[:80]!r}")
    return values


def _upload_format(form: UploadFields) -> str | None:
    """The format the form names (field `format`), or None to let the file's name decide."""
    fmt = form.format.strip().lower().lstrip(".")
    if fmt:
        return {"nii": "nifti", "nii.gz": "nifti"}.get(fmt, fmt)
    if form.shape.strip():
        return "raw"
    return None


def _level(form: UploadFields) -> int | None:
    """The OME-Zarr multiscale level the form asks for (field `level`), or None for the default."""
    text = form.level.strip()
    if not text:
        return None
    if not (text.isascii() and text.isdigit()):
        raise ApiError(422, f"field 'level' wants a multiscale level 0, 1, 2, ..., got {text[:80]!r}")
    return int(text)


def _raw_layout(form: UploadFields, filename: str, fmt: str | None):
    """The raw layout from the form's fields (or the file name's `name_NXxNYxNZ_dtype.raw`)."""
    shape = _triple(form, "shape", int)
    if shape is None:
        return raw_layout_from_name(filename) if fmt in (None, "raw") else None
    return RawLayout(shape_xyz=shape, dtype=form.dtype, byte_order=form.byte_order,
                     spacing=_triple(form, "spacing", float) or (1.0, 1.0, 1.0),
                     origin=_triple(form, "origin", float) or (0.0, 0.0, 0.0))


def _volume_error_status(e) -> int:
    if isinstance(e, UnknownFormatError):
        return 415
    if isinstance(e, VolumeTooLargeError):
        return 413
    return 422


def read_upload(up: Upload, form: UploadFields, config: ServiceConfig):
    """Parse and validate the uploaded volume as `form` describes it; 4xx naming the problem (415
    format, 413 size, 422). Spacing and origin fields place a raw volume, and replace the
    placement another format's file gives."""
    # Read from our own file name with the upload's suffix, so the name never becomes a path.
    suffix = next((s for s in _SUFFIXES if up.filename.lower().endswith(s)), "")
    path = up.path.with_name(up.path.stem + suffix)
    os.replace(up.path, path)
    up.path = path
    fmt = _upload_format(form)
    level = _level(form)
    try:
        raw = _raw_layout(form, up.filename, fmt)
        spacing = _triple(form, "spacing", float) if raw is None else None
        origin = _triple(form, "origin", float) if raw is None else None
        return read_volume(path, fmt=fmt, raw=raw, spacing=spacing, origin=origin, level=level,
                           max_bytes=config.max_upload_bytes, max_voxels=config.max_voxels)
    except VolumeError as e:
        message = str(e).replace(path.name, up.filename or "the volume file")
        raise ApiError(_volume_error_status(e), message) from None
    except Exception as e:  # noqa: BLE001 - a reader's unforeseen failure is still bad input
        _log.exception("reading an upload failed")
        message = f"{type(e).__name__}: {e}".replace(path.name, up.filename or "the volume file")
        raise ApiError(422, f"cannot read the volume: {message}") from None


def parse_settings(text: str | None):
    """The form's `settings` JSON as `BakeSettings`; 422 naming the offending field."""
    if text is None or not text.strip():
        return BakeSettings()
    try:
        return BakeSettings.model_validate_json(text)
    except ValidationError as e:
        raise ApiError(422, f"invalid settings: {validation_message(e.errors(), 'settings')}") from None


def parse_tolerance_fields(form: UploadFields):
    """The form's `tolerance` ("3%" or "0.03") and `budget` ("300s", "5min", "2e9rays") as
    (tolerance, `worker.rounds.Budget`), or None without a tolerance; 422 naming the field."""
    tolerance, budget = form.tolerance.strip(), form.budget.strip()
    if not tolerance:
        if budget:
            raise ApiError(422, "invalid budget: a budget limits a bake to a tolerance; give a tolerance too")
        return None
    try:
        value = parse_tolerance(tolerance)
    except BudgetError as e:
        raise ApiError(422, f"invalid tolerance: {e}") from None
    try:
        return value, Budget.parse(budget or None)
    except BudgetError as e:
        raise ApiError(422, f"invalid budget: {e}") from None
