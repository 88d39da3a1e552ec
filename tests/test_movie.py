"""`illumgrid movie`: a sweep drawn by the viewer's page in headless Chromium, encoded with PyAV,
read back with PyAV; and the page's Record control's WebM."""
from __future__ import annotations

import json

import av
import numpy as np
import pytest

from illumgrid.cli.movie import MOVIE_STYLE, encode_movie
from tests.kit.support import cli, TINY_SETTINGS, canvas_pixels, open_page, sphere_values, static_server

pytestmark = pytest.mark.browser

SIZE = (160, 120)
FPS, SECONDS, SWEEP = 6, 2, (5.0, 8.0)
LIGHT_SETS = 2  # a converged frame of 2 light sets: the same picture each time it is drawn




@pytest.fixture(scope="module")
def bake(tmp_path_factory):
    """A tiny bake of `sphere_values(24)` on the command line: (folder, grid.exr, volume .npy)."""
    tmp = tmp_path_factory.mktemp("movie")
    np.save(tmp / "sphere.npy", sphere_values(24))
    (tmp / "settings.json").write_text(json.dumps(TINY_SETTINGS))
    r = cli("bake", str(tmp / "sphere.npy"), "--settings", str(tmp / "settings.json"), "-o", str(tmp / "grid.exr"))
    assert r.returncode == 0, r.stderr
    return tmp, tmp / "grid.exr", tmp / "sphere.npy"


def decoded(path):
    """(frames as (h, w, 3) uint8, the stream's average rate, its codec) read back with PyAV."""
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(stream)]
        return frames, stream.average_rate, stream.codec_context.name


def blocks(rgb: np.ndarray) -> np.ndarray:
    """The mean of each 2x2 pixel block: the resolution 4:2:0 video keeps colour at."""
    h, w = rgb.shape[0] // 2 * 2, rgb.shape[1] // 2 * 2
    return rgb[:h, :w].astype(float).reshape(h // 2, 2, w // 2, 2, 3).mean(axis=(1, 3))


def page_frames(browser, folder, isovalues) -> list[np.ndarray]:
    """The published page's own converged canvas at `isovalues`, at the movie's size and layout."""
    with static_server(folder) as url:
        page, errors = open_page(browser, f"{url}/?frames={LIGHT_SETS}", viewport=SIZE)
        page.add_style_tag(content=MOVIE_STYLE)
        page.wait_for_selector("body[data-ready='1']", timeout=90_000)
        out = []
        for c in isovalues:
            page.evaluate(f"() => window.illumgrid.setIsovalue({c}).then(() => window.illumgrid.converged())")
            out.append(canvas_pixels(page))
        assert not errors, f"console errors: {errors}"
        page.close()
    return out


def test_movie_of_a_sweep_has_the_asked_frames_and_the_pages_pictures(bake, browser, tmp_path):
    tmp, grid, volume = bake
    out = tmp_path / "sweep.mp4"
    r = cli("movie", str(grid), str(volume), "--sweep", f"{SWEEP[0]}:{SWEEP[1]}", "--seconds", str(SECONDS),
            "--fps", str(FPS), "--size", f"{SIZE[0]}x{SIZE[1]}", "--light-sets", str(LIGHT_SETS), "-o", str(out))
    assert r.returncode == 0, r.stderr
    assert "frame" in r.stderr and "<" in r.stderr, f"a progress bar with the time left: {r.stderr[-300:]}"
    frames, rate, codec = decoded(out)
    assert codec == "h264" and rate == FPS, f"{codec} at {rate} fps"
    assert len(frames) == FPS * SECONDS, f"{len(frames)} frames, asked {FPS * SECONDS}"
    assert all(f.shape == (SIZE[1], SIZE[0], 3) for f in frames), frames[0].shape

    r = cli("publish", str(grid), str(volume), "-o", str(tmp_path / "site"))
    assert r.returncode == 0, r.stderr
    first, last = page_frames(browser, tmp_path / "site", SWEEP)
    step = np.abs(blocks(first) - blocks(last)).mean()
    for name, movie, page in (("first", frames[0], first), ("last", frames[-1], last)):
        # What the encoder alone makes of the page's own frame: the floor of any movie's error.
        encode_movie([page] * 2, tmp_path / f"{name}.mp4", FPS)
        floor = np.abs(blocks(decoded(tmp_path / f"{name}.mp4")[0][0]) - blocks(page)).mean()
        err = np.abs(blocks(movie) - blocks(page)).mean()
        assert err < 1.5 * floor + 0.25 and err < step / 5, (
            f"the {name} frame differs from the page's by {err:.2f} of 255 on average (the encoder "
            f"alone {floor:.2f}, the sweep's two ends {step:.2f})")


def test_movie_refuses_what_it_cannot_make(bake, tmp_path):
    _, grid, volume = bake
    for args, said in ((["--sweep", "5:8", "-o", str(tmp_path / "m.gif")], ".mp4"),
                       (["--sweep", "5-8", "-o", str(tmp_path / "m.mp4")], "LO:HI"),
                       (["--sweep", "5:8", "--size", "161x120", "-o", str(tmp_path / "m.mp4")], "even"),
                       (["--orbit", "90", "-o", str(tmp_path / "m.mp4")], "--iso")):
        r = cli("movie", str(grid), str(volume), *args)
        assert r.returncode == 2 and said in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)


def test_record_control_saves_a_webm_that_decodes(bake, browser, tmp_path):
    tmp, grid, volume = bake
    r = cli("publish", str(grid), str(volume), "-o", str(tmp_path / "site"))
    assert r.returncode == 0, r.stderr
    with static_server(tmp_path / "site") as url:
        page, errors = open_page(browser, f"{url}/?frames={LIGHT_SETS}", viewport=(480, 320))
        page.wait_for_selector("body[data-ready='1']", timeout=90_000)
        assert page.locator("#record").is_enabled(), page.locator("#record").get_attribute("title")
        canvas = page.evaluate("() => window.illumgrid.state().canvas")
        page.click("#record")
        for c in np.linspace(*SWEEP, 8):
            page.evaluate(f"() => window.illumgrid.setIsovalue({c}, {{until: 'drawn'}})")
        page.wait_for_timeout(500)
        with page.expect_download() as got:
            page.click("#record")
        got.value.save_as(tmp_path / "recorded.webm")
        assert not errors, f"console errors: {errors}"
        page.close()
    frames, _, codec = decoded(tmp_path / "recorded.webm")
    assert codec in ("vp8", "vp9", "libvpx", "libvpx-vp9") and len(frames) >= 2, (codec, len(frames))
    assert frames[0].shape == (canvas[1], canvas[0], 3), (frames[0].shape, canvas)
    assert np.abs(frames[0].astype(float) - frames[-1]).mean() > 1, "the recording shows the sweep"


def test_frames_put_the_sweeps_ends_on_the_first_and_last_and_an_orbit_loops():
    from illumgrid.cli.movie import frame_views

    views = frame_views(12, (5.0, 8.0), None, 360.0, azimuth0_deg=-20.0)
    assert views[0].isovalue == 5.0 and views[-1].isovalue == 8.0
    assert np.allclose(np.diff([v.isovalue for v in views]), 3.0 / 11)
    azimuths = [v.azimuth_deg for v in views]
    assert azimuths[0] == -20.0 and np.allclose(np.diff(azimuths), 30.0), azimuths
    assert all(v.azimuth_deg is None and v.isovalue == 6.0 for v in frame_views(3, None, 6.0, None))
