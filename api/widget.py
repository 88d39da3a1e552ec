"""The notebook widget: the viewer page of web/ in a notebook, its isovalue a synced trait.

The widget's module (web/page/widget.js, an anywidget module loaded by URL) puts the page's own
index.html in a frame served by `illumgrid.webserver` and hands it the grid file and the volume,
which reach the notebook's page as the widget's binary buffers; no second renderer exists.
"""
from __future__ import annotations

import io

import anywidget
import numpy as np
import traitlets

from illumgrid.webserver import web_url


def npy_bytes(values: np.ndarray) -> bytes:
    """The float32 C-order (z, y, x) samples as an .npy file, as ``GET /jobs/{id}/volume`` sends them."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(values, dtype=np.float32))
    return buf.getvalue()


class ViewerWidget(anywidget.AnyWidget):
    """The viewer of one baked volume.

    Traits
    ------
    isovalue : float or None
        The isovalue shown, in the volume's value units; follows the page's slider (and its
        sweep), and setting it moves them. None until the page has chosen its first.
    grid : bytes
        The grid file (OpenEXR).
    volume : bytes
        The volume's samples as .npy, float32 C-order (z, y, x); its placement is the grid file's.
    height : int
        The view's height, CSS pixels.
    """

    _esm = traitlets.Unicode().tag(sync=True)  # the URL of web/page/widget.js
    isovalue = traitlets.Float(None, allow_none=True).tag(sync=True)
    grid = traitlets.Bytes().tag(sync=True)
    volume = traitlets.Bytes().tag(sync=True)
    height = traitlets.Int(480).tag(sync=True)

    def __init__(self, **kwargs):
        super().__init__(_esm=web_url() + "page/widget.js", **kwargs)

    @classmethod
    def of(cls, baked, *, isovalue: float | None = None, height: int = 480) -> "ViewerWidget":
        """The widget of an `illumgrid.IlluminatedVolume`."""
        return cls(grid=baked.file_bytes, volume=npy_bytes(baked.volume.values),
                   isovalue=None if isovalue is None else float(isovalue), height=height)
