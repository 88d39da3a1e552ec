"""Movies of a sweep and an orbit, drawn by the viewer's own page in headless Chromium.

`render_movie` publishes nothing new: it serves a published folder (cli/publish.py) from a
loopback port, opens its page at the movie's size with the panel hidden, and for every frame
sets the isovalue and the camera through the page's hook (``window.illumgrid``), waits for the
frame (one whole light set, or the converged view) and takes the canvas. The frames are encoded
with PyAV (libav's H.264 for .mp4, VP9 for .webm; docs/sharing.md).
"""
from __future__ import annotations

import functools
import io
import math
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from fractions import Fraction
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

CODECS = {".mp4": "libx264", ".webm": "libvpx-vp9"}
"""The encoder of each movie file type."""
_OPTIONS = {"libx264": {"crf": "18", "preset": "medium"},
            "libvpx-vp9": {"crf": "31", "b": "0", "deadline": "good", "cpu-used": "4", "row-mt": "1"}}
# The page with its canvas filling the window: the movie's frames are the canvas alone.
MOVIE_STYLE = "#panel { display: none !important; } #stage { min-height: 100vh; }"
WAITS = ("drawn", "settled", "converged")
"""How long a frame waits: its first drawing, one whole light set, or the converged view."""
PAGE_TIMEOUT_MS = 180_000


class MovieError(ValueError):
    """A movie that cannot be made as asked."""


@dataclass(frozen=True)
class FrameView:
    """One frame's isovalue (volume value units) and camera azimuth (degrees, None: the page's)."""

    isovalue: float
    azimuth_deg: float | None


def parse_sweep(text: str) -> tuple[float, float]:
    """``"LO:HI"`` -> (lo, hi), value units; either order."""
    try:
        lo, hi = (float(t) for t in text.split(":"))
    except ValueError:
        raise MovieError(f"--sweep wants LO:HI (two isovalues), got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise MovieError(f"--sweep wants finite isovalues, got {text!r}")
    return lo, hi


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` -> (width, height) pixels, even (as H.264 and VP9 in 4:2:0 want them)."""
    try:
        w, h = (int(t) for t in text.lower().split("x"))
    except ValueError:
        raise MovieError(f"--size wants WIDTHxHEIGHT in pixels, e.g. 640x480, got {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096) or w % 2 or h % 2:
        raise MovieError(f"--size wants even widths and heights from 16 to 4096, got {w}x{h}")
    return w, h


def frame_views(frames: int, sweep: tuple[float, float] | None, isovalue: float | None,
                orbit_deg: float | None, azimuth0_deg: float = 0.0) -> list[FrameView]:
    """The movie's frames: the isovalue from ``sweep[0]`` to ``sweep[1]`` (first and last frame
    on them), and the camera ``orbit_deg`` about the up axis from ``azimuth0_deg`` (the last
    frame one step short of the whole orbit, so that a 360 degree orbit loops).

    Parameters
    ----------
    frames : how many (fps * seconds)
    sweep : (lo, hi) isovalues, or None to stay at `isovalue`
    isovalue : the isovalue without a sweep
    orbit_deg : degrees, or None for a still camera
    """
    if frames < 1:
        raise MovieError(f"a movie of {frames} frames: give more --seconds or --fps")
    if sweep is None and isovalue is None:
        raise MovieError("give --sweep LO:HI, or --iso with --orbit")
    t = np.linspace(0.0, 1.0, frames) if frames > 1 else np.zeros(1)
    iso = np.full(frames, isovalue) if sweep is None else sweep[0] + (sweep[1] - sweep[0]) * t
    azimuth = [None] * frames if orbit_deg is None else azimuth0_deg + orbit_deg * np.arange(frames) / frames
    return [FrameView(float(c), None if a is None else float(a)) for c, a in zip(iso, azimuth)]


class _QuietHandler(SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@contextmanager
def serve_folder(folder: Path) -> Iterator[str]:
    """A read-only static server of `folder` on a loopback port, in a thread; yields its URL."""
    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_QuietHandler, directory=str(folder)))
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, name="illumgrid-movie-files", daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_port}/"
    finally:
        server.shutdown()
        server.server_close()


def chromium_path() -> str | None:
    """Debian's Chromium where installed (bin/setup puts it there), else playwright's own."""
    from illumgrid.browser import CHROMIUM

    return str(CHROMIUM) if CHROMIUM.exists() else None


def _png_rgb(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


_SET_FRAME = """async ([iso, azimuth, wait]) => {
  const g = window.illumgrid;
  if (azimuth !== null) g.setCamera({ azimuth });  // not awaited: the isovalue's wait covers the new view
  await g.setIsovalue(iso, { until: wait === 'drawn' ? 'drawn' : 'settled' });
  if (wait === 'converged') await g.converged();
}"""


@contextmanager
def movie_page(url: str, size: tuple[int, int]):
    """The page at `url` in headless Chromium, its canvas `size` pixels, ready to draw (its hook
    loaded); raises MovieError when the page says it could not load."""
    from playwright.sync_api import Error as PlaywrightError
    from playwright.sync_api import sync_playwright

    from illumgrid.browser import CHROMIUM_ARGS

    with sync_playwright() as p:
        try:
            browser = p.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
        except PlaywrightError as e:
            raise MovieError(f"headless Chromium does not start: {str(e).splitlines()[0]}") from None
        try:
            page = browser.new_page(viewport={"width": size[0], "height": size[1]}, device_scale_factor=1)
            page.goto(url)
            page.add_style_tag(content=MOVIE_STYLE)
            page.wait_for_function("document.body.dataset.ready === '1' || document.body.dataset.state === 'error'",
                                   timeout=PAGE_TIMEOUT_MS)
            if page.evaluate("document.body.dataset.state") == "error":
                raise MovieError(f"the viewer did not load: {page.inner_text('#status').strip()}")
            yield page
        finally:
            browser.close()


def page_frame(page, view: FrameView, wait: str = "converged") -> np.ndarray:
    """The canvas as (h, w, 3) uint8 once `view` is drawn (`wait`: one of WAITS).

    The canvas fills the page (MOVIE_STYLE), so the frame is the page's picture: taken whole, with
    no wait for the element to hold still, which a page drawing a frame a second never passes.
    """
    azimuth = None if view.azimuth_deg is None else math.radians(view.azimuth_deg)
    page.evaluate(_SET_FRAME, [view.isovalue, azimuth, wait])
    return _png_rgb(page.screenshot(timeout=PAGE_TIMEOUT_MS))


def encode_movie(frames: Iterable[np.ndarray], out: Path, fps: int) -> int:
    """Encode RGB frames ((h, w, 3) uint8, all one size) into `out` (.mp4: H.264, .webm: VP9).

    Returns
    -------
    int
        the frames written.
    """
    import av

    codec = CODECS[out.suffix.lower()]
    n = 0
    with av.open(str(out), "w") as container:
        stream = None
        for rgb in frames:
            if stream is None:
                stream = container.add_stream(codec, rate=fps, options=_OPTIONS[codec])
                stream.height, stream.width = rgb.shape[:2]
                stream.pix_fmt = "yuv420p"
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
            frame.pts, frame.time_base = n, Fraction(1, fps)
            container.mux(stream.encode(frame))
            n += 1
        if stream is not None:
            container.mux(stream.encode(None))
    return n


def render_movie(url: str, views: list[FrameView], out: Path, fps: int, size: tuple[int, int],
                 wait: str = "converged", progress: Callable[[int], None] | None = None) -> int:
    """Draw `views` on the page at `url` and encode them into `out`; returns the frames written."""
    if out.suffix.lower() not in CODECS:
        raise MovieError(f"{out.name}: movies are written as .mp4 (H.264) or .webm (VP9)")
    from playwright.sync_api import Error as PlaywrightError

    with movie_page(url, size) as page:
        def frames():
            for k, view in enumerate(views):
                try:
                    rgb = page_frame(page, view, wait)
                except PlaywrightError as e:
                    raise MovieError(f"frame {k + 1} (isovalue {view.isovalue:g}) was not drawn: "
                                     f"{str(e).splitlines()[0]}") from None
                if rgb.shape[:2] != (size[1], size[0]):
                    raise MovieError(f"the canvas is {rgb.shape[1]}x{rgb.shape[0]}, not the asked {size[0]}x{size[1]}")
                yield rgb
                if progress:
                    progress(k + 1)

        return encode_movie(frames(), out, fps)
