"""Choosing isovalues: the adaptive spacing bound, count bounds, and data that could stall it."""
import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial import cKDTree

from illumgrid.worker.levelset import extract_level_set
from illumgrid.worker.sampling import IsovalueSettings, choose_isovalues
from illumgrid.worker.volume import Volume


def radial_volume(n, profile):
    k, j, i = np.mgrid[:n, :n, :n].astype(np.float64)
    c = (n - 1) / 2
    return Volume(profile(np.sqrt((i - c) ** 2 + (j - c) ** 2 + (k - c) ** 2)))


def max_gap_between_neighbours(volume, isovalues):
    """Max over L_c's vertices of the distance to L_next's, for each neighbouring pair, world units."""
    meshes = [extract_level_set(volume, c) for c in isovalues]
    gaps = []
    for a, b in zip(meshes[:-1], meshes[1:]):
        gaps.append(max(cKDTree(b.vertices).query(a.vertices)[0].max(), cKDTree(a.vertices).query(b.vertices)[0].max()))
    return np.asarray(gaps)


# |grad f| = 2 r / 400 runs from 0.01 at r = 2 to 0.1 at r = 20: a tenfold change.
def tenfold_ball(n=48):
    return radial_volume(n, lambda r: 1.0 - (r / 20.0) ** 2)


def test_adaptive_neighbours_never_further_apart_than_delta():
    vol = tenfold_ball()
    delta = 2.0
    s = IsovalueSettings(method="adaptive", delta=delta, range=(0.0, 0.99), min_count=2, max_count=200)
    choice = choose_isovalues(vol, s)
    gaps = max_gap_between_neighbours(vol, choice.isovalues)
    assert gaps.max() <= delta * 1.05, f"neighbouring level sets {gaps.max():.2f} apart, delta {delta}"
    assert np.median(gaps) > 0.5 * delta, f"steps should use the allowance, median gap {np.median(gaps):.2f}"
    # The same number of evenly spaced values would break the bound where the gradient is low.
    uniform = np.linspace(choice.isovalues[0], choice.isovalues[-1], choice.isovalues.size)
    assert max_gap_between_neighbours(vol, uniform).max() > 1.5 * delta


def test_adaptive_steps_shrink_where_gradient_is_large():
    vol = tenfold_ball()
    c = choose_isovalues(vol, IsovalueSettings(method="adaptive", delta=2.0, range=(0.0, 0.99), min_count=2, max_count=200)).isovalues
    steps = np.diff(c)
    # Low c is far out (large r), where f is steep: value steps there are larger than near the centre.
    assert steps[0] > 4 * steps[-1], f"value steps {steps[0]:.4f} at r=20 vs {steps[-1]:.4f} near r=2"


def test_default_delta_is_used_when_settings_leave_it_out():
    vol = tenfold_ball()
    few = choose_isovalues(vol, IsovalueSettings(method="adaptive", range=(0.0, 0.99), max_count=200, min_count=1), default_delta=4.0)
    many = choose_isovalues(vol, IsovalueSettings(method="adaptive", range=(0.0, 0.99), max_count=200, min_count=1), default_delta=1.0)
    assert few.report["delta_requested"] == 4.0
    assert many.isovalues.size > 2 * few.isovalues.size


def test_max_count_raises_delta_and_min_count_refines():
    vol = tenfold_ball(32)
    dense = choose_isovalues(vol, IsovalueSettings(method="adaptive", delta=0.05, min_count=4, max_count=12))
    assert 4 <= dense.isovalues.size <= 12 and dense.report["delta_used"] > 0.05, dense.report
    sparse = choose_isovalues(vol, IsovalueSettings(method="adaptive", delta=500.0, min_count=10, max_count=48))
    assert 10 <= sparse.isovalues.size <= 48, sparse.report
    assert np.all(np.diff(sparse.isovalues) > 0)


def test_constant_volume_gives_no_isovalues():
    choice = choose_isovalues(Volume(np.full((8, 8, 8), 3.0)), IsovalueSettings(method="adaptive"))
    assert choice.isovalues.size == 0 and "constant" in choice.report["reason"]


def test_plateaus_terminate_with_bounded_count():
    # Most of the volume sits on two plateaus (f = 0 and f = 5) with zero gradient.
    vol = radial_volume(32, lambda r: np.clip(12.0 - r, 0.0, 5.0))
    for k2 in (None, 0.0):
        choice = choose_isovalues(vol, IsovalueSettings(method="adaptive", k2=k2, delta=1.0))
        assert 8 <= choice.isovalues.size <= 48, choice.report
        assert np.all((choice.isovalues > 0) & (choice.isovalues < 5))


def test_pure_noise_terminates_with_bounded_count():
    rng = np.random.default_rng(1)
    choice = choose_isovalues(Volume(rng.normal(size=(24, 24, 24))), IsovalueSettings(method="adaptive", delta=0.5))
    assert 8 <= choice.isovalues.size <= 48, choice.report


def test_one_flat_voxel_does_not_stall_the_loop():
    k, j, i = np.mgrid[:24, :24, :24].astype(np.float64)
    ramp = i * 1.0
    s = IsovalueSettings(method="adaptive", delta=2.0, min_count=1, max_count=200)
    clean = choose_isovalues(Volume(ramp), s).isovalues.size
    bad = ramp.copy()
    bad[10:13, 10:13, 10:13] = 11.0  # a small flat patch on the level sets 10..12
    flawed = choose_isovalues(Volume(bad), s).isovalues.size
    assert flawed <= clean + 2, f"a flat patch took the count from {clean} to {flawed}"


def test_empty_range_gives_no_isovalues():
    vol = tenfold_ball(16)
    choice = choose_isovalues(vol, IsovalueSettings(method="adaptive", range=(5.0, 6.0)))
    assert choice.isovalues.size == 0 and "range" in choice.report["reason"]


def test_integer_data_gets_no_more_than_its_distinct_values():
    labels = np.zeros((16, 16, 16))
    labels[4:12, 4:12, 4:12] = 1
    labels[6:10, 6:10, 6:10] = 2
    for method in ("adaptive", "uniform"):
        choice = choose_isovalues(Volume(labels), IsovalueSettings(method=method, min_count=8, count=30))
        assert np.array_equal(choice.isovalues, [0.5, 1.5]), f"{method}: {choice.isovalues}"


def test_integer_ramp_isovalues_fall_between_values():
    k, j, i = np.mgrid[:16, :16, :16]
    vol = Volume((i + j).astype(np.float64))  # 31 distinct integers
    choice = choose_isovalues(vol, IsovalueSettings(method="adaptive", delta=0.2, max_count=100))
    assert choice.isovalues.size <= 30
    assert np.allclose(choice.isovalues % 1.0, 0.5), "isovalues of integer data sit midway between integers"


def test_uniform_is_evenly_spaced_inside_the_data():
    vol = tenfold_ball(16)
    choice = choose_isovalues(vol, IsovalueSettings(method="uniform", count=7))
    c = choice.isovalues
    assert c.size == 7 and np.allclose(np.diff(c), np.diff(c)[0])
    lo, hi = vol.values.min(), vol.values.max()
    assert lo < c[0] < c[-1] < hi


def test_explicit_keeps_given_values_inside_the_data():
    vol = tenfold_ball(16)
    choice = choose_isovalues(vol, IsovalueSettings(method="explicit", values=[0.9, 0.7, 0.9, 99.0]))
    assert np.array_equal(choice.isovalues, np.array([0.7, 0.9])) and choice.report["dropped_outside_data"] == [99.0]


@pytest.mark.parametrize("bad", [dict(method="explicit"), dict(min_count=10, max_count=5), dict(range=(2, 1)), dict(delta=-1)])
def test_inconsistent_settings_are_rejected(bad):
    with pytest.raises(ValidationError):
        IsovalueSettings(**bad)


@pytest.mark.parametrize("kind", ["whole", "half", "huge", "nan", "float64", "one_fraction"])
def test_the_value_summary_in_slabs_chooses_what_the_whole_volume_chooses(kind):
    """The plan reads only a summary (range, distinct values) of the samples, in z slabs on
    threads: its uniform isovalues must be those of the volume itself, on data where the
    whole-number test could be fooled (values k + 0.5, values beyond int32, one fraction)."""
    from illumgrid.worker.volume import ValueSummary

    rng = np.random.default_rng(3)
    values = rng.integers(-40, 60, (40, 9, 11)).astype(np.float32)
    if kind == "half":
        values += 0.5  # whole numbers after subtracting the minimum, but not whole numbers
    elif kind == "huge":
        values = values * 1e8  # whole, but beyond int32
    elif kind == "nan":
        values[5, 3, 4] = np.nan
    elif kind == "float64":
        values = values.astype(np.float64) + 1e-3  # not whole in float32 either
    elif kind == "one_fraction":
        values[39, 8, 10] += 0.25  # in the last slab only
    volume = Volume(values)
    settings = IsovalueSettings(method="uniform", count=7)
    summary = ValueSummary.of_slabs(volume.values, threads=2, planes=3)
    for of in (summary, ValueSummary.of(values), ValueSummary.of(volume.values)):
        assert (of.distinct is None) == (kind in ("half", "float64", "one_fraction"))
    expected = choose_isovalues(volume, settings).isovalues
    np.testing.assert_array_equal(choose_isovalues(summary.stand_in(), settings).isovalues, expected)


def kinked_ramp(n=64, kink=32, shallow=0.125):
    """f = x (slope 1) up to x = kink voxels, then slope ``shallow``: along x, the same across y, z."""
    x = np.arange(n, dtype=np.float64)
    f = np.where(x <= kink, x, kink + (x - kink) * shallow)
    return Volume(np.broadcast_to(f, (8, 8, n)).copy())


@pytest.mark.parametrize("mix", [0.25, 0.5, 1.0])
def test_mixed_places_its_share_by_world_distance(mix):
    """Closed form: with k2 ~ 0 the gradient share is spread evenly in world distance along the
    ramp (w = 1 / |grad f|), the rest evenly in value, so the fraction of isovalues below the kink is
    (1 - mix) * value fraction + mix * distance fraction."""
    vol, n = kinked_ramp(), 49
    choice = choose_isovalues(vol, IsovalueSettings(method="mixed", count=n, mix=mix, k2=1e-9))
    c = choice.isovalues
    lo, hi = choice.report["range"]
    assert c.size == n and np.all(np.diff(c) > 0) and np.isclose(c[0], lo) and np.isclose(c[-1], hi)
    kink, shallow = 32.0, 0.125
    below_value = (kink - lo) / (hi - lo)
    below_world = (kink - lo) / ((kink - lo) + (hi - kink) / shallow)
    expected = (1 - mix) * below_value + mix * below_world
    measured = (np.searchsorted(c, kink) - 0.5) / (n - 1)
    assert abs(measured - expected) < 1.5 / (n - 1), f"{measured:.3f} of the isovalues below the kink, expected {expected:.3f}"


def test_mixed_with_no_gradient_share_is_uniform():
    vol = tenfold_ball(16)
    mixed = choose_isovalues(vol, IsovalueSettings(method="mixed", count=9, mix=0.0)).isovalues
    uniform = choose_isovalues(vol, IsovalueSettings(method="uniform", count=9)).isovalues
    assert np.allclose(mixed, uniform)


def test_mixed_on_integer_data_falls_between_values_and_keeps_to_the_count():
    k, j, i = np.mgrid[:16, :16, :16]
    vol = Volume((i + j).astype(np.float64))  # 31 distinct integers
    c = choose_isovalues(vol, IsovalueSettings(method="mixed", count=12)).isovalues
    assert 2 <= c.size <= 12 and np.allclose(c % 1.0, 0.5)


def test_a_bake_plan_chooses_mixed_isovalues_from_the_whole_volume():
    """The plan's choice reads the gradients (not only the values' summary, which has none)."""
    from illumgrid.worker.bake import BakeSettings, plan_bake

    vol = kinked_ramp()
    iso = IsovalueSettings(method="mixed", count=17, mix=0.75)
    plan = plan_bake(vol, BakeSettings(isovalues=iso))
    assert np.allclose(plan.isovalues, choose_isovalues(vol, iso).isovalues)
    assert not np.allclose(plan.isovalues, choose_isovalues(vol, iso.model_copy(update={"mix": 0.0})).isovalues)
