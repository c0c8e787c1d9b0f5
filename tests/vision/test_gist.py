"""gist: shape and normalisation, invariances, the Gabor bank, and the fast path.

Truth: a brute-force numpy transcription of the reference ``prefilt.m`` and
``gistGabor.m`` (every filter at full resolution, ``np.fft``), synthetic gratings
whose frequency and orientation we choose, and seeded textured scenes.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from app.errors import InvalidImage
from app.vision import gist
from tests.utils import scenes


def _dist(a: np.ndarray, b: np.ndarray, config: gist.GistConfig = gist.GistConfig()) -> float:
    return float(np.linalg.norm(gist.gist(a, config) - gist.gist(b, config)))


@pytest.fixture(scope="module")
def panorama() -> np.ndarray:
    return scenes.place_texture(5, (1400, 480))


def _brute_prefilter(image: np.ndarray, fc: float = 4.0) -> np.ndarray:
    """``prefilt.m`` in float64 numpy, on the same square FFT grid as the library."""
    w = 5
    x = np.pad(np.log1p(image.astype(np.float64)), w, mode="symmetric")
    n = cv2.getOptimalDFTSize(max(x.shape))
    n += n % 2
    x = np.pad(x, ((0, n - x.shape[0]), (0, n - x.shape[1])), mode="symmetric")
    k = np.fft.fftfreq(n, 1.0 / n)
    fx, fy = np.meshgrid(k, k)
    gf = np.exp(-(fx**2 + fy**2) / (fc / math.sqrt(math.log(2))) ** 2)
    out = x - np.real(np.fft.ifft2(np.fft.fft2(x) * gf))
    local = np.sqrt(np.abs(np.fft.ifft2(np.fft.fft2(out**2) * gf)))
    out = out / (0.2 + local)
    return out[w : w + image.shape[0], w : w + image.shape[1]]


def _brute_gist(image: np.ndarray, config: gist.GistConfig) -> np.ndarray:
    """``gistGabor.m``: every filter at full resolution, raw (unnormalised) block means."""
    filtered = _brute_prefilter(gist.prepare(image, config), config.prefilter_fc)
    be, size, b = config.boundary, config.image_size, config.blocks
    spectrum = np.fft.fft2(np.pad(filtered, be, mode="symmetric"))
    bank = gist.gabor_bank(config)
    rows = []
    for transfer in bank.transfer:
        magnitude = np.abs(np.fft.ifft2(spectrum * transfer))[be : be + size, be : be + size]
        rows.append(magnitude.reshape(b, size // b, b, size // b).mean(axis=(1, 3)).ravel())
    return np.concatenate(rows)


@pytest.mark.parametrize("shape", [(480, 640), (480, 640, 3), (720, 1280, 3), (97, 411), (100, 100, 1)])
def test_shape_dtype_and_unit_norm(shape):
    rng = np.random.default_rng(0)
    texture = scenes.place_texture(1, (shape[1], shape[0]))
    image = texture if len(shape) == 2 else np.repeat(texture[:, :, None], shape[2], axis=2)
    image = np.clip(image.astype(np.int16) + rng.integers(-3, 4, image.shape), 0, 255).astype(np.uint8)
    descriptor = gist.gist(image)
    assert descriptor.shape == (512,) and descriptor.dtype == np.float32
    assert gist.descriptor_size() == 512
    assert np.all(descriptor >= 0)
    assert np.linalg.norm(descriptor) == pytest.approx(1.0, abs=1e-5)
    raw = gist.gist(image, gist.GistConfig(normalize=False))
    np.testing.assert_allclose(raw / np.linalg.norm(raw), descriptor, atol=1e-6)


def test_identical_images_give_distance_zero_and_colour_matches_gray():
    gray = scenes.place_texture(2)
    assert _dist(gray, gray.copy()) == 0.0
    bgr = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    np.testing.assert_allclose(gist.gist(bgr), gist.gist(gray), atol=1e-6)


def test_constant_image_gives_zeros():
    descriptor = gist.gist(np.full((120, 160), 77, np.uint8))
    assert descriptor.shape == (512,) and not descriptor.any()


def test_small_changes_are_small_and_other_scenes_are_far(panorama):
    frame = panorama[:, 100:740]
    rng = np.random.default_rng(3)
    brighter = np.clip(frame * 0.8 + 20, 0, 255).astype(np.uint8)
    noisy = np.clip(frame + rng.normal(0, 3, frame.shape), 0, 255).astype(np.uint8)
    # Exposure and sensor noise barely move it (the 0..255 stretch undoes a gain).
    assert _dist(frame, brighter) < 0.02
    assert _dist(frame, noisy) < 0.02
    # A 16-pixel pan (2.5 % of the width) is well under the key-frame threshold...
    shifted = _dist(frame, panorama[:, 116:756])
    assert shifted < 0.15
    # ...and distance grows with the pan.
    far_pan = _dist(frame, panorama[:, 420:1060])
    assert shifted < _dist(frame, panorama[:, 164:804]) < far_pan
    # Other scenes are far above it, close to the sqrt(2) ceiling of unit vectors.
    others = [_dist(frame, scenes.place_texture(seed)) for seed in range(6, 12)]
    assert min(others) > 0.45 and max(others) < math.sqrt(2)


def test_prefilter_matches_reference_transcription():
    square = gist.prepare(scenes.place_texture(4))
    np.testing.assert_allclose(gist.prefilter(square), _brute_prefilter(square), atol=1e-4)


@pytest.mark.parametrize(
    "config",
    [gist.GistConfig(normalize=False), gist.GistConfig(normalize=False, image_size=256, boundary=32)],
    ids=["128", "256"],
)
def test_fast_gabor_path_matches_full_resolution(config):
    image = scenes.place_texture(8)
    exact = _brute_gist(image, config)
    fast = gist.gist(image, config)
    # Strided windows are used for the coarse scales...
    assert {w.stride for w in gist.gabor_bank(config).windows} - {1}
    # ...and stay within 1 % of every full-resolution block mean, far below any
    # distance that matters once normalised.
    np.testing.assert_allclose(fast, exact, rtol=1e-2, atol=1e-4 * exact.max())
    assert np.linalg.norm(fast / np.linalg.norm(fast) - exact / np.linalg.norm(exact)) < 2e-3
    full = gist.gist(image, gist.GistConfig(**{**config.__dict__, "support_tol": 0.0}))
    np.testing.assert_allclose(full, exact, rtol=1e-4, atol=1e-6)


def test_gabor_bank_has_32_filters_peaking_where_declared():
    config = gist.GistConfig()
    bank = gist.gabor_bank(config)
    n = config.image_size + 2 * config.boundary
    assert bank.transfer.shape == (32, n, n)
    np.testing.assert_allclose(bank.frequencies, np.repeat(0.3 / 1.85 ** np.arange(4), 8))
    np.testing.assert_allclose(bank.orientations, np.tile(np.arange(8) * np.pi / 8, 4))
    k = np.fft.fftfreq(n, 1.0 / n)
    for g, f0, theta in zip(bank.transfer, bank.frequencies, bank.orientations):
        ky, kx = np.unravel_index(int(np.argmax(g)), g.shape)
        # The peak bin is the grid point nearest f0 * n * (cos, sin).
        assert abs(k[kx] - f0 * n * math.cos(theta)) <= 1.0
        assert abs(k[ky] - f0 * n * math.sin(theta)) <= 1.0
        assert g.max() == pytest.approx(1.0, abs=0.05)
    assert gist.gabor_bank(config) is bank  # cached per size


@pytest.mark.parametrize("scale", [0, 1, 2, 3])
@pytest.mark.parametrize("orientation", range(8))
def test_grating_excites_the_filter_of_its_frequency_and_orientation(scale, orientation):
    config = gist.GistConfig(normalize=False)
    size = config.image_size
    f0 = 0.3 / 1.85**scale
    theta = math.pi * orientation / 8
    y, x = np.mgrid[0:size, 0:size].astype(np.float64)
    grating = 128 + 100 * np.cos(2 * math.pi * f0 * (x * math.cos(theta) + y * math.sin(theta)))
    energy = gist.gist(grating.astype(np.uint8), config).reshape(32, 16).sum(axis=1)
    best = int(np.argmax(energy))
    assert best == 8 * scale + orientation, (best, energy.round(3))
    # Within its scale, the orientation tuning is sharp.
    own = energy[8 * scale : 8 * scale + 8]
    assert own[orientation] > 2 * np.delete(own, orientation).max()


def test_batch_matches_singles_and_empty_gives_empty():
    images = [scenes.place_texture(s, (320 + 40 * s, 240)) for s in range(3)]
    batch = gist.gist_batch(images)
    assert batch.shape == (3, 512) and batch.dtype == np.float32
    np.testing.assert_array_equal(batch, np.stack([gist.gist(i) for i in images]))
    empty = gist.gist_batch([])
    assert empty.shape == (0, 512) and empty.dtype == np.float32


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((0, 10), np.uint8),
        np.zeros((10, 10), np.float32),
        np.zeros((10, 10, 2), np.uint8),
        np.zeros((2, 10, 10, 3), np.uint8),
        [[1, 2], [3, 4]],
    ],
    ids=["empty", "float", "two-channel", "4-d", "list"],
)
def test_bad_images_raise_invalid_image(bad):
    with pytest.raises(InvalidImage):
        gist.gist(bad)


def test_config_rejects_sizes_the_grid_cannot_hold():
    with pytest.raises(ValueError):
        gist.GistConfig(image_size=130, blocks=4)


def test_prepare_crops_in_source_pixels_before_resizing():
    """The centre square of the frame, resized: a 3 x 60000 frame costs a 3 x 3 crop, where
    resizing its short side first would have made a 128 x 2.56M image to crop from."""
    rng = np.random.default_rng(3)
    thin = rng.integers(0, 256, (3, 60_000), dtype=np.uint8)
    square = cv2.resize(thin[:, 29_998:30_001], (128, 128), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    low, high = float(square.min()), float(square.max())
    np.testing.assert_allclose(gist.prepare(thin), (square - low) * (255.0 / (high - low)), atol=1e-3)
    wide = rng.integers(0, 256, (480, 640), dtype=np.uint8)
    crop = cv2.resize(wide[:, 80:560], (128, 128), interpolation=cv2.INTER_AREA).astype(np.float32)
    low, high = float(crop.min()), float(crop.max())
    np.testing.assert_allclose(gist.prepare(wide), (crop - low) * (255.0 / (high - low)), atol=1e-3)


def test_bgra_image_is_its_bgr_luminance():
    """A decoder may hand over BGRA (a PNG with alpha, a capture backend): its GIST is the
    BGR image's, luminance weighted, whatever the alpha channel holds."""
    texture = scenes.place_texture(3, (320, 240))
    bgr = np.dstack([texture, np.roll(texture, 37, axis=1), 255 - texture])
    alpha = np.random.default_rng(5).integers(0, 256, texture.shape, dtype=np.uint8)
    bgra = np.dstack([bgr, alpha])
    np.testing.assert_allclose(gist.gist(bgra), gist.gist(bgr), atol=1e-6)


def test_gabor_transfer_functions_are_the_reference_create_gabor():
    """``createGabor.m``, transcribed: exp(-10 * 0.35 * (fr / n / f0 - 1)^2 - 2 * (16 or^2 / 32^2) * pi * tr^2),
    f0 = 0.3 / 1.85^scale, with this module's orientation sign (tr = angle - theta). The
    brute-force GIST above reuses the bank, so the bank's own constants are checked here."""
    config = gist.GistConfig()
    n = config.image_size + 2 * config.boundary
    k = np.fft.fftfreq(n, 1.0 / n)
    fx, fy = np.meshgrid(k, k)
    fr, t = np.sqrt(fx**2 + fy**2), np.arctan2(fy, fx)
    expected = []
    for scale, n_orient in enumerate(config.orientations_per_scale):
        for j in range(n_orient):
            tr = t - math.pi * j / n_orient
            tr = tr + 2 * math.pi * (tr < -math.pi) - 2 * math.pi * (tr > math.pi)
            f0 = 0.3 / 1.85**scale
            expected.append(
                np.exp(-10 * 0.35 * (fr / n / f0 - 1) ** 2 - 2 * (16 * n_orient**2 / 32**2) * math.pi * tr**2)
            )
    np.testing.assert_allclose(gist.gabor_bank(config).transfer, np.stack(expected), rtol=0, atol=1e-6)
