"""A CT-like head and neck phantom in Hounsfield units, at clinical size (512 x 512 x 600 samples).

World frame: mm, x left to right, y posterior to anterior, z inferior to superior, centred on the
field of view (358.4 x 358.4 x 480 mm). The patient lies supine on a carbon-fibre table under
the back. Tissues, in HU: air -1000, lung -850, fat -100, CSF 8, white / grey matter 28 / 40,
skin and muscle 40-50, cancellous bone 300-500, cortical bone 1500, teeth 2200. The skull is a
shell of two cortical tables around the diploe, open at its base, with the brain, two ventricles,
the orbits and air sinuses inside; below it a neck with cervical vertebrae (bodies, discs, the
spinal canal), the trachea, and the tops of the shoulders and lungs.

Boundaries are ramps one sample wide (partial volume); Gaussian noise of ``NOISE_HU`` is added and
the result rounded to integers in ``[-1024, 3071]``, the range a 12-bit scanner stores in int16.
The volume is built in z slabs, so memory stays near the output's own plus one slab of
temporaries, and every shape is painted only inside its bounding box.
"""
from __future__ import annotations

import numpy as np

from illumgrid.worker.volume import Volume

EXTENT_MM = (358.4, 358.4, 480.0)  # x, y, z: 512 x 0.7 mm, 512 x 0.7 mm, 600 x 0.8 mm at full size
FULL_SHAPE_XYZ = (512, 512, 600)
NOISE_HU = 15.0
HU_MIN, HU_MAX = -1024, 3071

AIR, LUNG, FAT, CSF, WHITE, GREY, SKIN, MUSCLE = -1000.0, -850.0, -100.0, 8.0, 28.0, 40.0, 40.0, 50.0
CANCELLOUS, DIPLOE, CORTICAL, TEETH, TABLE, DISC, EYE = 300.0, 500.0, 1500.0, 2200.0, 250.0, 90.0, 12.0

HEAD_CENTRE = np.array([0.0, 0.0, 120.0])  # mm
HEAD_AXES = np.array([74.0, 94.0, 100.0])  # mm, skin surface semi-axes
SKULL_BASE_Z = HEAD_CENTRE[2] - 55.0  # the skull shell is open below this height
# Depth below the scalp (mm) where each layer begins, and its value; the last one fills the rest.
SCALP_LAYERS = ((0.0, SKIN), (2.0, FAT), (5.0, MUSCLE), (6.0, CORTICAL), (8.0, DIPLOE), (11.0, CORTICAL),
                (13.0, CSF), (15.0, GREY), (19.0, WHITE))
BODY_LAYERS = ((0.0, SKIN), (2.0, FAT), (8.0, MUSCLE))


def ct_shape_xyz(size: int) -> tuple[int, int, int]:
    """Samples along x, y, z for ``size`` samples along z (the longest axis); 600 gives 512 x 512 x 600."""
    nxy = max(2, int(round(size * FULL_SHAPE_XYZ[0] / FULL_SHAPE_XYZ[2])))
    return nxy, nxy, int(size)


def make_ct(size: int, rng: np.random.Generator) -> Volume:
    """The CT phantom with ``size`` samples along z (600: 512 x 512 x 600 at 0.7 x 0.7 x 0.8 mm).

    Returns
    -------
    Volume
        float32 values, whole numbers of HU within int16 (so they are written as int16 losslessly);
        spacing in mm, origin at the first sample's centre, world xyz.
    """
    nx, ny, nz = ct_shape_xyz(size)
    spacing = np.asarray(EXTENT_MM) / (nx, ny, nz)
    x, y, z = ((np.arange(n) - (n - 1) / 2) * s for n, s in zip((nx, ny, nz), spacing))
    out = np.empty((nz, ny, nx), np.float32)
    slab = max(1, (1 << 22) // (nx * ny))  # about 4 M samples of float32 temporaries per slab
    for k0 in range(0, nz, slab):
        k1 = min(nz, k0 + slab)
        hu = _anatomy(x.astype(np.float32), y.astype(np.float32), z[k0:k1].astype(np.float32), float(spacing.min()))
        noise = rng.standard_normal(hu.shape, dtype=np.float32, out=out[k0:k1])
        noise *= np.float32(NOISE_HU)
        noise += hu
        np.clip(np.rint(noise, out=noise), HU_MIN, HU_MAX, out=noise)
    origin = tuple(float(a[0]) for a in (x, y, z))
    return Volume(values=out, spacing=tuple(float(s) for s in spacing), origin=origin)


# ---------------------------------------------------------------------------------------------
# Shapes: approximate signed distances (mm, negative inside), painted as one-sample ramps
# ---------------------------------------------------------------------------------------------
def _ellipsoid_distance(p: tuple, axes) -> np.ndarray:
    """First-order signed distance to an ellipsoid (broadcast coordinates relative to its centre)."""
    rho = np.sqrt(sum((c / a) ** 2 for c, a in zip(p, axes)))
    grad = np.sqrt(sum((c / a**2) ** 2 for c, a in zip(p, axes)))
    return (rho - 1.0) * rho / np.maximum(grad, 1e-6)


def _layered(depth: np.ndarray, layers, width: float) -> np.ndarray:
    """Values of nested layers by depth (mm below the outer surface), ramped over ``width``."""
    xp, fp = [-width / 2, width / 2], [AIR, layers[0][1]]
    for (d0, v0), (d1, v1) in zip(layers[:-1], layers[1:]):
        xp += [d1 - width / 2, d1 + width / 2]
        fp += [v0, v1]
    return np.interp(depth, xp, fp).astype(np.float32)


def _box(coords, lo, hi) -> slice:
    """Index range of sorted ``coords`` within [lo, hi]."""
    return slice(int(np.searchsorted(coords, lo)), int(np.searchsorted(coords, hi, side="right")))


def _paint(hu, x, y, z, centre, axes, value, width, *, rod: tuple[float, float] | None = None):
    """Set an ellipsoid (or an elliptic cylinder along z from ``rod[0]`` to ``rod[1]`` mm) to ``value``."""
    c, a = np.asarray(centre, np.float32), np.asarray(axes, np.float32)
    if rod is not None:
        sk = _box(z, *rod)
    else:
        sk = _box(z, c[2] - a[2] - width, c[2] + a[2] + width)
    sj, si = _box(y, c[1] - a[1] - width, c[1] + a[1] + width), _box(x, c[0] - a[0] - width, c[0] + a[0] + width)
    if sk.start >= sk.stop or sj.start >= sj.stop or si.start >= si.stop:
        return
    p = (x[None, None, si] - c[0], y[None, sj, None] - c[1])
    if rod is None:
        p += (z[sk, None, None] - c[2],)
    d = _ellipsoid_distance(p, a[: len(p)])
    t = np.clip(0.5 - d / width, 0.0, 1.0)
    view = hu[sk, sj, si]
    view += t * (value - view)


def _anatomy(x, y, z, width):
    """Noise-free HU of the slab ``z`` (nz,) on the full x (nx,), y (ny,) plane, float32 (nz, ny, nx)."""
    hu = np.full((len(z), len(y), len(x)), AIR, np.float32)
    hc, ha = HEAD_CENTRE, HEAD_AXES
    # The body: the head, the neck and the shoulders, joined smoothly, with skin, fat and muscle;
    # computed only within the box of the parts this slab cuts (the smooth joins reach <= k/4 out).
    shoulders = z[0] < -150.0 + 40.0
    half_x, y_lo, y_hi = (190.0, -120.0, 110.0) if shoulders else (ha[0] + 15.0, -ha[1] - 15.0, ha[1] + 15.0)
    sj, si = _box(y, y_lo, y_hi), _box(x, -half_x, half_x)
    zz, yy, xx = z[:, None, None], y[None, sj, None], x[None, None, si]
    near_head, near_neck = z[-1] > hc[2] - ha[2] - 25.0, z[0] < hc[2]  # else that part is out of reach
    head = _ellipsoid_distance((xx - hc[0], yy - hc[1], zz - hc[2]), ha) if near_head else None
    body = head
    if near_neck:
        neck = np.maximum(_ellipsoid_distance((xx, yy + 12.0), (56.0, 60.0)), zz - hc[2])
        body = neck if head is None else _smooth_min(head, neck, 25.0)
    if shoulders:
        torso = np.maximum(_ellipsoid_distance((xx, yy + 5.0), (168.0, 100.0)), zz + 150.0)
        body = _smooth_min(body, torso, 40.0) if z[-1] > -150.0 - 40.0 else np.minimum(body, torso)
    view = hu[:, sj, si]
    inside = body < width
    view[inside] = _layered(-body[inside], BODY_LAYERS, width)
    # The cranium: scalp, two cortical tables around the diploe, CSF and brain, open at the base.
    if z[-1] > SKULL_BASE_Z - 6.0:
        cranium = (zz > SKULL_BASE_Z - 6.0) & (head < -4.0)
        depth = np.broadcast_to(-head, view.shape)[cranium]
        base = np.clip((np.broadcast_to(zz, view.shape)[cranium] - SKULL_BASE_Z) / 6.0 + 1.0, 0.0, 1.0)
        view[cranium] += base * (_layered(depth, SCALP_LAYERS, width) - view[cranium])
    for side in (-1.0, 1.0):
        _paint(hu, x, y, z, hc + (side * 10.0, 0.0, 12.0), (6.0, 30.0, 9.0), CSF, width)  # ventricles
        _paint(hu, x, y, z, hc + (side * 33.0, 72.0, 2.0), (13.0, 13.0, 13.0), EYE, width)  # eyes, in the orbits
        _paint(hu, x, y, z, hc + (side * 24.0, 50.0, -34.0), (13.0, 15.0, 15.0), AIR, width)  # maxillary sinuses
    _paint(hu, x, y, z, hc + (0.0, 72.0, 30.0), (14.0, 4.0, 8.0), AIR, width)  # frontal sinus
    _paint(hu, x, y, z, hc + (0.0, 60.0, -30.0), (7.0, 18.0, 18.0), AIR, width)  # nasal cavity
    _jaw(hu, x, y, z, width)
    _spine(hu, x, y, z, width)
    _paint(hu, x, y, z, (0.0, 22.0, 0.0), (9.0, 8.0), AIR, width, rod=(-np.inf, hc[2] - 75.0))  # trachea
    for side in (-1.0, 1.0):
        _paint(hu, x, y, z, (side * 75.0, 8.0, -250.0), (55.0, 60.0, 90.0), LUNG, width)  # lung apices
        _paint(hu, x, y, z, (side * 80.0, 30.0, -168.0), (70.0, 7.0, 7.0), CORTICAL * 0.7, width)  # clavicles
    hu[:, _box(y, -118.0, -106.0), _box(x, -170.0, 170.0)] = TABLE  # the couch under the back
    return hu


def _smooth_min(a, b, k):
    """Polynomial smooth minimum of two distances over a width ``k`` (mm)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def _jaw(hu, x, y, z, width):
    """The mandible: a U of bone under the maxilla, with a row of teeth on top."""
    top = HEAD_CENTRE[2] - 50.0
    sk = _box(z, top - 22.0, top + 8.0)
    if sk.start >= sk.stop:
        return
    sj, si = _box(y, -10.0, 70.0), _box(x, -55.0, 55.0)
    zz, yy, xx = z[sk, None, None], y[None, sj, None], x[None, None, si]
    r = np.sqrt((xx / 45.0) ** 2 + (yy / 60.0) ** 2)
    arch = (np.abs(r - 1.0) * 50.0 < 5.0) & (yy > 0.0)
    view = hu[sk, sj, si]
    view[np.broadcast_to(arch & (zz < top), view.shape)] = CORTICAL
    view[np.broadcast_to(arch & (zz >= top) & (zz < top + 8.0) & (np.abs(r - 1.0) * 50.0 < 3.5), view.shape)] = TEETH


def _spine(hu, x, y, z, width):
    """Cervical vertebrae down the neck: bodies and discs, a bony arch around the spinal canal."""
    top = HEAD_CENTRE[2] - 70.0
    sk = _box(z, -np.inf, top)
    if sk.start >= sk.stop:
        return
    zz = z[sk, None, None]
    sj, si = _box(y, -60.0, 20.0), _box(x, -30.0, 30.0)
    yy, xx = y[None, sj, None], x[None, None, si]
    body = (xx / 14.0) ** 2 + ((yy + 2.0) / 11.0) ** 2 < 1.0
    canal = np.sqrt(xx**2 + (yy + 26.0) ** 2)
    disc = np.mod(top - zz, 18.0) > 14.0  # 14 mm of bone, 4 mm of disc, repeating
    view = hu[sk, sj, si]
    view[np.broadcast_to(body & ~disc, view.shape)] = CANCELLOUS
    view[np.broadcast_to(body & disc, view.shape)] = DISC
    view[np.broadcast_to((canal < 13.0) & (canal >= 8.0) & ~disc, view.shape)] = CORTICAL * 0.6
    view[np.broadcast_to(canal < 8.0, view.shape)] = CSF
