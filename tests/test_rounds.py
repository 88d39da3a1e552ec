"""Bakes in rounds (worker.rounds): the preview order, rounds to a tolerance that add level sets
and paths, reuse what earlier runs traced and stop before a round the budget cannot pay; the
command line's tolerance and its last line."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from illumgrid.worker.bake import BakeSettings
from illumgrid.worker.crossval import ErrorEstimate
from illumgrid.worker.rounds import Budget, BudgetError, decide_round, parse_tolerance, preview_round
from illumgrid.worker.driver import bake_to_tolerance
from illumgrid.worker.volume import Volume
from tests.kit.support import npy_bytes, sphere_values

BALL = {"isovalues": {"method": "uniform", "count": 5, "range": [-7.5, -2.5]},  # balls, normals out
        "transport": {"samples": 32, "max_bounces": 3}, "grid": {"resolution": 12, "level_resolution": 8},
        "wall_resolution": 2, "wall_samples": 8}


def test_preview_rounds_go_every_fourth_then_every_second_then_the_rest():
    assert [preview_round(k, 9) for k in range(9)] == [0, 2, 1, 2, 0, 2, 1, 2, 0]
    assert [preview_round(k, 10) for k in range(10)] == [0, 2, 1, 2, 0, 2, 1, 2, 0, 0], "the last comes first"
    assert {preview_round(k, 6) for k in range(6)} == {0}, "a small bake has one round"


def test_budget_and_tolerance_are_read_or_refused_by_name():
    assert Budget.parse("5min").seconds == 300 and Budget.parse("2e9rays").rays == 2e9
    assert Budget.parse("300").seconds == 300 and Budget.parse(None) == Budget()
    assert parse_tolerance("3%") == pytest.approx(0.03) and parse_tolerance("0.05") == 0.05
    for bad in ("fast", "-3s"):
        with pytest.raises(BudgetError, match="budget"):
            Budget.parse(bad)
    with pytest.raises(BudgetError, match="tolerance"):
        parse_tolerance("300%")


def estimate_of(isovalues, per_level, floor) -> ErrorEstimate:
    """An error estimate with these per-level figures (fractions), its overall their RMS."""
    per_level, floor = np.asarray(per_level, float), np.asarray(floor, float)
    nan = np.full(len(per_level), np.nan)
    return ErrorEstimate(isovalues=np.asarray(isovalues, float), per_level=per_level, floor=floor, loo=nan,
                         loo_wide=nan, noise=nan, exponent=2.0, overall=float(np.sqrt(np.mean(per_level ** 2))))


def test_a_round_stops_converged_where_nothing_is_left_to_trace():
    """One level over the tolerance, its error in its noise (floor) and its paths already doubled to
    8 passes, no neighbour to add a level set beside: nothing would lower the estimate."""
    est = estimate_of([5.0], [0.2], [0.2])
    decide = lambda passes: decide_round(est, 0.05, passes, r=0, max_rounds=4, budget=Budget(), rays=1e6, seconds=1.0)
    assert decide({5.0: 8}).stopped == "converged"
    step = decide({5.0: 7})
    assert step.stopped is None and step.again == (5.0,) and step.new == (), "one more pass of paths"


def test_a_round_that_would_overrun_a_seconds_or_rays_budget_is_not_started():
    """Two levels over the tolerance in value (no floor): the next round adds the level set between
    them, 1 trace; 2 passes so far took 10 s and 4e6 rays, so it is predicted at 5 s and 2e6 rays."""
    est = estimate_of([4.0, 6.0], [0.2, 0.2], [0.0, 0.0])
    passes = {4.0: 1, 6.0: 1}
    decide = lambda budget: decide_round(est, 0.05, passes, r=0, max_rounds=4, budget=budget, rays=4e6, seconds=10.0)
    go = decide(Budget())
    assert go.stopped is None and go.new == (5.0,) and go.again == ()
    assert decide(Budget(seconds=14.9)).stopped == "budget" and decide(Budget(seconds=15.1)).stopped is None
    assert decide(Budget(rays=5.9e6)).stopped == "budget" and decide(Budget(rays=6.1e6)).stopped is None
    assert decide_round(est, 0.05, passes, r=3, max_rounds=4, budget=Budget(), rays=0, seconds=0).stopped == "rounds"
    assert decide_round(est, 0.25, passes, r=0, max_rounds=4, budget=Budget(), rays=0, seconds=0).stopped == "met"
    assert decide_round(est, None, passes, r=0, max_rounds=4, budget=Budget(), rays=0, seconds=0).stopped == "single"


def test_rounds_add_levels_and_paths_reuse_traced_level_sets_and_stop_at_the_budget(tmp_path):
    volume = Volume(-sphere_values(16), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    settings = BakeSettings.model_validate(BALL)
    cache = tmp_path / "cache"
    out = bake_to_tolerance(volume, settings, tolerance=1e-4, processes=1, cache_dir=cache, max_rounds=3)
    assert out.stopped == "rounds" and len(out.rounds) == 3, out.rounds
    assert sum(r.get("added", 0) + r.get("traced_again", 0) for r in out.rounds) > 0
    assert len(out.plan.isovalues) == out.rounds[-1]["levels"] >= 5
    assert list(out.plan.isovalues) == sorted(out.plan.isovalues)
    assert out.assembled.meta["error_estimate"]["overall"] == pytest.approx(out.estimate.overall)
    traced = {p: p.stat().st_mtime_ns for p in cache.rglob("*.npz")}

    again = bake_to_tolerance(volume, settings, tolerance=1e-4, processes=1, cache_dir=cache, max_rounds=3)
    assert {p: p.stat().st_mtime_ns for p in cache.rglob("*.npz")} == traced, "a rerun traces nothing new"
    assert again.plan.isovalues == out.plan.isovalues and again.estimate.overall == out.estimate.overall

    first = out.rounds[0]["rays"]
    capped = bake_to_tolerance(volume, settings, tolerance=1e-4, budget=Budget(rays=1.5 * first),
                               processes=1, cache_dir=cache, max_rounds=3)
    assert capped.stopped == "budget" and len(capped.rounds) == 1 and capped.rounds[0]["rays"] <= 1.5 * first

    met = bake_to_tolerance(volume, settings, tolerance=0.5, processes=1, cache_dir=cache)
    assert met.stopped == "met" and len(met.rounds) == 1


def test_bake_command_reports_the_estimate_and_the_tolerance(tmp_path):
    src = tmp_path / "ball.npy"
    src.write_bytes(npy_bytes(-sphere_values(16)))
    import json

    (tmp_path / "s.json").write_text(json.dumps(BALL))
    run = lambda *a: subprocess.run([sys.executable, "-m", "illumgrid.cli.main", "bake", str(src), "-o",
                                     str(tmp_path / "g.exr"), "--settings", str(tmp_path / "s.json"),
                                     "--processes", "1", *a], capture_output=True, text=True, timeout=120)
    done = run("--tolerance", "50%", "--budget", "2e9rays")
    assert done.returncode == 0, done.stderr
    last = done.stdout.strip().splitlines()[-1]
    assert "estimated error" in last and "tolerance 50.0% met" in last, last
    from illumgrid.worker.gridfile import read_grid

    gf = read_grid(tmp_path / "g.exr")
    assert gf.error_overall is not None and np.all(np.isfinite(gf.error_per_level))
    bad = run("--tolerance", "lots")
    assert bad.returncode == 2 and "tolerance" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr


def test_passes_merge_across_float_rounding_of_their_points_but_not_across_other_points():
    """A level set traced again may have its vertices rounded differently in the last place (it
    was extracted from a box of bricks instead of the whole volume); its passes still merge, by
    their paths. Points that differ by more are refused."""
    import dataclasses

    from illumgrid.worker.bake import LevelResult
    from illumgrid.worker.rounds import merge_passes

    rng = np.random.default_rng(0)
    n = 50
    p = (rng.uniform(-100, 100, (n, 3))).astype(np.float32)
    arrays = {k: rng.uniform(0, 1, (n, 3)).astype(np.float32)
              for k in ("normals", "emitted", "direct", "indirect", "direct_stderr", "indirect_stderr")}
    walls = {k: np.ones((4, 3), np.float32) for k in ("wall_emitted", "wall_direct", "wall_indirect")}
    a = LevelResult(index=0, isovalue=1.0, points=p, **arrays, **walls, stats={"rays": 10, "seconds": 1.0})
    b = dataclasses.replace(a, points=np.nextafter(p, np.float32(np.inf)), indirect=3 * a.indirect)
    m = merge_passes(a, b, 0.75)
    np.testing.assert_allclose(m.indirect, 1.5 * a.indirect, rtol=1e-6)
    assert m.stats["rays"] == 20
    moved = p.copy()
    moved[7, 1] += 1e-3
    with pytest.raises(ValueError, match="different points"):
        merge_passes(a, dataclasses.replace(a, points=moved))
