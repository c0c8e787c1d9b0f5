"""GIST: a global descriptor of a whole image's spatial envelope (Oliva and Torralba 2001).

It follows the authors' reference implementation (``LMgist.m``: ``prefilt``,
``createGabor``, ``gistGabor``) with its default parameters except the image size
(128 instead of 256, see ``GistConfig``):

1. grayscale; resize so the short side is ``image_size`` and crop the centre square
   (``imresizecrop``), then stretch the intensities to 0..255;
2. prefilter: ``log(1 + I)``, whitening (subtract a Gaussian low-pass with
   ``fc = 4`` cycles per image) and local contrast normalisation
   (divide by ``0.2 + `` the low-passed local standard deviation);
3. a bank of 4 scales x 8 orientations of Gabor transfer functions applied in the
   frequency domain, on the image mirrored by ``boundary`` pixels on each side;
4. the magnitude of each response averaged over a 4 x 4 grid of blocks:
   32 filters x 16 blocks = 512 values.

Then, unlike the reference (which returns the raw averages), the vector is scaled
to unit L2 length; see ``GistConfig.normalize`` for why.

Speed: the coarse-scale filters only pass low frequencies, so their responses are
band-limited and are computed exactly at fewer points: the spectrum is shifted by
the filter's (integer) centre frequency, cropped to a small square and inverted at
that size. The shift multiplies the response by a unit-modulus phase, so its
magnitude at the sampled points is exact up to the Gaussian tails dropped below
``support_tol``; only the block average is then taken over a subsampled grid.
With ``support_tol=0`` every filter runs at full resolution (the reference method).

Differences from ``LMgist.m``, none of which matters for distances between frames of
one camera: luminance (``cv2.cvtColor``) instead of the channel mean; OpenCV's area
resize instead of MATLAB's bilinear ``imresize``; the prefilter's padded grid is
rounded up to a fast FFT size (270 instead of 266 at 256 px); the filter bank's
orientation sign is flipped so filter ``j`` peaks at frequency angle ``+theta_j``;
the descriptor is ordered filter-major, then block row-major (y, then x).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from app.errors import InvalidImage

__all__ = ["GistConfig", "GaborBank", "gabor_bank", "prepare", "prefilter", "gist", "gist_batch", "descriptor_size"]


@dataclass(frozen=True)
class GistConfig:
    """GIST settings; the defaults are the reference implementation's 512-d descriptor.

    ``image_size``: the square side images are analysed at. 128, not the reference's
    256: the filters are defined in cycles per pixel, so at 128 the bank covers
    coarser structure (6 to 38 cycles per image instead of 12 to 77), which is what
    separates scenes; and it costs about a quarter (about 4 ms against 14 ms a
    640x480 frame here, ``experiments/gist_speed.py``).
    ``orientations_per_scale``: orientations of each scale, finest scale first.
    ``blocks``: the response magnitudes are averaged over ``blocks x blocks`` cells.
    ``prefilter_fc``: whitening cut-off in cycles per image (reference: 4).
    ``boundary``: mirrored border added before the Gabor filtering, in pixels
    (reference: 32 at 256; the same eighth of the image at 128), so the FFT's wrap-around does not leak one edge into the other.
    ``support_tol``: transfer-function values below this fraction of the peak are
    treated as zero when choosing how coarsely a filter's response may be sampled
    (0 = every filter at full resolution, the exact reference method).
    ``normalize``: scale the descriptor to unit L2 length. The paper that sets the
    key-frame threshold (MICA, Nguyen et al. 2014) gives a Euclidean distance of
    0.25 without saying how GIST was scaled. Raw reference GIST is of the same
    order (norm 0.7 to 2.1, median 1.3, on ie-tower-dev frames at 128 px), but its
    norm follows how busy the frame is, so raw distances mix "the scene changed"
    with "the scene got busier". On unit vectors the Euclidean distance is ``sqrt(2 - 2 cos)``: 0 for
    identical frames, fixed in scale, at most ``sqrt(2)`` because every entry is
    non-negative, so a single threshold means the same thing in every building.
    An all-zero descriptor (a blank frame) stays all zeros.
    """

    image_size: int = 128
    orientations_per_scale: tuple[int, ...] = (8, 8, 8, 8)
    blocks: int = 4
    prefilter_fc: float = 4.0
    boundary: int = 16
    support_tol: float = 1e-3
    normalize: bool = True

    def __post_init__(self) -> None:
        if self.image_size < 16 or self.image_size % self.blocks:
            raise ValueError(f"image_size must be >= 16 and a multiple of blocks ({self.blocks})")
        if self.blocks < 1 or self.boundary < 0 or not self.orientations_per_scale:
            raise ValueError("blocks must be >= 1, boundary >= 0 and there must be at least one scale")
        if not 0.0 <= self.support_tol < 1.0:
            raise ValueError("support_tol must be in [0, 1)")


def descriptor_size(config: GistConfig = GistConfig()) -> int:
    """Length of the descriptor: filters x blocks^2 (512 by default)."""
    return sum(config.orientations_per_scale) * config.blocks * config.blocks


@dataclass(frozen=True)
class _Window:
    """How one filter is applied: gather ``rows x cols`` of the spectrum, multiply, invert.

    ``rows``/``cols``: (m,) int64 spectrum indices, or None for the whole spectrum.
    ``transfer``: the filter values with the 1/n^2 of the inverse DFT folded in:
    (n, n, 2) float32 (the same value for re and im) for the whole spectrum, or
    (m, m) complex64 for a window, with the phase that centres the samples in their cells. ``stride``: the response is sampled every ``stride`` pixels.
    """

    rows: np.ndarray | None
    cols: np.ndarray | None
    transfer: np.ndarray
    stride: int


@dataclass(frozen=True)
class GaborBank:
    """Gabor transfer functions on an ``n x n`` frequency grid (DFT order, DC at [0, 0]).

    ``transfer``: (F, n, n) float32, peak value 1. ``frequencies``: (F,) float64 peak
    radial frequency in cycles per pixel (0.3 / 1.85^scale). ``orientations``: (F,)
    float64 peak angle in radians of the frequency vector (kx, ky) in image axes
    (x right, y down): filter ``j`` responds to stripes whose intensity varies along
    that direction, i.e. stripes at ``theta + pi/2``. ``scales``: (F,) int64.
    """

    n: int
    transfer: np.ndarray
    frequencies: np.ndarray
    orientations: np.ndarray
    scales: np.ndarray
    windows: tuple[_Window, ...] = field(repr=False)


def _frequency_grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    k = np.fft.fftfreq(n, 1.0 / n)  # integer bins in DFT order
    fx, fy = np.meshgrid(k, k)  # fx along columns (x), fy along rows (y)
    return fx, fy


@lru_cache(maxsize=8)
def _bank(n: int, orientations_per_scale: tuple[int, ...], support_tol: float, strides: tuple[int, ...]) -> GaborBank:
    fx, fy = _frequency_grid(n)
    radius = np.sqrt(fx**2 + fy**2) / n  # cycles per pixel
    angle = np.arctan2(fy, fx)
    transfers, freqs, thetas, scales = [], [], [], []
    for scale, n_orient in enumerate(orientations_per_scale):
        f0 = 0.3 / 1.85**scale
        angular = 16.0 * n_orient**2 / 32.0**2  # 1 for 8 orientations: ~16 degrees wide
        for j in range(n_orient):
            theta = math.pi * j / n_orient
            dt = np.angle(np.exp(1j * (angle - theta)))  # wrapped to (-pi, pi]
            g = np.exp(-10.0 * 0.35 * (radius / f0 - 1.0) ** 2 - 2.0 * angular * math.pi * dt**2)
            transfers.append(g.astype(np.float32))
            freqs.append(f0)
            thetas.append(theta)
            scales.append(scale)
    transfer = np.stack(transfers)
    windows = tuple(_window(g, n, support_tol, strides) for g in transfer)
    transfer.setflags(write=False)
    return GaborBank(n, transfer, np.array(freqs), np.array(thetas), np.array(scales, np.int64), windows)


def _window(g: np.ndarray, n: int, support_tol: float, strides: tuple[int, ...]) -> _Window:
    """The smallest spectrum square (centred on the filter's peak) holding its support."""
    full = _Window(None, None, np.repeat((g / float(n * n)).astype(np.float32)[:, :, None], 2, axis=2), 1)
    if support_tol <= 0.0:
        return full
    support = np.nonzero(g > support_tol * float(g.max()))
    peak = np.unravel_index(int(np.argmax(g)), g.shape)
    centres, spans = [], []
    for on_axis, at in zip(support, peak):
        p = int(at) if at < n // 2 else int(at) - n
        offsets = (on_axis - p + n // 2) % n - n // 2  # signed distance from the peak, wrapped
        lo, hi = int(offsets.min()), int(offsets.max())
        # Centre on the middle of the support, not the peak: the radial profile is skewed.
        mid = (lo + hi) // 2
        centres.append(p + mid)
        spans.append((lo - mid, hi - mid))
    for stride in sorted(strides, reverse=True):
        m = n // stride
        if m >= n:
            break
        # Twice the support: |r|^2 has twice the bandwidth of r, so it is then sampled
        # without aliasing and the block means of |r| stay within ~1% of full resolution.
        if all(2 * lo >= -(m // 2) and 2 * hi <= m - m // 2 - 1 for lo, hi in spans):
            q = np.fft.fftfreq(m, 1.0 / m).astype(np.int64)
            rows = (centres[0] + q) % n
            cols = (centres[1] + q) % n
            # Sample the middle of each stride x stride cell, not its corner: a corner
            # grid shifts every block by (stride - 1) / 2 pixels, a few % of its mean.
            k = (centres[0] + q).astype(np.float64), (centres[1] + q).astype(np.float64)
            shift = (stride - 1) / 2.0
            phase = np.exp(2j * np.pi * shift * (k[0][:, None] + k[1][None, :]) / n)
            transfer = (g[np.ix_(rows, cols)] * phase / float(n * n)).astype(np.complex64)
            return _Window(rows, cols, transfer, stride)
    return full


def _strides(config: GistConfig) -> tuple[int, ...]:
    """Sampling strides that keep the crop and every block on the coarse grid."""
    n = config.image_size + 2 * config.boundary
    step = (
        math.gcd(config.boundary, config.image_size // config.blocks)
        if config.boundary
        else config.image_size // config.blocks
    )
    return tuple(s for s in range(1, step + 1) if step % s == 0 and n % s == 0 and n // s >= 8)


def gabor_bank(config: GistConfig = GistConfig()) -> GaborBank:
    """The (cached) filter bank for ``config``, on the padded grid ``image_size + 2 * boundary``."""
    n = config.image_size + 2 * config.boundary
    return _bank(n, tuple(config.orientations_per_scale), float(config.support_tol), _strides(config))


def _check_image(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise InvalidImage("GIST expects a uint8 image array")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    elif image.ndim != 2:
        raise InvalidImage(f"GIST expects an (H, W) or (H, W, 3) image, got shape {image.shape}")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise InvalidImage("GIST got an empty image")
    return image


def prepare(image: np.ndarray, config: GistConfig = GistConfig()) -> np.ndarray:
    """(H, W) or (H, W, 3) BGR uint8 -> (S, S) float32 in 0..255, S = ``image_size``.

    Centre-cropped to a square and resized to S x S (keeping the aspect ratio, so
    the filters' orientations mean the same on every frame), then
    stretched so the darkest pixel is 0 and the brightest 255: a global gain or
    offset in exposure does not change the descriptor. A constant image gives zeros.
    Raises ``InvalidImage`` for anything but a non-empty uint8 image.
    """
    gray = _check_image(image)
    size = config.image_size
    height, width = gray.shape
    # Cropped in source pixels before resizing: resizing a 40000x1 video frame's short side
    # to S first would allocate a 5-megapixel row of S lines just to keep S columns of it.
    side = min(height, width)
    top, left = (height - side) // 2, (width - side) // 2
    crop = gray[top : top + side, left : left + side]
    interpolation = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    square = cv2.resize(crop, (size, size), interpolation=interpolation).astype(np.float32)
    low, high = float(square.min()), float(square.max())
    if high <= low:
        return np.zeros((size, size), np.float32)
    return (square - low) * np.float32(255.0 / (high - low))


@lru_cache(maxsize=8)
def _prefilter_gaussian(n: int, fc: float) -> np.ndarray:
    """The Gaussian low-pass ``exp(-f^2 / s1^2)`` (f in bins) as an (n, n) float32 CCS spectrum.

    OpenCV's real DFT packs a real image's spectrum as CCS; the transfer function is
    real and symmetric, so its own CCS packing (the real DFT of its real inverse)
    lets ``cv2.mulSpectrums`` filter with real DFTs, about half the complex cost.
    """
    fx, fy = _frequency_grid(n)
    s1 = fc / math.sqrt(math.log(2.0))
    transfer = np.exp(-(fx**2 + fy**2) / s1**2)
    kernel = np.real(np.fft.ifft2(transfer)).astype(np.float32)
    packed = cv2.dft(kernel)
    packed.setflags(write=False)
    return packed


def _lowpass(image: np.ndarray, packed: np.ndarray) -> np.ndarray:
    spectrum = cv2.mulSpectrums(cv2.dft(image), packed, 0)
    return cv2.idft(spectrum, flags=cv2.DFT_SCALE | cv2.DFT_REAL_OUTPUT)


def prefilter(image: np.ndarray, fc: float = 4.0) -> np.ndarray:
    """Whitening and local contrast normalisation: (S, S) float32 -> (S, S) float32.

    ``image`` holds intensities in 0..255 (``prepare``'s output). As ``prefilt.m``:
    the log image minus its Gaussian low-pass (``fc`` cycles per image), divided by
    0.2 plus the low-passed local standard deviation, computed on the image mirrored
    by 5 pixels (then on a square FFT grid) to tame the borders.
    """
    pad = 5
    height, width = image.shape
    logged = np.log1p(np.asarray(image, np.float32))
    logged = cv2.copyMakeBorder(logged, pad, pad, pad, pad, cv2.BORDER_REFLECT)
    n = cv2.getOptimalDFTSize(max(logged.shape))
    n += n % 2
    logged = cv2.copyMakeBorder(logged, 0, n - logged.shape[0], 0, n - logged.shape[1], cv2.BORDER_REFLECT)
    gf = _prefilter_gaussian(n, float(fc))
    whitened = logged - _lowpass(logged, gf)
    local_std = np.sqrt(np.abs(_lowpass(whitened * whitened, gf)))
    out = whitened / (np.float32(0.2) + local_std)
    return np.ascontiguousarray(out[pad : pad + height, pad : pad + width], np.float32)


def _gabor_block_means(filtered: np.ndarray, config: GistConfig) -> np.ndarray:
    """(S, S) float32 prefiltered -> (F, blocks, blocks) float32 mean response magnitudes."""
    bank = gabor_bank(config)
    be, size, blocks = config.boundary, config.image_size, config.blocks
    padded = cv2.copyMakeBorder(filtered, be, be, be, be, cv2.BORDER_REFLECT) if be else filtered
    spectrum = cv2.dft(np.ascontiguousarray(padded), flags=cv2.DFT_COMPLEX_OUTPUT)  # (n, n, 2) float32
    spectrum_c = spectrum.view(np.complex64)[:, :, 0]
    out = np.empty((len(bank.windows), blocks, blocks), np.float32)
    for i, win in enumerate(bank.windows):
        if win.rows is None:
            product = cv2.multiply(spectrum, win.transfer)  # OpenCV's SIMD loop: ~3x numpy here
        else:
            assert win.cols is not None  # a window has both rows and cols, the whole spectrum neither
            part = spectrum_c[win.rows[:, None], win.cols[None, :]] * win.transfer
            product = part.view(np.float32).reshape(*part.shape, 2)
        response = cv2.idft(product)  # unscaled: the 1/n^2 is in the transfer
        s = win.stride
        lo, hi = be // s, (be + size) // s
        magnitude = np.abs(response[lo:hi, lo:hi].view(np.complex64)[:, :, 0])
        cell = size // s // blocks
        out[i] = magnitude.reshape(blocks, cell, blocks, cell).mean(axis=(1, 3))
    return out


def gist(image: np.ndarray, config: GistConfig = GistConfig()) -> np.ndarray:
    """GIST of one image: (H, W) gray or (H, W, 3) BGR uint8 -> (D,) float32, D = 512.

    Unit L2 norm when ``config.normalize`` (the default), so the Euclidean distance
    between two descriptors lies in [0, sqrt(2)]; a constant image gives zeros.
    Raises ``InvalidImage`` for a non-uint8, empty or wrongly shaped array.
    """
    square = prepare(image, config)
    filtered = prefilter(square, config.prefilter_fc)
    descriptor = _gabor_block_means(filtered, config).reshape(-1)
    if config.normalize:
        norm = float(np.linalg.norm(descriptor))
        if norm > 1e-12:
            descriptor /= np.float32(norm)
        else:
            descriptor[:] = 0.0
    return descriptor


def gist_batch(images: Iterable[np.ndarray], config: GistConfig = GistConfig()) -> np.ndarray:
    """GIST of several images (any sizes): each (H, W) or (H, W, 3) uint8 -> (N, D) float32.

    An empty iterable gives a (0, D) array. Runs serially: callers parallelise.
    """
    rows = [gist(image, config) for image in images]
    if not rows:
        return np.zeros((0, descriptor_size(config)), np.float32)
    return np.stack(rows)
