"""A bake as a folder any static file server opens in the viewer, with no service behind it.

`publish` writes (docs/sharing.md)::

    DIR/index.html            the viewer's page, its links relative, naming manifest.json
    DIR/web/...               the page's modules, shaders and WebAssembly (illumgrid/web)
    DIR/grid.exr              the grid file as baked
    DIR/volume.<enc>.npy.gz   the volume in the page's compact encoding (worker/formats/encodings.py), gzipped
    DIR/manifest.json         a `Manifest`: those files, the x-volume-* headers that
                              ``GET /jobs/{id}/volume`` sends with the volume, the first view,
                              a title and a caption

The page (web/page/loader.js ``loadPublished``) reads the manifest, then loads the two files through
the loader a job's page uses; only where the bytes come from differs.
"""
from __future__ import annotations

import html
import shutil
import tempfile
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field

from illumgrid.worker.formats.encodings import encode_volume, volume_headers
from illumgrid.worker.files import gzipped
from illumgrid.worker.volume import Volume

MANIFEST = "manifest.json"
GRID = "grid.exr"
# What of web/ the viewer's page loads: not the start page, the widget's module or the sources.
_PAGE_GLOBS = ("*.css", "*.ico", "**/*.js", "**/*.wasm")
_NOT_PAGE = {"start.js", "start.css", "widget.js"}


class PublishError(ValueError):
    """A bake that cannot be published as asked (a file missing, a volume that is not the grid's)."""


class PublishedCamera(BaseModel):
    """The first camera, as the viewer's orbit about the box's centre."""

    azimuth_deg: float = Field(0.0, description="about the scene's up axis, from the box's open front")
    elevation_deg: float | None = Field(None, ge=-85, le=85, description="above the horizontal; null: the page's")
    zoom: float = Field(1.0, gt=0, description="the page's default distance divided by this")


class PublishedView(BaseModel):
    """What the page shows first; a null field leaves the page's own choice."""

    isovalue: float | None = Field(None, allow_inf_nan=False, description="volume value units")
    mode: Literal["hybrid", "grid", "local"] | None = None
    camera: PublishedCamera | None = None


class PublishedFile(BaseModel):
    file: str = Field(description="path relative to the manifest")
    bytes: int = Field(ge=0, description="its size as stored")


class PublishedVolume(PublishedFile):
    headers: dict[str, str] = Field(description="the x-volume-* headers GET /jobs/{id}/volume sends with "
                                                "this encoding (worker/formats/encodings.py volume_headers)")


class Manifest(BaseModel):
    """The contract between a published folder and its page (web/page/loader.js loadPublished)."""

    format: Literal["illumgrid-published"] = "illumgrid-published"
    version: Literal[1] = 1
    title: str = ""
    caption: str = ""
    grid: PublishedFile
    volume: PublishedVolume
    view: PublishedView = PublishedView()


def encoded_volume(volume: Volume, folder: Path) -> tuple[Path, dict[str, str]]:
    """The volume as the page downloads it from the service (``encoding=auto``), gzipped.

    Returns
    -------
    (path, headers)
        ``folder/volume.<u8|u16>.npy.gz`` and its ``x-volume-*`` headers.
    """
    with tempfile.TemporaryDirectory(prefix="illumgrid-publish-") as tmp:
        npy = Path(tmp) / "volume.npy"
        np.save(npy, volume.values)  # the normalised float32 volume, as the service stores it
        enc = encode_volume(npy, Path(tmp), "auto")
        out = folder / f"volume.{enc.encoding}.npy.gz"
        out.unlink(missing_ok=True)
        gzipped(enc.path, out)
    return out, volume_headers(volume.values.shape, volume.spacing, volume.origin, enc)


def fetch_job(client, job_id: str, folder: Path) -> tuple[Path, Path, dict[str, str]]:
    """A finished job's grid and compact volume from a server, as its viewer gets them.

    Parameters
    ----------
    client : httpx.Client of the server (cli/client.py ``connect``)

    Returns
    -------
    (grid path, volume path (gzip), the volume's x-volume-* headers)
    """
    from illumgrid.cli.client import job_status

    job = job_status(client, job_id)
    if job["state"] != "done":
        raise PublishError(f"job {job_id} is {job['state']}; publish it once it is done")
    grid = folder / GRID
    with client.stream("GET", f"/jobs/{job_id}/grid.exr") as r:
        r.raise_for_status()
        with open(grid, "wb") as f:
            for chunk in r.iter_bytes(1 << 20):
                f.write(chunk)
    with client.stream("GET", f"/jobs/{job_id}/volume", params={"encoding": "auto"},
                       headers={"accept-encoding": "gzip"}) as r:
        r.raise_for_status()
        headers = {k: v for k, v in r.headers.items() if k.startswith("x-volume-")}
        zipped = r.headers.get("content-encoding") == "gzip"
        raw = folder / "volume.npy.part"
        with open(raw, "wb") as f:
            for chunk in (r.iter_raw if zipped else r.iter_bytes)(1 << 20):
                f.write(chunk)
    volume = folder / f"volume.{headers['x-volume-encoding']}.npy.gz"
    if zipped:
        raw.replace(volume)
    else:
        gzipped(raw, volume)
        raw.unlink()
    return grid, volume, headers


def check_volume_matches(grid: Path, volume: Volume) -> None:
    """Raise PublishError unless `volume` is the one `grid` was baked from (its dims)."""
    from illumgrid.worker.gridfile import GridFileError, read_grid

    try:
        baked = read_grid(grid)
    except (GridFileError, OSError) as e:
        raise PublishError(f"{grid}: {e}") from None
    if tuple(baked.volume_dims) != tuple(volume.shape_xyz):
        raise PublishError(f"{grid} was baked from a {'x'.join(map(str, baked.volume_dims))} volume, "
                           f"the volume given is {'x'.join(map(str, volume.shape_xyz))} (x, y, z)")


def prepare_folder(out: Path) -> None:
    """Make `out`, or empty one a previous publish wrote; refuse any other folder with files."""
    if out.exists() and not out.is_dir():
        raise PublishError(f"{out} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not (out / MANIFEST).is_file():
            raise PublishError(f"{out} holds files and is no published folder (no {MANIFEST}); "
                               "give a new or empty folder")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def write_page(out: Path, web: Path, title: str = "") -> None:
    """The viewer's page into `out`: index.html with relative links naming the manifest, and web/."""
    for pattern in _PAGE_GLOBS:
        for src in web.glob(pattern):
            if src.name in _NOT_PAGE:
                continue
            dst = out / "web" / src.relative_to(web)
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
    page = (web / "index.html").read_text().replace('"/web/', '"web/')
    page = page.replace('<meta charset="utf-8">',
                        f'<meta charset="utf-8">\n  <meta name="illumgrid-manifest" content="{MANIFEST}">'
                        '\n  <link rel="icon" href="data:,">', 1)  # a static host has no /favicon.ico
    if title:  # for link previews; the page sets it again from the manifest
        page = page.replace("<title>illumgrid viewer</title>", f"<title>{html.escape(title)}</title>", 1)
    (out / "index.html").write_text(page)


def publish(out: Path, grid: Path, volume_gz: Path, headers: dict[str, str], web: Path,
            view: PublishedView = PublishedView(), title: str = "", caption: str = "") -> Manifest:
    """Write the published folder `out` around a grid file and a gzipped compact volume.

    `grid` and `volume_gz` are moved into `out` when they lie in it already, else copied.

    Returns
    -------
    Manifest
        as written to ``out/manifest.json``.
    """
    write_page(out, web, title)
    placed = []
    for src, name in ((grid, GRID), (volume_gz, volume_gz.name)):
        dst = out / name
        if src.resolve() != dst.resolve():
            shutil.copyfile(src, dst)
        placed.append(dst)
    manifest = Manifest(title=title, caption=caption, view=view,
                        grid=PublishedFile(file=GRID, bytes=placed[0].stat().st_size),
                        volume=PublishedVolume(file=placed[1].name, bytes=placed[1].stat().st_size,
                                               headers=headers))
    (out / MANIFEST).write_text(manifest.model_dump_json(indent=2))
    return manifest


def folder_bytes(folder: Path) -> int:
    """The bytes of every file under `folder`."""
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
