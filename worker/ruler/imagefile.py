"""Linear images on disk: one OpenEXR file per image, float32, rows top to bottom.

The channels are the `worker.ruler.image.RenderedImage` fields:

- ``R``, ``G``, ``B``: radiance, W/(sr m^2), linear Rec. 709 RGB, times coverage (premultiplied,
  as OpenEXR defines colour beside alpha, and as the page's float target holds it);
- ``A``: coverage, the fraction of a pixel's sample points that see a drawn surface;
- ``stderr.R``, ``stderr.G``, ``stderr.B`` (only for a traced image): the standard error of R, G, B;
- ``light`` (only for a traced image): the fraction of a pixel's points that see the light quad.

One string attribute, ``illumgrid``, holds a JSON object saying what the image is (its source,
isovalue, mode, the page's exposure, ...). Any OpenEXR reader shows the picture; `read_image`
reads it back.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import OpenEXR

from illumgrid.worker.ruler.image import RenderedImage


class ImageFileError(ValueError):
    """An image file that cannot be read or written as asked."""


def write_image(path: str | os.PathLike, image: RenderedImage, info: dict | None = None) -> Path:
    """Write `image` as a float32 OpenEXR file (ZIP compression).

    Parameters
    ----------
    path : path of the .exr to write
    image : RenderedImage
        Its `stderr` is written where it is finite somewhere, its `light` where it is not all 0.
    info : dict, optional
        JSON-serialisable description, stored as the ``illumgrid`` attribute.
    """
    path = Path(path)
    h, w = image.coverage.shape
    f32 = lambda a: np.ascontiguousarray(a, np.float32)
    channels = {c: f32(image.radiance[..., i]) for i, c in enumerate("RGB")}
    channels["A"] = f32(image.coverage)
    if np.isfinite(image.stderr).any():
        channels.update({f"stderr.{c}": f32(np.nan_to_num(image.stderr[..., i])) for i, c in enumerate("RGB")})
    if np.any(image.light):
        channels["light"] = f32(image.light)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              "illumgrid": json.dumps(info or {})}
    try:
        with OpenEXR.File(header, channels) as exr:
            exr.write(str(path))
    except Exception as err:  # the bindings raise RuntimeError for any failed write
        raise ImageFileError(f"could not write {path}: {err}") from err
    return path


def read_image(path: str | os.PathLike) -> tuple[RenderedImage, dict]:
    """Read an image `write_image` wrote, or any RGB(A) OpenEXR file.

    Returns
    -------
    (RenderedImage, info)
        `stderr` is NaN where the file has no ``stderr.*`` channels, `light` 0 without ``light``,
        coverage 1 without ``A``; `info` the ``illumgrid`` attribute ({} without one).

    Raises
    ------
    ImageFileError
        If the file is missing, not OpenEXR, or has no R, G and B channels.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageFileError(f"no such image file: {path}")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            header = dict(exr.header())
            px = {name: np.asarray(c.pixels, np.float32) for name, c in exr.channels().items()}
    except Exception as err:  # the bindings raise RuntimeError for any unreadable file
        raise ImageFileError(f"{path} is not a readable OpenEXR file: {err}") from None
    missing = [c for c in "RGB" if c not in px]
    if missing:
        raise ImageFileError(f"{path} has channels {sorted(px)}, no {', '.join(missing)}")
    shape = px["R"].shape
    rgb = np.stack([px[c] for c in "RGB"], axis=-1)
    stderr = (np.stack([px[f"stderr.{c}"] for c in "RGB"], axis=-1) if all(f"stderr.{c}" in px for c in "RGB")
              else np.full(rgb.shape, np.nan, np.float32))
    try:
        info = json.loads(header.get("illumgrid", "{}"))
    except (TypeError, json.JSONDecodeError):
        info = {}
    return RenderedImage(radiance=rgb, stderr=stderr,
                         coverage=px.get("A", np.ones(shape, np.float32)),
                         light=px.get("light", np.zeros(shape, np.float32))), info
