"""Choose the isovalues to bake (paper section 2.3): adaptive, uniform, mixed or explicit.

Adaptive sampling steps through the value range by ``Delta(c) = delta * (gMin(c) + k2)`` so that
neighbouring level sets lie at most about ``delta`` apart in the domain (world units), where
``gMin(c)`` is the smallest gradient magnitude on ``L_c``. Mixed sampling keeps a fixed count and
spends a share of it as uniform does, the rest as adaptive does.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from illumgrid.worker.volume import Volume
from illumgrid.worker.grid import grid_spec_for

_VALUE_BINS = 2048  # resolution of the gMin(c) table over the data's value range
_GRAD_BINS = 256  # log-spaced |grad f| bins per value bin
_GRAD_DECADES = 5.0  # |grad f| resolved down to 1e-5 of the largest; below counts as flat
_INSIDE = 0.005  # the default range stops this fraction of the data span inside min/max
_K2_FRACTION = 0.05  # default k2: this fraction of the median non-zero |grad f|
_SLAB = 32  # cell slabs along z per pass of the gMin table: bounds memory on big volumes


class IsovalueSettings(BaseModel):
    """How to choose the baked isovalues.

    Attributes
    ----------
    method : {"adaptive", "uniform", "mixed", "explicit"}
    delta : float, optional
        Adaptive: target world distance between neighbouring level sets; None = one
        illumination-grid cell (the caller's ``default_delta``).
    k2 : float, optional
        Adaptive softening, in value units per world unit (like a gradient); None =
        5 % of the median non-zero ``|grad f|`` of the volume.
    min_count, max_count : int
        Adaptive: bounds on the number of isovalues (delta is raised or lowered to meet them).
    range : (float, float), optional
        Value range (lo, hi) to sample; default the data's, 0.5 % of its span inside min and
        max (for integer data, the midpoints of its first and last gaps between values).
    count : int
        Uniform and mixed: number of isovalues over the range, ends included.
    mix : float
        Mixed: the share of the isovalues placed by the gradient, 0 (uniform) to 1 (all where
        ``gMin(c) + k2`` is small). The isovalues sit at equal steps of the cumulative density
        ``(1 - mix) / (hi - lo) + mix * w(c) / integral(w)``, ``w(c) = 1 / (gMin(c) + k2)``
        (zero where no level set exists): the adaptive loop's density, at a fixed count.
    values : list of float, optional
        Explicit: the isovalues themselves.
    gmin_percentile : float
        Adaptive: the percentile of ``|grad f|`` over the cells crossing ``L_c`` taken as
        ``gMin(c)``; a low percentile rather than the minimum so one bad voxel cannot stall it.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    # Uniform 24 by default: adaptive sampling measured no better at equal count
    # (docs/accuracy.md), and a fixed count bounds the bake's time.
    method: Literal["adaptive", "uniform", "mixed", "explicit"] = "uniform"
    delta: float | None = Field(default=None, gt=0)
    k2: float | None = Field(default=None, ge=0)
    min_count: int = Field(default=8, ge=1)
    max_count: int = Field(default=48, ge=1)
    range: tuple[float, float] | None = None
    count: int = Field(default=24, ge=1)
    mix: float = Field(default=0.5, ge=0, le=1)
    values: list[float] | None = None
    gmin_percentile: float = Field(default=1.0, ge=0, le=100)

    @property
    def reads_gradients(self) -> bool:
        """Whether the choice needs the whole volume's gradients, not only its values' summary."""
        return self.method in ("adaptive", "mixed")

    @model_validator(mode="after")
    def _consistent(self):
        if self.max_count < self.min_count:
            raise ValueError(f"max_count {self.max_count} < min_count {self.min_count}")
        if self.range is not None and not (self.range[0] <= self.range[1]):
            raise ValueError(f"range lo {self.range[0]} > hi {self.range[1]}")
        if self.method == "explicit" and not self.values:
            raise ValueError("method 'explicit' needs a non-empty 'values' list")
        return self


@dataclass(frozen=True, eq=False)
class IsovalueChoice:
    """The chosen isovalues (ascending, value units), the method and a report of why."""

    isovalues: np.ndarray
    method: str
    report: dict = field(default_factory=dict)


def choose_isovalues(volume: Volume, settings: IsovalueSettings, default_delta: float | None = None) -> IsovalueChoice:
    """Choose the isovalues to bake.

    Parameters
    ----------
    volume : Volume
    settings : IsovalueSettings
    default_delta : float, optional
        World distance used when ``settings.delta`` is None: one illumination-grid cell. If
        also None, the cell of the default 64-point grid (``worker.grid.grid_spec_for``).

    Returns
    -------
    IsovalueChoice
        ``isovalues`` float64 ascending, possibly empty (constant volume, range outside the
        data); ``report`` says what was chosen and why (``reason``, ``range``, ``delta``...).

    Notes
    -----
    ``gMin(c)`` is estimated robustly, once per volume: ``|grad f|`` per voxel (central
    differences at world spacing), averaged over the 8 corners of each marching-cubes cell; a
    cell lies on ``L_c`` when ``c`` is between its corners' min and max. Per value bin (2048
    over the data range) ``gMin`` is the ``gmin_percentile`` (default 1 %) of the gradients of
    the cells on it, so a few bad voxels cannot stall the loop; each step takes the smallest
    ``gMin`` over the values it crosses (``[c, c + Delta]``), not only at ``c``.

    Integer-valued data (adaptive and uniform) gets isovalues only at midpoints between
    consecutive distinct values, so never more level sets than distinct values in range.
    If the loop gives more than ``max_count`` (fewer than ``min_count``) isovalues, delta is
    scaled and the loop rerun, then the result thinned (or the widest value gaps split).
    """
    finite = volume.values[np.isfinite(volume.values)]
    if finite.size == 0 or finite.min() == finite.max():
        return IsovalueChoice(np.zeros(0), settings.method, {"reason": "volume is constant or has no finite value", "count": 0})
    vmin, vmax = float(finite.min()), float(finite.max())

    if settings.method == "explicit":
        given = np.unique(np.asarray(settings.values, dtype=np.float64))
        keep = (given > vmin) & (given < vmax)
        report = {"count": int(keep.sum()), "data_range": [vmin, vmax], "dropped_outside_data": given[~keep].tolist(),
                  "reason": "explicit values strictly inside the data range"}
        return IsovalueChoice(given[keep], "explicit", report)

    gaps = _integer_gaps(finite)
    lo, hi = _sampling_range(vmin, vmax, gaps, settings.range)
    report: dict = {"data_range": [vmin, vmax], "range": [lo, hi], "integer_data": gaps is not None}
    if gaps is not None:
        gaps = gaps[(gaps >= lo) & (gaps <= hi)]
        report["distinct_gaps_in_range"] = int(gaps.size)
    if lo > hi or (gaps is not None and gaps.size == 0):
        report.update(count=0, reason="range holds no level set of the data")
        return IsovalueChoice(np.zeros(0), settings.method, report)

    if settings.method == "uniform":
        c = np.linspace(lo, hi, settings.count) if lo < hi else np.array([lo])
        c = _snap_to_gaps(c, gaps)
        report.update(count=int(c.size), reason=f"{settings.count} evenly spaced over the range"
                      + (", snapped to gaps between integer values" if gaps is not None else ""))
        return IsovalueChoice(c, "uniform", report)

    if settings.method == "mixed":
        c = _mixed(volume, settings, lo, hi, vmin, vmax, gaps, report)
        return IsovalueChoice(c, "mixed", report)

    c = _adaptive(volume, settings, default_delta, lo, hi, vmin, vmax, gaps, report)
    return IsovalueChoice(c, "adaptive", report)


def _integer_gaps(finite: np.ndarray) -> np.ndarray | None:
    """Midpoints between consecutive distinct values of integer-valued data, else None."""
    if not np.all(finite == np.round(finite)):
        return None
    vmin = float(finite.min())
    span = float(finite.max()) - vmin
    if span < 1 << 22:  # a bincount is far cheaper than np.unique on millions of voxels
        distinct = np.flatnonzero(np.bincount((finite - vmin).astype(np.int64))) + vmin
    else:
        distinct = np.unique(finite).astype(np.float64)
    return 0.5 * (distinct[1:] + distinct[:-1])


def _sampling_range(vmin, vmax, gaps, requested) -> tuple[float, float]:
    if gaps is not None:
        lo, hi = float(gaps[0]), float(gaps[-1])
    else:
        inset = _INSIDE * (vmax - vmin)
        lo, hi = vmin + inset, vmax - inset
    if requested is not None:
        lo, hi = max(lo, requested[0]), min(hi, requested[1])
    return lo, hi


def _snap_to_gaps(c: np.ndarray, gaps: np.ndarray | None) -> np.ndarray:
    """Move each isovalue to the nearest gap between integer values, dropping repeats."""
    if gaps is None:
        return np.unique(c)
    if gaps.size == 1:
        return gaps.copy()
    pos = np.clip(np.searchsorted(gaps, c), 1, gaps.size - 1)
    left_closer = c - gaps[pos - 1] <= gaps[pos] - c
    return np.unique(np.where(left_closer, gaps[pos - 1], gaps[pos]))


def gradient_magnitude(volume: Volume) -> np.ndarray:
    """``|grad f|`` per voxel by central differences, value units per world unit, (D, H, W) float32."""
    spacing_kji = volume.spacing[::-1]
    g2 = np.zeros(volume.values.shape, np.float32)
    for axis, n in enumerate(volume.values.shape):
        if n > 1:  # a one-voxel axis has no slope along it
            g2 += np.gradient(volume.values, spacing_kji[axis], axis=axis) ** 2
    return np.sqrt(g2)


def _gmin_table(volume: Volume, vmin: float, vmax: float, percentile: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust ``gMin`` per value bin: a low percentile of ``|grad f|`` over the cells crossing it.

    A marching-cubes cell (2x2x2 voxels) holds part of ``L_c`` when ``c`` lies between its
    corners' min and max; its gradient is the mean of its corners'. Each cell adds its gradient
    bin to every value bin its [min, max] spans (a difference array, so O(cells)), giving per
    value bin a histogram of |grad f| on the level sets through it; the percentile is read off
    its cumulative sum. Cheap to look up for any ``c`` afterwards.

    Returns
    -------
    edges : ndarray (B + 1,)
        Value-bin edges, value units.
    gmin : ndarray (B,)
        ``gMin`` per value bin (lower edge of the percentile's gradient bin, so never
        overestimated by more than the bin); inf where no cell crosses the bin.
    g_typical : ndarray ()
        Median non-zero voxel ``|grad f|``.
    """
    g = gradient_magnitude(volume)
    finite_g = g[np.isfinite(g) & (g > 0)]
    g_typical = np.median(finite_g) if finite_g.size else np.float32(0.0)
    g_top = float(finite_g.max()) if finite_g.size else 1.0
    g_edges = np.concatenate([[0.0], np.geomspace(g_top * 10**-_GRAD_DECADES, g_top, _GRAD_BINS)])
    v_edges = np.linspace(vmin, vmax, _VALUE_BINS + 1)
    v_scale = _VALUE_BINS / (vmax - vmin)

    hist = np.zeros((_VALUE_BINS + 1) * _GRAD_BINS, np.int64)
    f = volume.values
    last_cell = max(f.shape[0] - 1, 1)
    for k0 in range(0, last_cell, _SLAB):
        k1 = min(k0 + _SLAB, f.shape[0] - 1)
        corners_f = _cell_corners(f[k0 : k1 + 1])
        corners_g = _cell_corners(g[k0 : k1 + 1])
        cmin = np.minimum.reduce(corners_f).ravel()
        cmax = np.maximum.reduce(corners_f).ravel()
        cg = (np.add.reduce(corners_g) / len(corners_g)).ravel()
        ok = np.isfinite(cmin) & np.isfinite(cmax) & np.isfinite(cg)
        b_lo = np.clip(((cmin[ok] - vmin) * v_scale).astype(np.int64), 0, _VALUE_BINS - 1)
        b_hi = np.clip(((cmax[ok] - vmin) * v_scale).astype(np.int64), 0, _VALUE_BINS - 1)
        gb = np.clip(np.searchsorted(g_edges, cg[ok], side="right") - 1, 0, _GRAD_BINS - 1)
        size = hist.size
        hist += np.bincount(b_lo * _GRAD_BINS + gb, minlength=size)
        hist -= np.bincount((b_hi + 1) * _GRAD_BINS + gb, minlength=size)
    counts = np.cumsum(hist.reshape(_VALUE_BINS + 1, _GRAD_BINS)[:-1], axis=0)  # cells per (value, grad) bin
    cum = np.cumsum(counts, axis=1)
    total = cum[:, -1]
    want = np.maximum(np.ceil(total * percentile / 100.0), 1)
    first = np.argmax(cum >= want[:, None], axis=1)
    gmin = np.where(total > 0, g_edges[first], np.inf)
    return v_edges, gmin, g_typical


def _cell_corners(a: np.ndarray) -> list[np.ndarray]:
    """The 8 corner views of the cells of a (d, h, w) block (fewer along a one-voxel axis)."""
    offsets = [(0, 1) if n > 1 else (0,) for n in a.shape]
    stop = [n - len(o) + 1 for n, o in zip(a.shape, offsets)]
    return [a[dk : stop[0] + dk, dj : stop[1] + dj, di : stop[2] + di]
            for dk in offsets[0] for dj in offsets[1] for di in offsets[2]]


def _k2(settings, g_typical, report) -> float:
    if settings.k2 is not None:
        report["k2_source"] = "settings"
        return float(settings.k2)
    report["k2_source"] = f"{_K2_FRACTION:g} x median non-zero |grad f| ({float(g_typical):.4g})"
    return _K2_FRACTION * float(g_typical)


def _mixed(volume, settings, lo, hi, vmin, vmax, gaps, report) -> np.ndarray:
    """``count`` isovalues at equal steps of the mixed cumulative density (``IsovalueSettings.mix``)."""
    n = settings.count
    if lo >= hi or n == 1:
        report.update(count=1, reason="one isovalue: the range holds one value or one was asked")
        return _snap_to_gaps(np.array([lo]), gaps)
    edges, gmin, g_typical = _gmin_table(volume, vmin, vmax, settings.gmin_percentile)
    k2 = _k2(settings, g_typical, report)
    if k2 <= 0:
        k2 = float(np.min(gmin[np.isfinite(gmin) & (gmin > 0)], initial=1.0))
        report["k2_source"] += "; zero, replaced by the smallest non-zero gMin"
    # Density per value bin, clipped to [lo, hi]: uniform share plus gradient share.
    left, right = np.clip(edges[:-1], lo, hi), np.clip(edges[1:], lo, hi)
    width = right - left
    w = np.where(np.isfinite(gmin), 1.0 / (np.where(np.isfinite(gmin), gmin, 0.0) + k2), 0.0) * width
    share = settings.mix if w.sum() > 0 else 0.0
    mass = (1.0 - share) * width / (hi - lo) + (share * w / w.sum() if share > 0 else 0.0)
    cdf = np.concatenate([[0.0], np.cumsum(mass)])
    cdf /= cdf[-1]
    knots = np.concatenate([[lo], right])
    c = np.interp(np.linspace(0.0, 1.0, n), cdf, knots)
    c = _snap_to_gaps(np.clip(c, lo, hi), gaps)
    report.update(k2=k2, mix=share, gmin_percentile=settings.gmin_percentile, count=int(c.size),
                  reason=f"{n} at equal steps of a density {1 - share:g} uniform, {share:g} by 1 / (gMin(c) + k2)"
                  + (", snapped to gaps between integer values" if gaps is not None else ""))
    return c


def _adaptive(volume, settings, default_delta, lo, hi, vmin, vmax, gaps, report) -> np.ndarray:
    if settings.delta is not None:
        delta = float(settings.delta)
        report["delta_source"] = "settings"
    elif default_delta is not None:
        delta = float(default_delta)
        report["delta_source"] = "default_delta (one illumination-grid cell)"
    else:
        delta = grid_spec_for(volume).cell
        report["delta_source"] = "one cell of the default 64-point grid"
    edges, gmin, g_typical = _gmin_table(volume, vmin, vmax, settings.gmin_percentile)
    k2 = _k2(settings, g_typical, report)
    if k2 <= 0:  # only when every gradient is zero or k2 = 0 was asked: keep steps positive
        k2 = (vmax - vmin) / (max(volume.values.shape) * delta * 1e3)
        report["k2_source"] += "; zero, replaced by a floor that keeps steps positive"
    report.update(delta_requested=delta, k2=k2, gmin_percentile=settings.gmin_percentile)

    # Integer data: no more isovalues than gaps between its values; fewer than min_count then is fine.
    cap = settings.max_count if gaps is None else min(settings.max_count, gaps.size)
    floor = settings.min_count if gaps is None else min(settings.min_count, gaps.size)
    steps_used = delta
    c = _march(lo, hi, delta, k2, edges, gmin)
    c = _snap_to_gaps(c, gaps)
    why = "adaptive steps Delta(c) = delta * (gMin(c) + k2)"
    for _ in range(6):  # rescale delta to the count bounds; the count scales about as 1 / delta
        if floor <= c.size <= cap:
            break
        target = cap if c.size > cap else floor
        steps_used *= c.size / target if c.size > cap else max(c.size, 1) / target * 0.9
        c = _snap_to_gaps(_march(lo, hi, steps_used, k2, edges, gmin), gaps)
    if steps_used != delta:
        why += f"; delta {'raised' if steps_used > delta else 'lowered'} to {steps_used:.4g} for min_count/max_count"
    if c.size > cap:  # still too many: keep evenly spread ones, ends included
        c = c[np.unique(np.rint(np.linspace(0, c.size - 1, cap)).astype(int))]
        why += f"; thinned to max_count {cap}"
    if c.size < floor:  # still too few: split the widest value gaps
        c = _refine(c, lo, hi, floor, gaps)
        why += f"; refined to min_count {floor}"
    report.update(delta_used=steps_used, count=int(c.size), reason=why,
                  count_capped_by_integer_values=gaps is not None and gaps.size < settings.max_count)
    return c


def _march(lo, hi, delta, k2, edges, gmin) -> np.ndarray:
    """The paper's loop ``c <- c + delta * (gMin + k2)``, gMin taken over [c, c + Delta].

    Taking gMin over the values the step crosses, not only at ``c``, keeps the spacing bound
    where the gradient falls between two level sets. Bins no level set crosses are skipped.
    """
    nb = gmin.size
    scale = nb / (edges[-1] - edges[0])
    max_steps = 4096  # only reached with a tiny delta * k2; the caller rescales
    has_surface = np.isfinite(gmin)
    next_surface = np.full(nb + 1, nb)
    idx = np.flatnonzero(has_surface)
    next_surface[idx] = idx
    next_surface = np.minimum.accumulate(next_surface[::-1])[::-1]

    def bin_of(v):
        return min(max(int((v - edges[0]) * scale), 0), nb - 1)

    out = []
    c = lo
    while c <= hi and len(out) < max_steps:
        b = bin_of(c)
        if not has_surface[b]:
            nxt = next_surface[b]
            if nxt >= nb or edges[nxt] > hi:
                break
            c = max(c, edges[nxt])
            b = nxt
        out.append(c)
        # Largest step s with s <= delta * (min gMin over [c, c + s] + k2): for a step ending in
        # bin j the allowance uses the running minimum of gMin from here to j.
        allowed = delta * (np.minimum.accumulate(gmin[b:]) + k2)
        end = np.minimum(allowed, edges[b + 1 :] - c)
        reaches = end >= edges[b:-1] - c
        step = float(end[reaches].max())
        if step <= 0.0:
            break
        c = c + step
    return np.asarray(out, dtype=np.float64)


def _refine(c: np.ndarray, lo: float, hi: float, want: int, gaps: np.ndarray | None) -> np.ndarray:
    """Add isovalues in the widest value intervals (ends lo and hi included) until ``want``."""
    if gaps is not None:  # integer data: fill from the unused gaps, spread evenly
        unused = np.setdiff1d(gaps, c)
        extra = unused[np.unique(np.rint(np.linspace(0, unused.size - 1, want - c.size)).astype(int))]
        return np.unique(np.concatenate([c, extra]))
    c = np.unique(np.concatenate([c, [lo, hi]])) if lo < hi else np.array([lo])
    while c.size < want:  # at most min_count rounds, each whole-array
        widths = np.diff(c)
        n_new = min(want - c.size, widths.size)
        widest = np.argsort(widths)[::-1][:n_new]
        c = np.unique(np.concatenate([c, c[widest] + 0.5 * widths[widest]]))
    return c
