"""The image measure's commands: `illumgrid render-image` (the traced image of the page's default
camera), `illumgrid snapshot` (the page's own linear frame in headless Chromium) and
`illumgrid compare-images`, on the command line, their files read back with OpenEXR."""
from __future__ import annotations

import json
import subprocess

import numpy as np
import OpenEXR
import pytest

from tests.kit.support import cli, TINY_SETTINGS, sphere_values

ISO = 5.3             # between the tiny bake's levels 4.0 and 6.5
SIZE = (64, 48)
FRAMES, SAMPLES = 4, 64




def exr_channels(path) -> tuple[dict[str, np.ndarray], dict]:
    with OpenEXR.File(str(path), separate_channels=True) as f:
        return {k: np.asarray(c.pixels) for k, c in f.channels().items()}, dict(f.header())


def scaled_copy(src, dst, factor: float) -> None:
    """`src` with its R, G, B (and standard error) times `factor`, written with OpenEXR."""
    px, header = exr_channels(src)
    px = {k: (v * factor if k in "RGB" or k.startswith("stderr.") else v).astype(np.float32) for k, v in px.items()}
    kept = {"illumgrid": header["illumgrid"]} if "illumgrid" in header else {}
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, **kept}, px) as f:
        f.write(str(dst))


def relative_rms_said(r: subprocess.CompletedProcess) -> float:
    assert r.returncode == 0, r.stderr
    line = next(s for s in r.stdout.splitlines() if s.startswith("relative RMS of luminance"))
    return float(line.split()[4]) / 100


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    """A tiny bake of a ball and its traced image: (folder, grid.exr, volume .npy, ref.exr)."""
    tmp = tmp_path_factory.mktemp("images")
    np.save(tmp / "ball.npy", (12 - sphere_values(16)).astype(np.float32))
    (tmp / "settings.json").write_text(json.dumps(TINY_SETTINGS))
    r = cli("bake", tmp / "ball.npy", "--settings", tmp / "settings.json", "-o", tmp / "grid.exr", "--processes", 1)
    assert r.returncode == 0, r.stderr
    r = cli("render-image", tmp / "ball.npy", "--iso", ISO, "--grid", tmp / "grid.exr", "--size", "x".join(map(str, SIZE)),
            "--frames", FRAMES, "--samples", SAMPLES, "-o", tmp / "ref.exr")
    assert r.returncode == 0, r.stderr
    return tmp, tmp / "grid.exr", tmp / "ball.npy", tmp / "ref.exr"


def test_render_image_writes_the_asked_size_with_finite_positive_radiance(baked):
    px, header = exr_channels(baked[3])
    assert {"R", "G", "B", "A", "stderr.R", "stderr.G", "stderr.B", "light"} <= set(px), sorted(px)
    for k in ("R", "G", "B", "A"):
        assert px[k].shape == (SIZE[1], SIZE[0]) and px[k].dtype == np.float32, (k, px[k].shape, px[k].dtype)
    rgb = np.stack([px[c] for c in "RGB"], -1)
    seen = (px["light"] == 0) & (px["A"] > 0)
    assert np.isfinite(rgb).all() and rgb[seen].mean() > 0, "the lit scene should have positive finite radiance"
    assert 0.3 < seen.mean() < 1, f"walls and ball should fill most, not all, of the picture ({seen.mean():.2f})"
    assert (px["stderr.G"][seen] > 0).mean() > 0.9, "a traced pixel should carry its standard error"
    info = json.loads(header["illumgrid"])
    assert info["source"] == "render-image" and info["isovalue"] == ISO and info["frames"] == FRAMES


def test_compare_images_of_an_image_with_itself_is_zero_and_with_its_1_1x_ten_per_cent(baked, tmp_path):
    ref = baked[3]
    assert relative_rms_said(cli("compare-images", ref, ref)) == 0.0
    # Without standard errors nothing is subtracted: exactly 10 %.
    px, _ = exr_channels(ref)
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION}, {k: px[k] for k in "RGBA"}) as f:
        f.write(str(tmp_path / "plain.exr"))
    scaled_copy(tmp_path / "plain.exr", tmp_path / "plain11.exr", 1.1)
    r = cli("compare-images", tmp_path / "plain11.exr", tmp_path / "plain.exr")
    assert abs(relative_rms_said(r) - 0.10) < 0.0005, r.stdout
    assert "mean FLIP" in r.stdout and float(r.stdout.split("mean FLIP")[1].split()[0]) > 0, r.stdout
    # With them, both images' noise comes off: sum (0.1 Y)^2 less sum (s^2 + (1.1 s)^2), luminance's s
    # the channels' weighted sum (fully correlated), over the pixels that do not see the light.
    scaled_copy(ref, tmp_path / "ref11.exr", 1.1)
    e = relative_rms_said(cli("compare-images", tmp_path / "ref11.exr", ref))
    w = np.array([0.2126, 0.7152, 0.0722])
    seen = px["light"] == 0
    Y = (np.stack([px[c] for c in "RGB"], -1).astype(np.float64) @ w)[seen]
    s = (np.stack([px[f"stderr.{c}"] for c in "RGB"], -1).astype(np.float64) @ w)[seen]
    expected = np.sqrt(max(0.0, np.sum((0.1 * Y) ** 2) - 2.21 * np.sum(s ** 2)) / np.sum(Y ** 2))
    assert abs(e - expected) < 0.0005 and e < 0.1, (e, expected)


@pytest.mark.browser
def test_snapshot_of_the_page_is_near_the_traced_image_and_rest_nearer(baked, tmp_path):
    """The page's hybrid frame of the tiny bake against its traced image: this tiny bake (8^3 grid,
    2 paths per point) and the page's 4 light sets of soft shadows err 15-23 % here (four runs),
    at rest after 8 paths 13-23 % (its own noise counted). The same frame against the reference at
    0.7x must be seen as worse."""
    _, grid, volume, ref = baked
    size = "x".join(map(str, SIZE))
    r = cli("snapshot", grid, volume, "--iso", ISO, "--size", size, "--frames", FRAMES, "-o", tmp_path / "hybrid.exr")
    assert r.returncode == 0, r.stderr
    px, header = exr_channels(tmp_path / "hybrid.exr")
    assert px["R"].shape == (SIZE[1], SIZE[0]) and px["A"].max() > 0
    info, ref_info = json.loads(header["illumgrid"]), json.loads(exr_channels(ref)[1]["illumgrid"])
    assert info["mode"] == "hybrid" and info["frames"] == FRAMES
    assert info["exposure"] == pytest.approx(ref_info["exposure"], rel=1e-5), "worker.ruler.image.page_exposure is the page's"
    r = cli("snapshot", grid, volume, "--iso", ISO, "--size", size, "--frames", FRAMES, "--mode", "rest", "--paths", 8,
            "-o", tmp_path / "rest.exr")
    assert r.returncode == 0, r.stderr
    assert json.loads(exr_channels(tmp_path / "rest.exr")[1]["illumgrid"])["paths"] >= 8
    hybrid = relative_rms_said(cli("compare-images", tmp_path / "hybrid.exr", ref))
    rest = relative_rms_said(cli("compare-images", tmp_path / "rest.exr", ref))
    scaled_copy(ref, tmp_path / "dark.exr", 0.7)
    wrong = relative_rms_said(cli("compare-images", tmp_path / "hybrid.exr", tmp_path / "dark.exr"))
    print(f"\nimage error against the traced image: hybrid {hybrid:.2%}, rest after 8 paths {rest:.2%}; "
          f"hybrid against the reference at 0.7x {wrong:.2%}")
    assert hybrid < 0.3, f"the page's frame errs {hybrid:.1%} against its traced image"
    assert rest < 0.3, f"the page at rest errs {rest:.1%} against its traced image"
    assert wrong > hybrid + 0.1, "a darker reference should be seen by the measure"


def test_image_commands_say_what_is_wrong_in_one_line(baked, tmp_path):
    _, grid, volume, ref = baked
    px, _ = exr_channels(ref)
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION}, {k: px[k][:-2] for k in "RGBA"}) as f:
        f.write(str(tmp_path / "short.exr"))
    (tmp_path / "junk.exr").write_bytes(b"not an image")
    cases = [(("compare-images", tmp_path / "missing.exr", ref), "no such image file"),
             (("compare-images", tmp_path / "short.exr", ref), "one size"),
             (("compare-images", tmp_path / "junk.exr", ref), "not a readable OpenEXR"),
             (("render-image", volume, "--iso", 100, "-o", tmp_path / "x.exr"), "empty"),
             (("render-image", volume, "--iso", ISO, "--size", "64by48", "-o", tmp_path / "x.exr"), "WIDTHxHEIGHT"),
             (("render-image", volume, "--iso", ISO, "--grid", tmp_path / "none.exr", "-o", tmp_path / "x.exr"),
              "no such grid file"),
             (("render-image", volume, "--iso", ISO, "-o", tmp_path / "x.png"), "OpenEXR"),
             (("snapshot", grid, volume, "--iso", ISO, "--mode", "rest", "-o", tmp_path / "x.exr"), "--paths"),
             (("snapshot", tmp_path / "none.exr", volume, "--iso", ISO, "-o", tmp_path / "x.exr"), "no such grid file")]
    for args, said in cases:
        r = cli(*args)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and said in lines[0], (args, r.stderr)
