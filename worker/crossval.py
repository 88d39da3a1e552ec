"""The bake's own error estimate: every baked level set is a held-out test of the others.

The hybrid viewer shows at isovalue ``c`` the indirect light of the model built from the baked
level sets around it (today the per-level ambient cubes, ``worker.levelcubes``, blended linearly
in value). Each baked level ``k`` has its own traced samples (points, normals, indirect radiance
and its standard error), so predicting them from the model *without* ``k`` measures the model's
error at ``c_k`` for no extra rays. With Rec. 709 luminance ``Y``, the samples' total radiance
``T`` (emitted + direct + indirect), their indirect part ``I``, its standard error ``s`` and the
prediction ``P``, the error of one prediction is `worker.measure.relative_rms`, the measure of
docs/accuracy.md::

    e^2 = max(0, sum (P - I)^2 - sum s^2) / sum T^2        (equal weights: one sample per cell)

in which the samples' own noise is subtracted; the hybrid viewer traces the direct light live,
so the indirect light's error is all of its error. Three predictions per level:

- ``floor`` (``f``): level k's own model at ``c_k``, what no added level set improves
  (the cubes' spatial resolution and the noise of their fit);
- ``loo``   (``e1``): the model without level k, i.e. bracketed by ``k - 1`` and ``k + 1``,
  a gap of ``2 h`` in value for a bake spaced ``h``;
- ``loo_wide`` (``e2``): the model without ``k - 1 .. k + 1``, bracketed by ``k +- 2`` (``4 h``).

The viewer itself interpolates over a gap of ``h``, so the leave-one-out error overstates its
error in value. For light that varies in value like ``|c - c0|^p`` locally (p = 2: smooth, the
linear interpolation error of a quadratic; p = 1: a kink, as where a surface part appears), the
interpolation error at the middle of a gap ``g`` scales like ``g^p``: the ratio of the two
leave-out errors, ``(e2^2 - f^2) / (e1^2 - f^2) = 4^p``, measures ``p`` on the bake itself
(summed over its levels, clipped to [0.5, 2]; 2 when too few levels). The viewer's error over the
gaps beside level k, at an isovalue uniformly placed in them, is then estimated as::

    est_k^2 = f^2 + (e1^2 - f^2) * (2^-p * S)^2,      S = sqrt(1/30) / (1/4) = 0.730

(``S``: the RMS over the gap of ``t (1 - t)`` over its middle value, for the quadratic; for
p = 2 the value term shrinks by sqrt(30) = 5.5). The two end levels have no neighbour on one
side; they take the value term of the nearest interior level. ``overall`` is the RMS of the
levels' estimates weighted by the span of value each level stands for (half the gap to each
neighbour), as the held-out measure averages over isovalues spread over the range.

The estimate under-states the error where the viewer's error is not in the model but between its
samples: light that changes between baked levels in ways no neighbour shows (a feature that
exists only between two levels), and the direct-light part the viewer traces exactly anyway.
docs/accuracy.md ("The bake's own error estimate") says how far it is trusted.

One entry point predicts a level from the others, `predict_held_out`; it builds the model with
the bake's own builder (`worker.bake.level_cubes`) and looks it up with the viewer's lookup
(`worker.levelcubes.sample_level_cubes`), so the estimate follows any change of the model.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from illumgrid.worker.measure import REC709, luminance, luminance_stderr, relative_rms
from illumgrid.worker.levelcubes import LevelCubes, sample_level_cubes
from illumgrid.worker.bake import level_cubes

SHAPE = math.sqrt(1.0 / 30.0) / 0.25  # RMS over a gap of t(1-t), over its middle value
EXPONENT_RANGE = (0.5, 2.0)


class CrossValidationError(ValueError):
    """Level results and a model that do not belong together (counts, isovalues)."""


@dataclass(frozen=True, eq=False)
class ErrorEstimate:
    """The bake's estimate of the hybrid viewer's error, per baked level and overall.

    Every figure is a relative RMS error of luminance (the measure of docs/accuracy.md), as a
    fraction (0.05 = 5 %); NaN for a level without samples.

    Attributes
    ----------
    isovalues : ndarray, float64, (L,)
        The baked isovalues, ascending (value units).
    per_level : ndarray, (L,)
        Estimated error of the viewer at isovalues in the gaps beside each level.
    floor : ndarray, (L,)
        The level's own model against its samples (what more levels do not improve).
    loo : ndarray, (L,)
        Leave-one-out: the model without the level (gap 2 h), noise-corrected.
    loo_wide : ndarray, (L,)
        The model without the level and its two neighbours (gap 4 h).
    noise : ndarray, (L,)
        RMS standard error of the samples' indirect luminance over RMS total luminance.
    exponent : float
        ``p`` of the value term's scaling with the gap (module docstring).
    overall : float
        RMS of `per_level` weighted by the value span of each level.
    """

    isovalues: np.ndarray
    per_level: np.ndarray
    floor: np.ndarray
    loo: np.ndarray
    loo_wide: np.ndarray
    noise: np.ndarray
    exponent: float
    overall: float

    def to_dict(self) -> dict:
        """JSON-ready (NaN as None)."""
        clean = lambda a: [None if not np.isfinite(x) else float(x) for x in np.asarray(a)]
        return {"overall": float(self.overall), "exponent": float(self.exponent),
                "isovalues": [float(c) for c in self.isovalues], "per_level": clean(self.per_level),
                "floor": clean(self.floor), "loo": clean(self.loo), "loo_wide": clean(self.loo_wide),
                "noise": clean(self.noise)}

    @classmethod
    def from_dict(cls, d: dict) -> "ErrorEstimate":
        arr = lambda k: np.array([np.nan if x is None else x for x in d[k]], np.float64)
        return cls(isovalues=np.asarray(d["isovalues"], np.float64), per_level=arr("per_level"),
                   floor=arr("floor"), loo=arr("loo"), loo_wide=arr("loo_wide"), noise=arr("noise"),
                   exponent=float(d["exponent"]), overall=float(d["overall"]))

    def at(self, isovalue: float) -> float:
        """The estimate at any isovalue: linear in value between the baked levels around it (the
        end one's outside), as the viewer's readout shows it; levels without samples skipped."""
        ok = np.isfinite(self.per_level)
        if not ok.any():
            return float("nan")
        return float(np.interp(isovalue, self.isovalues[ok], self.per_level[ok]))

    def over(self, tolerance: float) -> np.ndarray:
        """Indices of the levels whose estimate exceeds `tolerance` (a fraction)."""
        return np.flatnonzero(np.nan_to_num(self.per_level, nan=0.0) > tolerance)


def without_levels(model: LevelCubes, levels) -> LevelCubes:
    """The model with the given levels taken out of the bracket (their sample counts 0).

    The per-level cubes of a level are built from that level's samples alone, so this is the
    model built without them; tests/test_crossval.py checks it against a rebuild.
    """
    samples = model.samples.copy()
    samples[np.asarray(list(levels), int)] = 0
    return dataclasses.replace(model, samples=samples)


def predict_held_out(model: LevelCubes, results, k: int, *, gap: int = 1) -> np.ndarray:
    """Level `k`'s indirect light predicted by the model without levels ``k - gap + 1 .. k + gap - 1``.

    Parameters
    ----------
    model : LevelCubes
        The bake's per-level model of all its levels (``worker.bake.level_cubes``, as `assemble`
        builds it).
    results : sequence of LevelResult
        The bake's level results, by level index.
    k : int
        The held-out level.
    gap : int
        0: level k's own model; 1: leave k out (bracketed by k +- 1); 2: leave k - 1 .. k + 1 out.

    Returns
    -------
    ndarray, float32, (n, 3)
        Indirect radiance (W/(sr m^2)) at level k's sample points (world xyz) and normals.
    """
    r = results[k]
    held = range(max(k - gap + 1, 0), min(k + gap, len(results))) if gap > 0 else ()
    lookup = without_levels(model, held) if gap > 0 else model
    if not np.any(lookup.samples > 0):
        return np.full(r.indirect.shape, np.nan, np.float32)
    return sample_level_cubes(lookup, float(model.isovalues[k]), r.points, r.normals)


def level_error(result, predicted: np.ndarray) -> float:
    """Relative RMS error of luminance of a prediction of one level's indirect light, against its
    samples' total radiance, noise-corrected with their indirect standard errors.

    Per channel, `relative_rms` subtracts that channel's own variance exactly; the channels'
    noise-free errors are then summed with the Rec. 709 weights as fully correlated (the light's
    error is the same shape in every channel). Taking the luminance's noise as fully correlated
    instead (`luminance_stderr`, right for references of 0.5 % noise) over-subtracts here, where
    a sample's noise (about 10 % at 16 paths) is larger than the error sought.
    """
    if len(result.points) == 0 or not np.all(np.isfinite(predicted)):
        return float("nan")
    total = np.asarray(result.emitted, np.float64) + result.direct + result.indirect
    other = total - result.indirect
    ones = np.ones(len(total))
    error_rgb = [relative_rms(other[:, c] + predicted[:, c], total[:, c],
                              np.asarray(result.indirect_stderr[:, c], np.float64) ** 2, ones)
                 * np.sqrt(np.sum(total[:, c] ** 2)) for c in range(3)]
    return float(np.dot(REC709, error_rgb) / max(np.sqrt(np.sum(luminance(total) ** 2)), 1e-300))


HOLDOUT = 8  # one sample in HOLDOUT is held out of its own level's model for the floor
MIN_HELD = 8  # fewer held-out samples than this give no floor of their own


def spatial_holdout(results, stride: int = 1) -> tuple[list, list]:
    """Each level's samples split, one in `HOLDOUT` (drawn by a generator of the level's index)
    held out: (the results to build the model from, the held-out results), by level; with
    `stride` > 1 only every stride-th level is split, the others get no samples in either (their
    floor is their neighbours', and building their empty models costs nothing)."""
    fit, held = [], []
    for j, r in enumerate(results):
        test = np.random.default_rng([r.index, len(r.points), HOLDOUT]).random(len(r.points)) < 1.0 / HOLDOUT
        if j % stride:
            test = np.zeros(len(r.points), bool)
            fit.append(dataclasses.replace(r, **{f: getattr(r, f)[test] for f in _SAMPLE_ARRAYS}))
            held.append(fit[-1])
            continue
        part = lambda mask: dataclasses.replace(r, **{f: getattr(r, f)[mask] for f in _SAMPLE_ARRAYS})
        fit.append(part(~test))
        held.append(part(test))
    return fit, held


_SAMPLE_ARRAYS = ("points", "normals", "emitted", "direct", "indirect", "direct_stderr", "indirect_stderr")


def estimate_error(results, model: LevelCubes, spatial: LevelCubes | None = None,
                   held: list | None = None) -> ErrorEstimate:
    """The bake's error estimate (module docstring) from its level results and per-level model.

    Parameters
    ----------
    results : sequence of LevelResult
    model : LevelCubes
        The model of all levels, as the viewer gets it.
    spatial, held : LevelCubes and list of LevelResult, optional
        The model built from the samples `spatial_holdout` keeps, and the ones it holds out: the
        floor is then each level's error at samples its model did not see. Without them the
        floor is the model at its own samples (biased low: the fit absorbs part of their noise).

    Raises
    ------
    CrossValidationError
        When the model's levels are not the results'.
    """
    results = sorted(results, key=lambda r: r.index)
    L = len(results)
    iso = np.asarray(model.isovalues, np.float64)
    if iso.size != L or not np.allclose(iso, [r.isovalue for r in results], rtol=1e-6, atol=1e-9):
        raise CrossValidationError(f"the model has {iso.size} levels, the results {L} (or other isovalues)")
    # Levels without samples bracket nothing: index the present ones.
    present = [k for k in range(L) if len(results[k].points) and model.samples[k] > 0]
    only = lambda m: LevelCubes(values=m.values[present], spec=m.spec, isovalues=iso[present],
                                samples=m.samples[present])
    sub, subm = [results[k] for k in present], only(model) if present else None
    err = {g: np.full(L, np.nan) for g in (0, 1, 2)}
    noise = np.full(L, np.nan)
    for j, k in enumerate(present):
        r = results[k]
        for g in (1, 2):
            if j - g >= 0 and j + g < len(present):
                err[g][k] = level_error(r, predict_held_out(subm, sub, j, gap=g))
        if spatial is None:
            err[0][k] = level_error(r, predict_held_out(subm, sub, j, gap=0))
        elif len(held[k].points) >= MIN_HELD:
            err[0][k] = level_error(held[k], predict_held_out(spatial, held, k, gap=0))
        Y = luminance(np.asarray(r.emitted, np.float64) + r.direct + r.indirect)
        noise[k] = float(np.sqrt(np.sum(luminance_stderr(r.indirect_stderr) ** 2) / max(np.sum(Y * Y), 1e-300)))
    floor, e1, e2 = (_nearest_filled(err[g], present) for g in (0, 1, 2))
    v1 = np.maximum(e1 ** 2 - floor ** 2, 0.0)
    v2 = np.maximum(e2 ** 2 - floor ** 2, 0.0)
    both = np.isfinite(err[1]) & np.isfinite(err[2])
    p = 2.0
    if both.sum() >= 3 and v1[both].sum() > 0 and v2[both].sum() > 0:
        p = float(np.clip(0.5 * math.log2(v2[both].sum() / v1[both].sum()), *EXPONENT_RANGE))
    v1 = np.where(np.isfinite(v1), v1, 0.0)
    f2 = np.where(np.isfinite(floor), floor, 0.0) ** 2
    per_level = np.full(L, np.nan)
    per_level[present] = np.sqrt(_smoothed(f2[present] + v1[present] * (2.0 ** -p * SHAPE) ** 2))
    overall = float("nan")
    if present:
        c = iso[present]
        span = np.diff(np.concatenate([[c[0]], 0.5 * (c[1:] + c[:-1]), [c[-1]]])) if len(c) > 1 else np.ones(1)
        span = span if span.sum() > 0 else np.ones(len(c))
        overall = float(np.sqrt(np.sum(span * per_level[present] ** 2) / np.sum(span)))
    return ErrorEstimate(isovalues=iso, per_level=per_level, floor=err[0], loo=err[1], loo_wide=err[2],
                         noise=noise, exponent=p, overall=overall)


def _smoothed(e2: np.ndarray) -> np.ndarray:
    """Squared errors of consecutive levels averaged with weights 1/4, 1/2, 1/4 (the ends with
    their one neighbour): a noise-corrected figure is a small difference of large sums, and its
    scatter from level to level is mostly that; the light itself changes little in one step."""
    if len(e2) < 3:
        return e2
    padded = np.concatenate([e2[:1], e2, e2[-1:]])
    return 0.25 * padded[:-2] + 0.5 * padded[1:-1] + 0.25 * padded[2:]


def _nearest_filled(values: np.ndarray, present: list[int]) -> np.ndarray:
    """`values` with the present levels that have none filled from the nearest present levels
    that have one, below and above (the RMS of the two where both exist): the end levels'
    leave-outs, levels too small or skipped for a floor of their own."""
    out = values.copy()
    have = np.array([k for k in present if np.isfinite(values[k])])
    for k in present:
        if np.isfinite(out[k]) or not have.size:
            continue
        near = [have[have < k].max(initial=-1), have[have > k].min(initial=len(values))]
        near = [i for i in near if 0 <= i < len(values)]
        out[k] = float(np.sqrt(np.mean([values[i] ** 2 for i in near])))
    return out


def estimate_bake_error(volume, plan, results, model: LevelCubes | None = None) -> ErrorEstimate:
    """`estimate_error` of a bake, with the spatial floor: the model (when not given) and the
    hold-out model are built as `assemble` builds the model (``worker.bake.level_cubes``)."""
    if model is None:
        model = level_cubes(volume, plan, results)
    if model is None:
        raise CrossValidationError("the bake has no per-level model (grid.level_resolution 0)")
    # The hold-out model costs as much as the model: on every other level of a bake of many.
    fit, held = spatial_holdout(sorted(results, key=lambda r: r.index), stride=1 if len(results) <= 12 else 2)
    return estimate_error(results, model, level_cubes(volume, plan, fit), held)
