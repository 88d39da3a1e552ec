"""The viewer's pinhole camera: its default orbit view of a scene, primary rays and projection.

Mirrors web/draw/camera.js `OrbitCamera` (40 degree vertical field of view, an orbit about the centre
of the walls' box starting at the box's open front, azimuth 0, elevation 0.12 rad, at 0.95 times
the distance that fits the box's bounding sphere) and web/gl/math.js's `lookAt` / `perspective`
pair. All positions are world xyz; image coordinates are pixels, x to the right, y down, row 0 at
the top, pixel (i, j) covering [i, i + 1] x [j, j + 1].

The page averages `frames` frames per resting view, frame k shifted by a Halton (2, 3) sub-pixel
jitter (none for frame 0): `frame_offsets` gives the points of each pixel those frames sample.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FOVY_RAD = np.deg2rad(40.0)
ELEVATION_RAD = 0.12
DISTANCE_FILL = 0.95  # the eye's distance, as a fraction of the one that fits the bounding sphere


class CameraError(ValueError):
    """A camera that cannot be built (a degenerate box, an eye on its target, a bad image size)."""


def _unit(v: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(length > 0, length, 1)


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole at `eye` looking at `target`, world xyz; `up` need not be orthogonal to the view.

    Attributes
    ----------
    eye, target, up : ndarray, float64, shape (3,)
        World xyz.
    fovy : float
        Vertical field of view, radians; the horizontal one follows from the image's aspect.
    """

    eye: np.ndarray
    target: np.ndarray
    up: np.ndarray
    fovy: float = float(FOVY_RAD)

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The view's (x, y, z) axes as `lookAt` builds them: x right, y up, z toward the eye."""
        z = _unit(np.asarray(self.eye, np.float64) - self.target)
        x = _unit(np.cross(self.up, z))
        if not np.any(x):
            raise CameraError("the camera's up axis is parallel to its view direction")
        return x, np.cross(z, x), z

    def rays(self, width: int, height: int, offsets: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """Primary rays through points of every pixel.

        Parameters
        ----------
        width, height : int
            Image size, pixels.
        offsets : ndarray, shape (k, 2), optional
            Points of each pixel to shoot through, in pixels from its top-left corner (x right,
            y down); default: the pixel centre, ``[[0.5, 0.5]]``.

        Returns
        -------
        origins, directions : ndarray, float32, shape (height, width, k, 3)
            The eye and unit directions, world xyz.
        """
        if width < 1 or height < 1:
            raise CameraError(f"image size must be positive, got {width} x {height}")
        offsets = np.array([[0.5, 0.5]]) if offsets is None else np.asarray(offsets, np.float64).reshape(-1, 2)
        px = np.arange(width)[None, :, None] + offsets[None, None, :, 0]
        py = np.arange(height)[:, None, None] + offsets[None, None, :, 1]
        tan = np.tan(self.fovy / 2)
        sx = (2 * px / width - 1) * tan * (width / height)
        sy = (1 - 2 * py / height) * tan
        x, y, z = self.basis()
        d = sx[..., None] * x + sy[..., None] * y - z
        d = _unit(d)
        origins = np.broadcast_to(np.asarray(self.eye, np.float32), d.shape)
        return np.ascontiguousarray(origins), d.astype(np.float32)

    def project(self, points: np.ndarray, width: int, height: int) -> np.ndarray:
        """Image positions (n, 2) in pixels (x right, y down) of world points (n, 3), as the
        page's `illumgrid.project` gives them in CSS pixels of a `width` x `height` canvas."""
        x, y, z = self.basis()
        rel = np.asarray(points, np.float64).reshape(-1, 3) - self.eye
        depth = -(rel @ z)
        tan = np.tan(self.fovy / 2)
        ndc_x = (rel @ x) / (depth * tan * (width / height))
        ndc_y = (rel @ y) / (depth * tan)
        return np.stack([(ndc_x * 0.5 + 0.5) * width, (0.5 - ndc_y * 0.5) * height], axis=1)


def orbit_camera(box_lo, box_hi, up, forward, *, azimuth: float = 0.0,
                 elevation: float = ELEVATION_RAD, distance: float | None = None) -> PinholeCamera:
    """The page's `OrbitCamera` about the centre of a box, as `illumgrid.setCamera` sets it.

    Parameters
    ----------
    box_lo, box_hi : array_like, shape (3,)
        The box the page orbits (the walls' bounds), world xyz.
    up, forward : array_like, shape (3,)
        The scene's up axis and depth axis (`Scene.up`, `Scene.forward`), unit.
    azimuth, elevation : float
        Radians; azimuth 0 looks along +forward, elevation lifts the eye along +up.
    distance : float, optional
        Eye to centre, world units; default the page's: 0.95 of the distance at which the box's
        bounding sphere fills the vertical field of view.

    Returns
    -------
    PinholeCamera
    """
    lo, hi = np.asarray(box_lo, np.float64), np.asarray(box_hi, np.float64)
    up, forward = np.asarray(up, np.float64), np.asarray(forward, np.float64)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    if radius <= 0:
        raise CameraError(f"the box {box_lo} .. {box_hi} is empty")
    if distance is None:
        distance = radius / np.sin(FOVY_RAD / 2) * DISTANCE_FILL
    right = np.cross(forward, up)
    ce = np.cos(elevation)
    direction = _unit(-forward * ce * np.cos(azimuth) + right * ce * np.sin(azimuth) + up * np.sin(elevation))
    target = (lo + hi) / 2
    view_right = _unit(np.cross(-direction, up))
    view_up = np.cross(view_right, -direction)
    return PinholeCamera(eye=target + direction * distance, target=target, up=view_up)


def default_camera(scene) -> PinholeCamera:
    """The page's default view of a `worker.scene.Scene` with its walls drawn."""
    return orbit_camera(scene.box_lo, scene.box_hi, scene.up, scene.forward)


def _radical_inverse(i: int, base: int) -> float:
    f, r = 1.0, 0.0
    while i > 0:
        f /= base
        r += f * (i % base)
        i //= base
    return r


def frame_offsets(frames: int) -> np.ndarray:
    """The points of a pixel (k, 2), pixels from its top-left corner (x right, y down), that
    the page's running mean of `frames` frames samples: the centre, then the centre moved
    against frame k's Halton jitter (the page shifts the image by it, y up in GL's window)."""
    jitter = np.array([[0.0, 0.0]] + [[_radical_inverse(k, 2) - 0.5, _radical_inverse(k, 3) - 0.5]
                                      for k in range(1, int(frames))])
    return np.stack([0.5 - jitter[:, 0], 0.5 + jitter[:, 1]], axis=1)
