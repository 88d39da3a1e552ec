"""Is the object lit? The diagnosis of a bake whose level sets face away from the light.

The object is one side of each level set (`SceneSettings.solid`), and the bake lights the other,
the side its normals point to. A field that is low inside its shape (a distance to a centre),
baked with the default ``solid="above"``, turns every level set's lit side inward, into a closed
cavity the light never reaches: the object comes out black, and only the setting says why.

The measure is the object's **lit fraction**: the mean luminance of the direct light its points
reflect, over the mean of what the same points would reflect, unoccluded, facing the light
squarely (`facing_light_radiance`, a closed form). An open, outward-facing object keeps about a
quarter or more of it (a sphere's outward normals average ``max(0, cos)`` to 1/4 of the upward
one); an inward-facing one keeps next to nothing (docs/accuracy.md, "Which side is solid").
"""
from __future__ import annotations

import numpy as np

from illumgrid.worker.measure import luminance
from illumgrid.worker.scene import AreaLight

UNLIT_FRACTION = 0.03
"""A bake whose object's lit fraction is under this is reported as lit from its solid side."""


def _corner_form_factor(a: np.ndarray, b: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Form factor from a differential area to a parallel rectangle of sides a, b whose corner lies
    straight above it at height h (Howell's catalogue, B-3); odd in a and in b."""
    A, B = a / h, b / h
    sa, sb = np.sqrt(1.0 + A * A), np.sqrt(1.0 + B * B)
    return (A / sa * np.arctan(B / sa) + B / sb * np.arctan(A / sb)) / (2.0 * np.pi)


def facing_light_radiance(light: AreaLight, points: np.ndarray, reflectance) -> np.ndarray:
    """Radiance a Lambertian surface at `points` reflects from `light`, facing it, unoccluded.

    The surface's normal is the light's reversed (it faces the light squarely); nothing blocks
    the way. ``Lo = reflectance * Le * F`` with ``F`` the form factor from the point to the light
    (the light split into four rectangles with a corner above the point, signed).

    Parameters
    ----------
    light : AreaLight
        World xyz; emits `radiance` (W/(sr m^2)) on its `normal` side.
    points : ndarray, shape (n, 3)
        World xyz, on the emitting side (points behind the light's plane get 0).
    reflectance : array_like, shape (3,) or (n, 3)
        The surface's albedo (plus transmission, for a surface lit from either side).

    Returns
    -------
    ndarray, float64, shape (n, 3)
        W/(sr m^2), RGB.
    """
    corner, u, v, n = (np.asarray(x, np.float64) for x in (light.corner, light.u, light.v, light.normal))
    d = np.asarray(points, np.float64).reshape(-1, 3) - corner
    h = d @ n
    lu, lv = np.linalg.norm(u), np.linalg.norm(v)
    s, t = d @ (u / lu), d @ (v / lv)
    safe = np.where(h > 0, h, 1.0)
    F = sum(sign * _corner_form_factor(x, y, safe)
            for sign, x, y in ((1, lu - s, lv - t), (-1, -s, lv - t), (-1, lu - s, -t), (1, -s, -t)))
    F = np.where(h > 0, F, 0.0)
    return F[:, None] * np.asarray(light.radiance, np.float64) * np.asarray(reflectance, np.float64)


def luminance_sums(direct: np.ndarray, facing: np.ndarray) -> dict[str, float]:
    """Summed luminance of the direct light and of the facing light (both (n, 3) W/(sr m^2)) over
    a level set's points: its lit fraction is their ratio (`lit_fraction`)."""
    total = lambda a: float(np.sum(luminance(np.asarray(a, np.float64))))
    return {"direct": total(direct), "facing": total(facing)}


def lit_fraction(sums: dict[str, float]) -> float | None:
    """A level set's lit fraction from its `luminance_sums`; None when the facing light is nil
    (no points, a black object or no light)."""
    return sums["direct"] / sums["facing"] if sums["facing"] > 0 else None


def solid_side_warning(isovalues, fractions, solid: str) -> str | None:
    """The warning for a bake whose level sets are mostly unlit, naming the setting; None otherwise.

    Parameters
    ----------
    isovalues : sequence of float
        The baked isovalues, value units.
    fractions : sequence of float or None
        Each level set's lit fraction (`lit_fraction`; None: no points, not counted).
    solid : {"above", "below"}
        The bake's `SceneSettings.solid`.

    Returns
    -------
    str or None
        A warning when at least half of the level sets with points are under `UNLIT_FRACTION`:
        a few unlit ones are an object's own business (a shell closed around a cavity), most of
        them the light on the solid side of every level set.
    """
    counted = [(c, f) for c, f in zip(isovalues, fractions) if f is not None]
    unlit = [(c, f) for c, f in counted if f < UNLIT_FRACTION]
    if not counted or 2 * len(unlit) < len(counted):
        return None
    other = "below" if solid == "above" else "above"
    mean = float(np.mean([f for _, f in unlit]))
    lo, hi = min(c for c, _ in unlit), max(c for c, _ in unlit)
    return (f"{len(unlit)} of {len(counted)} level sets (isovalues {lo:.4g} to {hi:.4g}) are nearly unlit: their "
            f"direct light is {mean:.1%} of what a surface facing the light would get (under "
            f"{UNLIT_FRACTION:.0%}), so the light sits on the object's solid side. The object is the side "
            f"{solid} the isovalue (scene.solid = '{solid}'); if the shape is where the values are {other} it "
            f"(a distance field is low inside), bake with scene.solid = '{other}'")
