"""Real-photo detail textures of the generator (dimde_synth.photos): colour only, world-anchored, mip-filtered."""
from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from dimde_cli.synth import main as synth_main
from dimde_infer.errors import DimdeError
from dimde_synth import generate, read_sequence
from dimde_synth.photos import MIP_LEVELS, TILE, _mirror, detail_gain, load_photo_bank
from test_synth import bilinear, depth_agrees, reproject, small

SHARED_CLIP = Path(__file__).resolve().parents[2] / "shared" / "data" / "udacity_carnd_lanelines" / "solidWhiteRight.mp4"


@pytest.fixture(scope="module")
def photo(tmp_path_factory) -> str:
    """A 'photo' with detail at every scale: blurred noise octaves on a grey ramp, BGR PNG 240 x 320."""
    rng = np.random.default_rng(5)
    img = np.full((240, 320), 0.45, np.float32)
    for sigma in (1.0, 3.0, 9.0):
        img += 0.12 * cv2.GaussianBlur(rng.standard_normal((240, 320)).astype(np.float32), (0, 0), sigma) * sigma
    img += np.linspace(0, 0.2, 240, dtype=np.float32)[:, None]
    path = tmp_path_factory.mktemp("photos") / "photo.png"
    cv2.imwrite(str(path), cv2.cvtColor(np.clip(img * 255, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR))
    return str(path)


def test_photos_change_colour_only_and_stay_fixed_to_the_world(photo: str) -> None:
    """With photos: depth and ids identical, colours differ, and a static point keeps its colour from frame
    to frame (the reprojection test of the procedural textures holds with the photo detail on)."""
    cfg = small(scenario="static", frames=3, seed=2)
    plain, textured = generate(cfg), generate(dataclasses.replace(cfg, photos=(photo,)))
    assert np.array_equal(plain.depth, textured.depth) and np.array_equal(plain.dynamic, textured.dynamic)
    changed = np.abs(plain.frames.astype(int) - textured.frames).max(-1) > 2
    assert changed.mean() > 0.3
    for t in range(2):
        inside, u1, v1, z1 = reproject(textured, t)
        ok = depth_agrees(textured, t, inside, u1, v1, z1)
        err = {k: np.median(np.abs(bilinear(s.frames[t + 1], u1, v1) - s.frames[t]).mean(-1)[ok])
               for k, s in (("plain", plain), ("photo", textured))}
        identity = np.abs(textured.frames[t + 1].astype(float) - textured.frames[t]).mean(-1)[ok]
        # within 0.8 grey levels of the procedural textures' own warp error (1.2 against 0.9 here; a tile
        # offset that moved between calls gave 2.5-2.7)
        assert err["photo"] < err["plain"] + 0.8 and err["photo"] < 0.5 * np.median(identity)


def test_photos_are_deterministic_and_the_default_is_procedural(photo: str) -> None:
    """The same config renders the same pixels twice; without photos the bank is not used."""
    cfg = small(seed=7, frames=2, photos=(photo,))
    a, b = generate(cfg), generate(cfg)
    assert np.array_equal(a.frames, b.frames)
    assert list(a.meta["config"]["photos"]) == [photo]


def test_detail_gain_samples_texels_and_fades_past_the_coarsest_mip(photo: str) -> None:
    """A pixel finer than a texel reads its texel (exp(strength x value)); one wider than the coarsest mip
    level gets no detail (gain 1); between, the detail's spread shrinks as the footprint grows."""
    bank = load_photo_bank((photo,))
    n = 2000
    rng = np.random.default_rng(1)
    ix, iy = rng.integers(0, TILE, n), rng.integers(0, TILE, n)
    tile = rng.integers(0, bank.n_ground, n).astype(np.int32)
    texel = np.full(n, 0.02, np.float32)
    strength = np.full(n, 0.3, np.float32)
    u, v = (ix * 0.02).astype(np.float32), (iy * 0.02).astype(np.float32)
    fine = detail_gain(bank.ground, tile, u, v, np.full(n, 0.001, np.float32), texel, strength)
    expect = np.exp(0.3 * bank.ground[0][tile * TILE + iy, ix])
    assert np.allclose(fine, expect, rtol=1e-4)
    coarse = detail_gain(bank.ground, tile, u, v, np.full(n, 0.02 * 2 ** (MIP_LEVELS + 1), np.float32), texel, strength)
    assert np.allclose(coarse, 1.0)
    spreads = [np.log(detail_gain(bank.ground, tile, u, v, np.full(n, 0.02 * 2 ** k, np.float32), texel, strength)).std()
               for k in range(MIP_LEVELS)]
    assert all(a > b for a, b in zip(spreads, spreads[1:]))
    assert 0.2 < spreads[0] < 0.4      # unit-std tiles at strength 0.3


def test_mirror_folds_continuously_into_the_tile() -> None:
    """Texel coordinates fold into [0, size - 1], mirrored at the edges with period 2 x size (the edge texel
    twice): continuous, seamless."""
    x = np.linspace(-300, 300, 60001, dtype=np.float32)
    m = _mirror(x, 128)
    assert m.min() >= 0 and m.max() <= 127
    assert np.abs(np.diff(m)).max() <= 0.011
    assert np.allclose(_mirror(np.float32([0.0, 5.5, 127.0, 128.0, 131.0, 256.0]), 128), [0.0, 5.5, 127.0, 127.0, 124.0, 0.0])


def test_mip_levels_show_the_same_detail_far_from_the_origin(photo: str) -> None:
    """Level 1 at a point is level 0 averaged there, near the origin and thousands of texels away (levels
    that drift apart would blend unrelated detail, and a static point's colour would change with its
    footprint as the camera approaches)."""
    bank = load_photo_bank((photo,))
    for offset in (0.0, 1500.0, 12345.0):
        x = offset + np.arange(0, 400, 0.25, dtype=np.float32)
        y = np.full_like(x, 37.3)
        n = x.size
        args = (np.full(n, 1, np.int32), x, y)
        one, tex = np.ones(n, np.float32), np.ones(n, np.float32)
        level0 = np.log(detail_gain(bank.ground, *args, np.full(n, 1.0, np.float32), tex, one))
        level1 = np.log(detail_gain(bank.ground, *args, np.full(n, 2.0, np.float32), tex, one))
        smoothed = cv2.blur(level0[None], (9, 1))[0]          # 2 texels of 0.25 steps, as level 1 averages
        assert np.corrcoef(smoothed, level1)[0, 1] > 0.9, offset


def test_the_bank_is_the_same_in_another_process(photo: str, tmp_path: Path) -> None:
    """A fresh process cuts the same tiles (the stream's worker processes render what the files hold)."""
    out = tmp_path / "bank.npy"
    code = ("import sys, numpy as np; from dimde_synth.photos import load_photo_bank; "
            "np.save(sys.argv[2], load_photo_bank((sys.argv[1],)).upright[0])")
    subprocess.run([sys.executable, "-c", code, photo, str(out)], check=True)
    assert np.array_equal(np.load(out), load_photo_bank((photo,)).upright[0])


def test_bad_photo_sources_are_refused_before_any_output(tmp_path: Path, photo: str) -> None:
    """A missing or unreadable source (alone or among good ones): one line and exit 2, no output folder."""
    (tmp_path / "notes.txt").write_text("not an image")
    for bad in (tmp_path / "missing", tmp_path / "notes.txt"):
        out = tmp_path / "out"
        res = CliRunner().invoke(synth_main, ["--out", str(out), "--frames", "2", "--size", "64x32",
                                              "--photos", str(bad), "--no-progress"])
        assert res.exit_code == 2 and res.output.startswith("error: photo texture source") and not out.exists()
    with pytest.raises(DimdeError, match="photo texture source .*notes.txt"):
        load_photo_bank((photo, str(tmp_path / "notes.txt")))     # one bad source among good ones
    res = CliRunner().invoke(synth_main, ["--out", str(tmp_path / "o"), "--photos", "", "--no-progress"])
    assert res.exit_code == 2 and "empty" in res.output and not (tmp_path / "o").exists()
    for bad in ("one/path", None, Path("p")):
        with pytest.raises(DimdeError, match="photos must be a list"):
            small(photos=bad)



def test_cli_photos_option(tmp_path: Path, photo: str) -> None:
    """dimde-synth --photos writes a sequence whose meta records the sources."""
    res = CliRunner().invoke(synth_main, ["--out", str(tmp_path / "s"), "--frames", "2", "--size", "64x32",
                                          "--photos", photo, "--no-progress"])
    assert res.exit_code == 0, res.output
    assert read_sequence(tmp_path / "s").meta["config"]["photos"] == [photo]


@pytest.mark.skipif(not SHARED_CLIP.is_file(), reason="needs ../shared/data (the Udacity clip)")
def test_bank_from_a_real_clip() -> None:
    """A real dash-cam clip gives full ground and upright tile sets (its frames are not blank)."""
    bank = load_photo_bank((str(SHARED_CLIP),))
    assert bank.n_ground == bank.n_upright == 48
    assert abs(float(bank.ground[0].std()) - 1.0) < 0.1
