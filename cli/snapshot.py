"""The viewer's own linear frame, drawn by its page in headless Chromium, as a `RenderedImage`.

`page_snapshot` sets the isovalue and the lighting through the page's hook (``window.illumgrid``)
with specular highlights off (the traced image has none), waits for the resting view (every light
set averaged; in ``rest`` mode first the at-rest paths, the page's ``?paths=N``, until N passes
per vertex are in and shown) and reads the page's float accumulation target (``readFrame``):
linear radiance times coverage, before exposure and tone curve. The page is any viewer URL: a
published folder served from a loopback port (cli/movie.py) or the service's ``/view/{id}``.
"""
from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from illumgrid.worker.ruler.image import RenderedImage

MODES = ("hybrid", "grid", "rest")
"""The baked hybrid view, the grid alone, and hybrid at rest after N traced paths per vertex."""
STALL_S = 600.0  # no new at-rest pass in this long: the page has stopped tracing


class SnapshotError(ValueError):
    """A frame the page cannot give as asked."""


def page_query(mode: str, paths: int | None, frames: int) -> str:
    """The viewer URL's query for a snapshot: light sets averaged, and at-rest paths for ``rest``."""
    if mode not in MODES:
        raise SnapshotError(f"--mode is one of {', '.join(MODES)}, got {mode!r}")
    if mode == "rest" and not paths:
        raise SnapshotError("rest mode wants --paths N (paths per vertex the page traces at rest)")
    query = f"?frames={frames}"
    return query + (f"&paths={paths}" if mode == "rest" else "")


def page_snapshot(page, isovalue: float, mode: str, paths: int | None = None,
                  progress: Callable[[int, int], None] | None = None, poll_s: float = 1.0
                  ) -> tuple[RenderedImage, dict]:
    """The page's resting frame at `isovalue` in `mode` (one of MODES).

    Parameters
    ----------
    page : playwright Page
        The viewer, loaded with `page_query(mode, paths, frames)` (ready: its hook present).
    isovalue : float
        Volume value units.
    mode : str
    paths : int, optional
        ``rest``: the passes (paths per vertex) to wait for; the page's ``?paths=`` must be as many.
    progress : callable, optional
        ``progress(passes, paths)`` while the at-rest passes come in.

    Returns
    -------
    (RenderedImage, info)
        Radiance W/(sr m^2) times coverage, rows top to bottom, no standard error (NaN) and no
        light fraction (0); info: what the frame is (isovalue, mode, frames averaged, the
        page's exposure, at-rest passes and bounces, seconds waited).
    """
    show(page, isovalue, mode)
    return resting_frame(page, mode, paths, progress, poll_s)


def show(page, isovalue: float, mode: str) -> None:
    """Set the page's isovalue and lighting (one of MODES), specular highlights off."""
    page.evaluate("window.illumgrid.setOptions({ specular: false })")
    page.evaluate("(c) => window.illumgrid.setIsovalue(c)", isovalue)
    page.evaluate("(m) => window.illumgrid.setMode(m)", "hybrid" if mode == "rest" else mode)


def resting_frame(page, mode: str, paths: int | None = None,
                  progress: Callable[[int, int], None] | None = None, poll_s: float = 1.0
                  ) -> tuple[RenderedImage, dict]:
    """The frame of what `show` set, once at rest (for ``rest``: at least `paths` passes shown);
    as `page_snapshot` returns it. Called again on the same page, the at-rest estimate goes on
    from where it is (up to the page's ``?paths=``)."""
    t0 = time.perf_counter()
    rest = None
    if mode == "rest":
        rest = _wait_for_passes(page, int(paths), progress, poll_s)
    page.evaluate("window.illumgrid.converged()")
    f = page.evaluate("window.illumgrid.readFrame()")
    h, w = f["height"], f["width"]
    rgb = np.asarray(f["rgb"], np.float32).reshape(h, w, 3)
    coverage = np.asarray(f["coverage"], np.float32).reshape(h, w)
    image = RenderedImage(radiance=rgb, stderr=np.full(rgb.shape, np.nan, np.float32), coverage=coverage,
                          light=np.zeros((h, w), np.float32))
    state = page.evaluate("window.illumgrid.state()")
    info = dict(source="snapshot", mode=mode, isovalue=float(state["isovalue"]), frames=int(f["frames"]),
                exposure=float(f["exposure"]), mesh_isovalue=state["meshIsovalue"],
                triangles=state["triangles"], seconds=round(time.perf_counter() - t0, 1))
    if rest is not None:
        info.update(paths=rest["shownPasses"], bounces=rest["bounces"], pass_ms=rest["passMs"])
    return image, info


def _wait_for_passes(page, paths: int, progress, poll_s: float) -> dict:
    """Poll the page's at-rest state until `paths` passes are in its shown estimate."""
    last, since = -1, time.perf_counter()
    while True:
        rest = page.evaluate("window.illumgrid.state().rest")
        if rest is None:
            raise SnapshotError("the page traces no paths at rest here (it needs float render targets)")
        if progress:
            progress(min(rest["passes"], paths), paths)
        if rest["shownPasses"] >= paths:
            return rest
        if rest["passes"] != last:
            last, since = rest["passes"], time.perf_counter()
        elif time.perf_counter() - since > STALL_S:
            raise SnapshotError(f"the page's at-rest paths stopped at {last} passes of {paths}")
        time.sleep(poll_s)
