"""Monocular visual odometry of a walk: headings, a path and the edges between places.

Consecutive frames of a walk (the sampled frames of a video, or the stills of a
``files`` walk) are matched on upright SIFT (``app.vision.features``) and their
relative pose comes from the essential matrix (``cv2.findEssentialMat``, MAGSAC or
RANSAC, then ``cv2.recoverPose``). The camera intrinsics default to a phone's: the
long side of the frame spans ``OdometryConfig.fov_degrees``.

Rotation is what turns need, and what a monocular camera measures well. Translation
has no scale, and between frames 0.5 s apart its direction is noisy, so the path is
built from the headings: during an interval the walker is taken to move along the
camera's heading, at a constant pace, when the frames show parallax (the matches
that the rotation alone does not explain), and to stand when they do not. The scale
then comes from the step count (the walk's moving time shares out the counted steps)
or from the mapper's cadence and step length.

A pair with too little parallax for the essential matrix (standing, looking around)
is bridged by the rotation alone, from the homography ``K R K^-1`` of a pure rotation;
a pair with too few matches even for that (a blank wall, motion blur, a turn too fast
for the frames to overlap) is lost. A later frame that overlaps the frame before the
loss, or the one before that (which saw further ahead), closes the gap. A run of lost
pairs left inside a turn, between textured frames, is swept: each pair turned by at
least the camera's horizontal field of view, which it is given. Any other lost pair
turns at the rate of its neighbouring pairs (none when they are lost too). The
proposal marks lost and swept spans as unsure.

Frames: camera x right, y down, z forward. The map is the ground plane seen from
above with x to the east and y to the north, counter-clockwise angles positive (as
``app.navigation.instructions`` reads ``x``/``y``): the first frame looks north
(heading 90 degrees) from the origin, a positive heading change is a left turn.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from app.errors import InvalidInput
from app.vision import features as feats

__all__ = [
    "OdometryConfig",
    "Intrinsics",
    "PairMotion",
    "Track",
    "Visit",
    "PlaceFix",
    "EdgeProposal",
    "Proposal",
    "default_intrinsics",
    "relative_motion",
    "Odometer",
    "track_of",
    "swept",
    "propose",
    "Similarity",
    "fit_layout",
    "locate",
    "angle_difference",
]

MOTION_KINDS = ("pose", "rotation", "lost", "closed", "swept")
# Pairs whose rotation was not measured: the edges across them are unsure.
UNSURE_KINDS = ("lost", "swept")


@dataclass(frozen=True)
class OdometryConfig:
    """Tuned constants of the odometry (see ``bench/odometry.py`` for the figures).

    ``fov_degrees``: field of view across the frame's long side when no focal length is
    given: 65 degrees is a phone's main camera filming landscape (portrait: the long side
    is the vertical one, so the same focal length results).
    ``long_side``: frames are analysed with their long side at this many pixels.
    ``min_gap_s``: frames closer than this to the last one used are skipped, so a 30 fps
    video is read at about the rate the service samples (2 fps), where walking gives
    ample parallax and a turn still overlaps from frame to frame.
    ``ratio``: Lowe's ratio test on RootSIFT. ``min_inliers``: fewer inliers than this
    and a model is not believed. ``threshold_px``: RANSAC/MAGSAC threshold at analysis
    size. ``method``: "magsac" or "ransac" for the essential matrix.
    ``min_parallax``: median residual of the matches under the rotation alone, as a
    fraction of the focal length, below which a pair is a rotation (the walker stood):
    0.004 is 2 px at 640 px; a walker 0.5 s on moves walls 1-3 m away by tens of pixels,
    hand shake moves them under one.
    ``planar_share``: when the homography's inliers are at least this share of the
    essential matrix's, the scene is taken as planar and the homography's decompositions
    compete with the essential matrix's fit; of the fits with ``support_share`` of the
    best support, the one moving the camera most nearly forward wins.
    ``max_step_degrees``: a relative rotation larger than this between frames is a bad
    fit, not a turn (a person turns at most ~180 degrees a second).
    ``close_within``: after a lost pair, this many frames are also matched to the frame
    before the loss, and the first ``close_back_within`` of them to the one before that,
    which saw further ahead; the first that overlaps gives the lost pairs their rotation
    (on ie-tower-dev's walks the second anchor closes 142 lost pairs rather than 79, in
    the same time: losses close sooner).
    ``swept_keypoints``: a lost pair whose two frames both have at least this many
    keypoints lost its overlap to motion, not to a blank wall or blur; inside a turn
    (a neighbouring pair turns by ``swept_degrees`` or more, all such the same way) it
    is ``swept``: the camera turned by at least its horizontal field of view, which is
    the rotation it is given (unsure: a lower bound), unless that would be faster than
    ``max_turn_rate`` degrees a second (a person turns at most about half a turn a second).
    ``cadence_hz``: steps a second when only the step length is known.
    ``step_length_m``: metres a step, to lay the places out when only steps are known.
    ``turn_window_s``: moving seconds before and after a place whose headings give the
    heading on arrival and on departure; they end (start) at the visit's start (end),
    at least ``turn_margin_s`` moving seconds from its middle, and where the turn around
    it begins (ends), so that the turn itself is in neither: the pairs next to the
    middle and on from them while the heading turns at ``turn_rate`` degrees a second
    or more, up to ``turn_extent_s`` away (a person takes 1.5-3 s over a right angle).
    Pairs in a window that turn that fast (the next corner's) are left out of it.
    """

    fov_degrees: float = 65.0
    long_side: int = 640
    max_keypoints: int = 1500
    min_gap_s: float = 0.4
    ratio: float = 0.8
    min_inliers: int = 15
    threshold_px: float = 1.0
    method: str = "magsac"
    min_parallax: float = 0.004
    max_step_degrees: float = 100.0
    planar_share: float = 0.8
    support_share: float = 0.9
    cadence_hz: float = 1.8
    step_length_m: float = 0.7
    turn_window_s: float = 2.0
    turn_margin_s: float = 1.0
    turn_rate: float = 15.0
    turn_extent_s: float = 4.0
    close_within: int = 12
    close_back_within: int = 12
    swept_keypoints: int = 300
    swept_degrees: float = 10.0
    max_turn_rate: float = 180.0

    def __post_init__(self) -> None:
        if self.method not in ("magsac", "ransac"):
            raise ValueError(f"method must be 'magsac' or 'ransac', not {self.method!r}")
        if not 10.0 <= self.fov_degrees <= 170.0:
            raise ValueError(f"fov_degrees must be within 10..170, not {self.fov_degrees!r}")


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera at one image size: focal length and principal point in pixels."""

    width: int
    height: int
    focal_px: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        """(3, 3) float64 K."""
        return np.array([[self.focal_px, 0, self.cx], [0, self.focal_px, self.cy], [0, 0, 1]], np.float64)

    @property
    def horizontal_fov_degrees(self) -> float:
        """The angle the frame's width spans: a camera that turns by more shares no view."""
        return 2 * math.degrees(math.atan(self.width / 2 / self.focal_px))

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera for the frame resized to (width, height)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(width, height, self.focal_px * (sx + sy) / 2, self.cx * sx, self.cy * sy)


def default_intrinsics(width: int, height: int, fov_degrees: float = OdometryConfig.fov_degrees) -> Intrinsics:
    """A phone's camera: the long side spans ``fov_degrees``, the principal point is central."""
    focal = (max(width, height) / 2) / math.tan(math.radians(fov_degrees) / 2)
    return Intrinsics(width, height, focal, width / 2, height / 2)


@dataclass(frozen=True)
class PairMotion:
    """The motion between two consecutive frames used.

    ``kind``: "pose" (essential matrix: the walker moved), "rotation" (too little
    parallax or too few essential inliers: the rotation of a homography), "lost"
    (too few matches: no rotation known, taken as none), "closed" (lost, its rotation
    found later by matching across the gap, ``Odometer``), "swept" (lost inside a turn
    between textured frames: turned by the field of view, a lower bound). ``yaw_degrees``: the heading
    change, left positive. ``parallax``: median residual under the rotation alone, as a
    fraction of the focal length. ``rotation``: (3, 3) float64, x_1 = R x_0 + t.
    """

    start_s: float
    end_s: float
    kind: str
    yaw_degrees: float
    matches: int
    inliers: int
    parallax: float
    rotation: np.ndarray = field(repr=False)

    @property
    def moving(self) -> bool:
        return self.kind == "pose"


@dataclass(frozen=True)
class Track:
    """The walk's frames in order, as the odometry sees them.

    ``times_s``: (n,) float64. ``headings_degrees``: (n,) float64, unwrapped (a full
    turn on the spot gives 450, not 90). ``positions``: (n, 2) float64 in moving
    seconds (one unit is one second of walking). ``moving_s``: (n,) float64 cumulative
    moving seconds. ``pairs``: the n - 1 motions between them.
    """

    times_s: np.ndarray
    headings_degrees: np.ndarray
    positions: np.ndarray
    moving_s: np.ndarray
    pairs: tuple[PairMotion, ...]

    def __len__(self) -> int:
        return int(self.times_s.shape[0])


def _yaw(rotation: np.ndarray) -> float:
    """Heading change (degrees, left positive) of x_1 = R x_0: the new forward axis
    (R^T z) seen from above; camera x right, z forward."""
    forward = rotation.T @ np.array([0.0, 0.0, 1.0])
    return -math.degrees(math.atan2(forward[0], forward[2]))


def _sideways(rotation: np.ndarray, translation: np.ndarray) -> float:
    """Degrees between the camera's motion (x_1 = R x_0 + t, its centre moves by -R^T t)
    and the heading halfway through the rotation, both seen from above."""
    centre = (-rotation.T @ translation).ravel()
    motion = -math.degrees(math.atan2(centre[0], centre[2]))
    return abs(angle_difference(motion, _yaw(rotation) / 2))


def _rotation_angle(rotation: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(rotation)) - 1.0) / 2.0))))


def _nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(matrix)
    rotation = u @ vt
    if np.linalg.det(rotation) < 0:
        rotation = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    return rotation


def _match(a: feats.Features, b: feats.Features, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """(m, 2) float64 points of ``a`` and of ``b`` that pass the ratio test both ways."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    da, db = feats.root_sift(a.descriptors), feats.root_sift(b.descriptors)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward = matcher.knnMatch(da, db, k=2)
    backward = {m[0].queryIdx: m[0].trainIdx for m in matcher.knnMatch(db, da, k=2) if len(m) == 2}
    pairs = [
        (m[0].queryIdx, m[0].trainIdx)
        for m in forward
        if len(m) == 2 and m[0].distance < ratio * m[1].distance and backward.get(m[0].trainIdx) == m[0].queryIdx
    ]
    if not pairs:
        return np.zeros((0, 2)), np.zeros((0, 2))
    ia, ib = np.array(pairs).T
    return a.keypoints[ia].astype(np.float64), b.keypoints[ib].astype(np.float64)


def _rotation_residuals(rotation: np.ndarray, k: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """(m,) pixel distances of ``p1`` from ``p0`` moved by the rotation alone."""
    homography = k @ rotation @ np.linalg.inv(k)
    moved = cv2.perspectiveTransform(p0.reshape(-1, 1, 2), homography).reshape(-1, 2)
    return np.linalg.norm(moved - p1, axis=1)


def relative_motion(
    a: feats.Features,
    b: feats.Features,
    intrinsics: Intrinsics,
    start_s: float = 0.0,
    end_s: float = 0.0,
    config: OdometryConfig = OdometryConfig(),
) -> PairMotion:
    """The motion from frame ``a`` to frame ``b`` (their features at ``intrinsics``' size)."""
    p0, p1 = _match(a, b, config.ratio)
    k = intrinsics.matrix()
    lost = PairMotion(start_s, end_s, "lost", 0.0, len(p0), 0, 0.0, np.eye(3))
    if len(p0) < config.min_inliers:
        return lost
    homography, h_mask = cv2.findHomography(p0, p1, cv2.RANSAC, 3.0 * config.threshold_px)
    h_inliers = int(h_mask.sum()) if h_mask is not None else 0
    if homography is None or h_inliers < config.min_inliers:
        return lost
    # A pure rotation maps pixels by K R K^-1: the homography's nearest rotation.
    r_h = _nearest_rotation(np.linalg.inv(k) @ homography @ k / np.cbrt(np.linalg.det(homography)))
    parallax = float(np.median(_rotation_residuals(r_h, k, p0, p1))) / intrinsics.focal_px
    bridged = PairMotion(start_s, end_s, "rotation", _yaw(r_h), len(p0), h_inliers, parallax, r_h)
    if parallax < config.min_parallax:
        return bridged
    method = cv2.USAC_MAGSAC if config.method == "magsac" else cv2.RANSAC
    essential, e_mask = cv2.findEssentialMat(p0, p1, k, method=method, prob=0.999, threshold=config.threshold_px)
    if essential is None or essential.shape != (3, 3):
        return bridged
    inliers, r_e, t_e, _ = cv2.recoverPose(essential, p0, p1, k, mask=e_mask.copy())
    candidates = [(int(inliers), r_e, t_e)]
    if h_inliers >= config.planar_share * inliers:
        # A scene that is mostly one plane (the wall ahead at a corner) gives the essential
        # matrix two fits; the homography's decomposition holds both.
        for r_c, t_c, _ in zip(*cv2.decomposeHomographyMat(homography, k)[1:]):
            if np.linalg.norm(t_c) < 1e-9:
                continue
            t_c = t_c / np.linalg.norm(t_c)
            skew = np.array([[0, -t_c[2, 0], t_c[1, 0]], [t_c[2, 0], 0, -t_c[0, 0]], [-t_c[1, 0], t_c[0, 0], 0]])
            count, r_r, t_r, _ = cv2.recoverPose(skew @ r_c, p0, p1, k, mask=e_mask.copy())
            candidates.append((int(count), r_r, t_r))
    best = max(count for count, _, _ in candidates)
    # Of fits the matches support about as well, the walker's: moving along the mean heading.
    plausible = [c for c in candidates if c[0] >= config.support_share * best]
    inliers, r_e, _ = min(plausible, key=lambda c: _sideways(c[1], c[2]))
    if inliers < config.min_inliers or _rotation_angle(r_e) > config.max_step_degrees:
        return bridged
    return PairMotion(start_s, end_s, "pose", _yaw(r_e), len(p0), int(inliers), parallax, r_e)


def _feature_config(config: OdometryConfig) -> feats.FeatureConfig:
    # The smallest long side the recipe allows: a walk's frames are never upscaled.
    return feats.FeatureConfig(
        long_side=config.long_side, min_long_side=feats.LONG_SIDE_RANGE[0], max_keypoints=config.max_keypoints
    )


def _analysed(image: np.ndarray, config: OdometryConfig) -> np.ndarray:
    """(H, W) uint8 gray at analysis size; (H, W, 3) BGR is converted."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise InvalidInput("odometry expects (H, W) uint8 gray or (H, W, 3) uint8 BGR frames")
    height, width = image.shape
    scale = config.long_side / max(height, width)
    if scale >= 1.0:
        return image
    return cv2.resize(
        image, (max(1, round(width * scale)), max(1, round(height * scale))), interpolation=cv2.INTER_AREA
    )


class Odometer:
    """Streaming odometry: ``feed`` frames in walk order, then ``track()``.

    ``focal_px``: the camera's focal length in pixels of the frames fed (None: a
    phone's, from ``config.fov_degrees``). The features of the last two frames are kept,
    and those of the frame before a loss until it is closed.
    """

    def __init__(self, config: OdometryConfig = OdometryConfig(), focal_px: float | None = None) -> None:
        if focal_px is not None and not (math.isfinite(focal_px) and focal_px > 0):
            raise InvalidInput(f"focal_px must be a positive number of pixels, got {focal_px!r}")
        self.config = config
        self._focal_px = focal_px
        self._size: tuple[int, int] | None = None
        self._intrinsics: Intrinsics | None = None
        self._last: feats.Features | None = None
        self._before_last: feats.Features | None = None
        self._times: list[float] = []
        self._keypoints: list[int] = []
        self._pairs: list[PairMotion] = []
        self._anchor: tuple[int, feats.Features] | None = None
        self._back: tuple[int, feats.Features] | None = None

    def wants(self, timestamp_s: float) -> bool:
        """Whether a frame at this time would be used (not too soon after the last one)."""
        return not self._times or timestamp_s - self._times[-1] >= self.config.min_gap_s

    def feed(self, timestamp_s: float, image: np.ndarray) -> bool:
        """Offer one frame; False when it came too soon after the last one used (skipped)."""
        if not self.wants(timestamp_s):
            return False
        if self._times and timestamp_s <= self._times[-1]:
            raise InvalidInput(f"frame at {timestamp_s} s is not after the previous one ({self._times[-1]} s)")
        size = (image.shape[1], image.shape[0])
        if self._size is None:
            self._size = size
        elif size != self._size:
            raise InvalidInput(
                f"frame at {timestamp_s} s is {size[0]}x{size[1]}, the walk's first {self._size[0]}x{self._size[1]}"
            )
        gray = _analysed(image, self.config)
        current = feats.extract(gray, _feature_config(self.config), on_grid=False)
        if self._intrinsics is None:
            width, height = current.image_size
            if self._focal_px is None:
                self._intrinsics = default_intrinsics(width, height, self.config.fov_degrees)
            else:
                native = Intrinsics(size[0], size[1], self._focal_px, size[0] / 2, size[1] / 2)
                self._intrinsics = native.scaled(width, height)
        if self._last is not None:
            pair = relative_motion(self._last, current, self._intrinsics, self._times[-1], timestamp_s, self.config)
            self._pairs.append(pair)
            if pair.kind == "lost" and self._anchor is None:
                last = len(self._times) - 1
                self._anchor = (last, self._last)
                # Skip one: the frame before the loss saw further ahead, and may span it.
                back = self._before_last
                self._back = (last - 1, back) if back is not None and self._pairs[last - 1].kind != "lost" else None
                anchors = [self._back]
            else:
                anchors = [self._back, self._anchor]
            for anchor in anchors:
                if anchor is None or self._anchor is None:
                    continue
                if anchor is self._back and len(self._times) - self._anchor[0] > self.config.close_back_within:
                    self._back = None
                    continue
                self._close(anchor, current, timestamp_s)
        self._before_last, self._last = self._last, current
        self._times.append(float(timestamp_s))
        self._keypoints.append(len(current))
        return True

    def _close(self, anchor: tuple[int, feats.Features], current: feats.Features, timestamp_s: float) -> None:
        """After a loss, match the frame to a frame before it: once they overlap again
        (the walker looked back ahead, or turned on), the lost pairs get the rotation
        that closes the gap."""
        index, before = anchor
        if len(self._times) - index > self.config.close_within:
            self._anchor = self._back = None
            return
        assert self._intrinsics is not None
        motion = relative_motion(before, current, self._intrinsics, self._times[index], timestamp_s, self.config)
        if motion.kind == "lost":
            return
        between = self._pairs[index:]
        lost = [i for i, p in enumerate(between) if p.kind == "lost"]
        rest = sum(p.yaw_degrees for p in between if p.kind != "lost")
        for n, i in enumerate(lost):
            yaw = angle_difference(motion.yaw_degrees, rest) if n == 0 else 0.0
            self._pairs[index + i] = replace(between[i], kind="closed", yaw_degrees=yaw)
        self._anchor = self._back = None

    def track(self) -> Track:
        hfov = 0.0 if self._intrinsics is None else self._intrinsics.horizontal_fov_degrees
        return track_of(self._times, swept(self._pairs, self._keypoints, hfov, self.config))


def swept(
    pairs: Sequence[PairMotion],
    keypoints: Sequence[int],
    hfov_degrees: float,
    config: OdometryConfig = OdometryConfig(),
) -> list[PairMotion]:
    """``pairs`` with each run of lost pairs inside a turn made ``swept``.

    A run is inside a turn when the pairs either side of it that turn by
    ``config.swept_degrees`` or more (at least one) all turn the same way, and every
    frame of it has ``config.swept_keypoints`` keypoints (``keypoints``: per frame): the
    frames lost each other by turning past the field of view, so each pair is given
    ``hfov_degrees`` that way, or its neighbours' rate over its time if that is more.
    """
    out = list(pairs)
    i = 0
    while i < len(out):
        if out[i].kind != "lost":
            i += 1
            continue
        j = i
        while j + 1 < len(out) and out[j + 1].kind == "lost":
            j += 1
        neighbours = [out[k] for k in (i - 1, j + 1) if 0 <= k < len(out)]
        turning = [p for p in neighbours if abs(p.yaw_degrees) >= config.swept_degrees]
        signs = {math.copysign(1.0, p.yaw_degrees) for p in turning}
        textured = all(n >= config.swept_keypoints for n in keypoints[i : j + 2])
        # Frames close in time that lost each other did not turn that far: blur, not a turn.
        possible = all(hfov_degrees <= config.max_turn_rate * (p.end_s - p.start_s) for p in out[i : j + 1])
        if len(signs) == 1 and textured and possible and hfov_degrees > 0:
            sign = signs.pop()
            rate = max(abs(p.yaw_degrees) / (p.end_s - p.start_s) for p in turning if p.end_s > p.start_s)
            for k in range(i, j + 1):
                yaw = sign * max(hfov_degrees, rate * (out[k].end_s - out[k].start_s))
                out[k] = replace(out[k], kind="swept", yaw_degrees=yaw)
        i = j + 1
    return out


def track_of(times_s: Sequence[float], pairs: Sequence[PairMotion]) -> Track:
    """Integrate the motions: headings, the moving time and the path (in moving seconds)."""
    n = len(times_s)
    if n and len(pairs) != n - 1:
        raise ValueError(f"{n} frames need {n - 1} motions, got {len(pairs)}")
    headings = np.full(n, 90.0)
    moving = np.zeros(n)
    positions = np.zeros((n, 2))
    yaws = [pair.yaw_degrees for pair in pairs]
    for i, pair in enumerate(pairs):
        if pair.kind == "lost":
            # A frame lost in a turn (too fast to overlap) turns at the rate of its neighbours.
            rates = [
                other.yaw_degrees / (other.end_s - other.start_s)
                for other in (pairs[i - 1] if i > 0 else None, pairs[i + 1] if i + 1 < len(pairs) else None)
                if other is not None and other.kind != "lost" and other.end_s > other.start_s
            ]
            yaws[i] = float(np.mean(rates)) * (pair.end_s - pair.start_s) if rates else 0.0
    for i, pair in enumerate(pairs):
        headings[i + 1] = headings[i] + yaws[i]
        dt = (pair.end_s - pair.start_s) if pair.moving else 0.0
        moving[i + 1] = moving[i] + dt
        mid = math.radians((headings[i] + headings[i + 1]) / 2)
        positions[i + 1] = positions[i] + dt * np.array([math.cos(mid), math.sin(mid)])
    return Track(np.asarray(times_s, np.float64), headings, positions, moving, tuple(pairs))


# ---------------------------------------------------------------- places, edges, layout


@dataclass(frozen=True)
class Visit:
    """A stretch of the walk at one place, ``[start_s, end_s)`` in the walk's seconds."""

    start_s: float
    end_s: float


@dataclass(frozen=True)
class PlaceFix:
    """Where a visit lies on the path: at its middle time ``time_s``, ``x``/``y`` in
    metres, ``heading_degrees`` (90 = the walk's first heading), ``steps_at``: steps
    from the walk's start."""

    index: int
    time_s: float
    x: float
    y: float
    heading_degrees: float
    steps_at: float


@dataclass(frozen=True)
class EdgeProposal:
    """The walk from visit ``source`` to visit ``target``: ``steps``, ``distance_m``,
    and ``turn_degrees``, the heading change at ``source`` from arriving to leaving
    (left positive; None at the walk's first visit). ``unsure``: the span had frames
    whose rotation was not measured (lost or swept), or no movement at all was seen."""

    source: int
    target: int
    steps: int
    distance_m: float
    turn_degrees: float | None
    unsure: bool


@dataclass(frozen=True)
class Proposal:
    """``scale``: "steps" (the mapper's count) or "cadence" (time x cadence).
    ``unsure_spans``: [(start_s, end_s)] of lost and swept pairs; ``bridged_spans``: of pairs
    bridged by the rotation alone or closed across a loss."""

    places: tuple[PlaceFix, ...]
    edges: tuple[EdgeProposal, ...]
    scale: str
    total_steps: float
    metres_per_step: float
    metres_per_moving_s: float
    moving_s: float
    unsure_spans: tuple[tuple[float, float], ...]
    bridged_spans: tuple[tuple[float, float], ...]


def angle_difference(a: float, b: float) -> float:
    """a - b in degrees, wrapped to (-180, 180]."""
    d = (a - b) % 360.0
    return d - 360.0 if d > 180.0 else d


def _interp(track: Track, values: np.ndarray, t: float) -> np.ndarray:
    times = track.times_s
    if len(times) == 1:
        return values[0]
    if values.ndim == 1:
        return np.interp(t, times, values)
    return np.stack([np.interp(t, times, values[:, j]) for j in range(values.shape[1])], axis=-1)


def _moving_heading(track: Track, start_moving: float, end_moving: float, turn_rate: float) -> float | None:
    """Mean heading (degrees) of the moving intervals within moving seconds
    ``[start_moving, end_moving]``, weighted by their overlap, leaving out those that
    turn at ``turn_rate`` degrees a second or more (the next corner's) unless all do;
    None if none moved."""
    sums = {True: [0.0, 0.0, 0.0], False: [0.0, 0.0, 0.0]}  # straight?: [weight, x, y]
    for i, pair in enumerate(track.pairs):
        if not pair.moving:
            continue
        lo, hi = max(track.moving_s[i], start_moving), min(track.moving_s[i + 1], end_moving)
        if hi <= lo:
            continue
        a, b = track.headings_degrees[i], track.headings_degrees[i + 1]
        mid = math.radians((a + b) / 2)
        straight = abs(b - a) < turn_rate * (pair.end_s - pair.start_s)
        for key in {straight, False}:
            sums[key][0] += hi - lo
            sums[key][1] += (hi - lo) * math.cos(mid)
            sums[key][2] += (hi - lo) * math.sin(mid)
    total, sx, sy = sums[True] if sums[True][0] > 0 else sums[False]
    if total <= 0:
        return None
    return math.degrees(math.atan2(sy, sx))


def _turning(track: Track, t: float, config: OdometryConfig) -> tuple[float, float]:
    """(start_s, end_s) of the turn around time ``t``: the pairs next to it, within
    ``config.turn_margin_s``, and on from them while the heading turns at
    ``config.turn_rate`` degrees a second or more, at most ``config.turn_extent_s`` away."""
    times, headings = track.times_s, track.headings_degrees
    n = len(times) - 1

    def turning(i: int) -> bool:
        dt = times[i + 1] - times[i]
        return dt > 0 and abs(headings[i + 1] - headings[i]) >= config.turn_rate * dt

    start = end = t
    i = int(np.searchsorted(times, t - config.turn_margin_s, side="right")) - 1
    while 0 <= i < n and turning(i) and t - times[i] <= config.turn_extent_s:
        start, i = min(start, float(times[i])), i - 1
    i = int(np.searchsorted(times, t + config.turn_margin_s, side="left"))
    while 0 < i <= n and turning(i - 1) and times[i] - t <= config.turn_extent_s:
        end, i = max(end, float(times[i])), i + 1
    return start, end


def _spans(track: Track, *kinds: str) -> tuple[tuple[float, float], ...]:
    spans: list[tuple[float, float]] = []
    for pair in track.pairs:
        if pair.kind not in kinds:
            continue
        if spans and spans[-1][1] == pair.start_s:
            spans[-1] = (spans[-1][0], pair.end_s)
        else:
            spans.append((pair.start_s, pair.end_s))
    return tuple((round(a, 3), round(b, 3)) for a, b in spans)


def propose(
    track: Track,
    visits: Sequence[Visit],
    config: OdometryConfig = OdometryConfig(),
    steps: int | None = None,
    step_length_m: float | None = None,
) -> Proposal:
    """Place fixes for ``visits`` (in time order) and the edges between consecutive ones.

    ``steps``: the pedometer's count for the whole walk (the walk's moving time shares
    it out); else steps are moving seconds x ``config.cadence_hz``. ``step_length_m``
    (default ``config.step_length_m``) turns steps into metres for the layout.
    """
    if len(track) == 0:
        raise InvalidInput("the walk has no frames to follow")
    if steps is not None and steps <= 0:
        raise InvalidInput(f"steps must be > 0, got {steps}")
    metres_per_step = float(step_length_m if step_length_m is not None else config.step_length_m)
    if not (math.isfinite(metres_per_step) and metres_per_step > 0):
        raise InvalidInput(f"step_length_m must be a positive number of metres, got {step_length_m!r}")
    total_moving = float(track.moving_s[-1])
    if steps is not None and total_moving > 0:
        steps_per_moving_s, scale = steps / total_moving, "steps"
    else:
        steps_per_moving_s, scale = config.cadence_hz, "cadence"
    metres_per_moving_s = steps_per_moving_s * metres_per_step

    places: list[PlaceFix] = []
    for i, visit in enumerate(visits):
        t = (visit.start_s + visit.end_s) / 2
        x, y = _interp(track, track.positions, t) * metres_per_moving_s
        heading = float(_interp(track, track.headings_degrees, t))
        steps_at = float(_interp(track, track.moving_s, t)) * steps_per_moving_s
        places.append(PlaceFix(i, round(t, 3), round(float(x), 3), round(float(y), 3), round(heading, 2), steps_at))

    lost = [p for p in track.pairs if p.kind in UNSURE_KINDS]
    edges: list[EdgeProposal] = []
    for a, b in zip(places, places[1:]):
        moving = float(_interp(track, track.moving_s, b.time_s)) - float(_interp(track, track.moving_s, a.time_s))
        turn: float | None = None
        if a.index > 0:
            # Headings before and after the visit, clear of the turn made at the place.
            visit = visits[a.index]
            at = float(_interp(track, track.moving_s, a.time_s))
            first, last = _turning(track, a.time_s, config)
            before = min(float(_interp(track, track.moving_s, min(visit.start_s, first))), at - config.turn_margin_s)
            after = max(float(_interp(track, track.moving_s, max(visit.end_s, last))), at + config.turn_margin_s)
            arriving = _moving_heading(track, before - config.turn_window_s, before, config.turn_rate)
            leaving = _moving_heading(track, after, after + config.turn_window_s, config.turn_rate)
            if arriving is not None and leaving is not None:
                turn = round(angle_difference(leaving, arriving), 1)
        earlier = places[a.index - 1].time_s if a.index > 0 else a.time_s
        unsure = moving <= 0 or any(p.end_s > earlier and p.start_s < b.time_s for p in lost)
        edges.append(
            EdgeProposal(
                a.index,
                b.index,
                max(1, round(moving * steps_per_moving_s)),
                round(moving * metres_per_moving_s, 2),
                turn,
                unsure,
            )
        )
    return Proposal(
        tuple(places),
        tuple(edges),
        scale,
        round(total_moving * steps_per_moving_s, 1),
        metres_per_step,
        metres_per_moving_s,
        round(total_moving, 3),
        _spans(track, *UNSURE_KINDS),
        _spans(track, "rotation", "closed"),
    )


@dataclass(frozen=True)
class Similarity:
    """x' = scale * R(rotation_degrees) x + (tx, ty): the walk's frame onto the building's."""

    scale: float = 1.0
    rotation_degrees: float = 0.0
    tx: float = 0.0
    ty: float = 0.0

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(n, 2) float64 -> (n, 2) float64."""
        angle = math.radians(self.rotation_degrees)
        rotation = self.scale * np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
        return np.asarray(points, np.float64).reshape(-1, 2) @ rotation.T + np.array([self.tx, self.ty])


def fit_layout(points: np.ndarray, known: dict[int, tuple[float, float]]) -> Similarity:
    """How to move the walk's (n, 2) float64 place positions onto the building's coordinates.

    ``known``: row -> (x, y) of places whose coordinates the graph already has. Two or
    more at distinct positions: the similarity (rotation, scale, translation; no
    reflection) that fits them best (Umeyama); one: a translation onto it; none: the
    first place to the origin.
    """
    points = np.asarray(points, np.float64).reshape(-1, 2)
    if len(points) == 0:
        return Similarity()
    rows = sorted(r for r in known if 0 <= r < len(points))
    if not rows:
        return Similarity(tx=-points[0][0], ty=-points[0][1])
    target = np.array([known[r] for r in rows], np.float64)
    source = points[rows]
    if len(rows) == 1 or np.allclose(source, source[0]) or np.allclose(target, target[0]):
        shift = target[0] - source[0]
        return Similarity(tx=float(shift[0]), ty=float(shift[1]))
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    cs, ct = source - mu_s, target - mu_t
    u, sigma, vt = np.linalg.svd(ct.T @ cs / len(rows))
    d = np.diag([1.0, 1.0 if np.linalg.det(u @ vt) >= 0 else -1.0])
    rotation = u @ d @ vt
    scale = float(np.trace(np.diag(sigma) @ d) / max(float((cs**2).sum()) / len(rows), 1e-12))
    shift = mu_t - scale * rotation @ mu_s
    angle = math.degrees(math.atan2(rotation[1, 0], rotation[0, 0]))
    return Similarity(scale, angle, float(shift[0]), float(shift[1]))


def locate(track: Track, times_s: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Positions ((k, 2) float64, moving seconds) and headings ((k,) float64 degrees) at times."""
    if len(track) == 0:
        return np.zeros((0, 2)), np.zeros(0)
    positions = np.array([_interp(track, track.positions, t) for t in times_s], np.float64).reshape(-1, 2)
    headings = np.array([float(_interp(track, track.headings_degrees, t)) for t in times_s], np.float64)
    return positions, headings
