"""Mapping from a walk-through: a video (or an ordered run of stills) becomes key frames.

``create_walk`` (the request) validates cheaply, stores the upload in
``walk_uploads`` and queues a ``walk`` job; nothing reaches the map yet.
``run_walk_job`` samples the frames (``app.vision.video``), computes GIST and keeps
a key frame whenever the distance to the last key frame exceeds
``WAYFINDER_KEYFRAME_THRESHOLD`` (``app.vision.keyframes``). Then, by mode:

- ``map`` (a tagged walk): the key frames are stored as images through
  ``services.images.ingest`` (features, duplicates) in one transaction together
  with the walk's result and the deletion of its upload, so a failed job stores
  no image at all.
- ``propose`` (``learn=propose``, an untagged walk on a trained building): every
  key frame is localized against the serving index, consecutive key frames with
  the same answer form segments, and the proposal is kept with its key frames
  (``walk_keyframes``) until ``confirm_walk`` stores the segments the mapper
  confirms (creating new places in the graph if asked) or the walk is deleted.

Times: a video frame's time is the decoder's presentation time; the i-th file of
a ``files`` walk is at ``i / WAYFINDER_WALK_FRAMES_FPS`` seconds. ``segments``
are ``[start_s, end_s)`` in those times. A walk's images get ``walk`` = its name and
``order`` = the frame's index in the sampled sequence (so the gaps between key
frames are kept for the sequence test and calibration).
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import PurePath
from typing import Any, Literal

import cv2
import numpy as np
from sqlalchemy import delete, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.config import Settings
from app.db import broken_reference, rowcount, session_scope
from app.errors import Conflict, InvalidImage, InvalidInput, NotFound, PayloadTooLarge, WayfinderError
from app.models import Building, Job, Walk, WalkKeyframe, WalkUpload
from app.navigation.graph import BuildingGraph
from app.navigation.instructions import AROUND_DEGREES, STRAIGHT_DEGREES
from app.services import graph as graph_service
from app.services import images
from app.services.buildings import get_building, hold_building
from app.services.jobs import JobContext, JobRunner, JobSpec, Progress, active_job, create_job
from app.services.localization import answer, describe, load_graph, parse_tests
from app.services.serving import IndexRegistry
from app.vision import decode, odometry, video
from app.vision.gist import gist
from app.vision.keyframes import KeyframeSelector

__all__ = [
    "WALK",
    "MODES",
    "VIDEO_SUFFIXES",
    "Segment",
    "Upload",
    "Decision",
    "NewPlaceSpec",
    "ConnectSpec",
    "EdgeDecision",
    "PlaceXY",
    "OdometryOptions",
    "WalkRequest",
    "parse_segments",
    "proposal_lines",
    "proposal_graph",
    "create_walk",
    "get_walk",
    "get_keyframe",
    "list_walks",
    "delete_walk",
    "run_walk_job",
    "confirm_walk",
]

log = logging.getLogger(__name__)

WALK = "walk"
MODES = ("map", "propose")
# The containers a phone produces; FFmpeg sniffs the content anyway, the suffix only
# names the temporary file so the demuxer need not guess.
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".m4v", ".mkv", ".webm")
_JPEG_QUALITY = 90


@dataclass(frozen=True)
class Segment:
    start_s: float
    end_s: float
    tag: str

    def to_dict(self) -> dict[str, Any]:
        return {"start_s": self.start_s, "end_s": self.end_s, "tag": self.tag}


@dataclass(frozen=True)
class Upload:
    filename: str
    data: bytes


@dataclass(frozen=True)
class ConnectSpec:
    tag: str
    steps: int
    via: str = "walk"


@dataclass(frozen=True)
class NewPlaceSpec:
    tag: str
    name: str
    floor: int | None = None
    connect_to: tuple[ConnectSpec, ...] = ()


@dataclass(frozen=True)
class EdgeDecision:
    """A confirmed edge (bidirectional) between two places: existing or new in this walk."""

    from_tag: str
    to_tag: str
    steps: int
    via: str = "walk"


@dataclass(frozen=True)
class PlaceXY:
    """Confirmed coordinates of a place (the graph's planar x east, y north)."""

    tag: str
    x: float
    y: float


@dataclass(frozen=True)
class Decision:
    """What to do with proposed segment ``index``: exactly one of the three."""

    index: int
    tag: str | None = None
    new_place: NewPlaceSpec | None = None
    skip: bool = False


# ---------------------------------------------------------------- request-time validation


def parse_segments(raw: str | None) -> list[Segment] | None:
    """The ``segments`` form field: a JSON list of ``{"start_s", "end_s", "tag"}``.

    Returns them sorted by start, or None for an absent/empty field. Raises
    ``InvalidInput`` naming the entry for bad JSON, bad numbers, ``end_s <= start_s``
    or overlaps.
    """
    if raw is None or not raw.strip():
        return None
    try:
        document = json.loads(raw)
    except ValueError as exc:
        raise InvalidInput(f"segments is not valid JSON: {exc}") from None
    except RecursionError:  # nesting deeper than the parser's stack
        raise InvalidInput(
            'segments is nested too deeply; send a flat JSON list of {"start_s", "end_s", "tag"}'
        ) from None
    if not isinstance(document, list) or not document:
        raise InvalidInput('segments must be a non-empty JSON list of {"start_s", "end_s", "tag"}')
    if len(document) > 1000:
        raise InvalidInput(f"segments has {len(document)} entries; the limit is 1000")
    parsed: list[tuple[int, Segment]] = []
    for i, entry in enumerate(document):
        if not isinstance(entry, dict) or set(entry) != {"start_s", "end_s", "tag"}:
            raise InvalidInput(f'segments[{i}] must be an object with exactly "start_s", "end_s" and "tag"')
        start, end, tag = entry["start_s"], entry["end_s"], entry["tag"]
        for key, value in (("start_s", start), ("end_s", end)):
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise InvalidInput(f"segments[{i}].{key} must be a finite number of seconds, got {value!r}")
        if start < 0:
            raise InvalidInput(f"segments[{i}].start_s must be >= 0, got {start}")
        if end <= start:
            raise InvalidInput(f"segments[{i}]: end_s ({end}) must be greater than start_s ({start})")
        if not isinstance(tag, str) or not tag.strip() or len(tag) > 200:
            raise InvalidInput(f"segments[{i}].tag must be a non-empty string of at most 200 characters")
        parsed.append((i, Segment(float(start), float(end), tag)))
    parsed.sort(key=lambda item: item[1].start_s)
    for (i, a), (j, b) in zip(parsed, parsed[1:]):
        if b.start_s < a.end_s:
            raise InvalidInput(
                f"segments[{i}] ({a.start_s}-{a.end_s} s) and segments[{j}] ({b.start_s}-{b.end_s} s) overlap"
            )
    return [segment for _, segment in parsed]


def _check_tags(session: Session, building_id: int, tag: str | None, segments: list[Segment] | None) -> None:
    known = set(graph_service.nodes_by_tag(session, building_id))
    if tag is not None and tag not in known:
        raise InvalidInput(
            f"tag {tag!r} is not a node of building {building_id}; PUT the graph first", extra={"tag": tag}
        )
    for i, segment in enumerate(segments or []):
        if segment.tag not in known:
            raise InvalidInput(
                f"segments[{i}].tag {segment.tag!r} is not a node of building {building_id}", extra={"tag": segment.tag}
            )


def _video_config(settings: Settings) -> dict[str, Any]:
    return {
        "sample_fps": settings.walk_sample_fps,
        "max_duration_s": settings.walk_max_duration_s,
        "max_frames": settings.walk_max_frames,
        "max_pixels": settings.max_image_pixels,
    }


class _VideoFile:
    """The upload in a NamedTemporaryFile (VideoCapture reads paths), removed on exit."""

    def __init__(self, upload: Upload) -> None:
        suffix = PurePath(upload.filename).suffix.lower()
        self._suffix = suffix if suffix in VIDEO_SUFFIXES else ".bin"
        self._data = upload.data
        self.path = ""

    def __enter__(self) -> str:
        handle = tempfile.NamedTemporaryFile(prefix="wayfinder-walk-", suffix=self._suffix, delete=False)
        try:
            handle.write(self._data)
        finally:
            handle.close()
        self.path = handle.name
        return self.path

    def __exit__(self, *exc: object) -> None:
        try:
            os.unlink(self.path)
        except OSError:
            pass


def _probe_upload_video(settings: Settings, upload: Upload) -> float | None:
    """Duration in seconds (None if the container does not say). Refuses (422) a file
    that does not open or whose first frame does not decode, and (413) one whose
    metadata is over the duration or pixel limits; decodes one frame at most."""
    if not upload.data:
        raise InvalidInput("video: the file is empty")
    with _VideoFile(upload) as path:
        try:
            info = video.probe_video(path)
            frames = video.sample_frames(path, **_video_config(settings))
            try:
                next(frames)
            finally:
                frames.close()
        except WayfinderError as exc:
            raise images.named_error("video", exc) from exc
        except StopIteration:
            raise InvalidInput("video: the video has no decodable frames") from None
        except cv2.error as exc:
            raise InvalidInput(f"video: the video could not be decoded ({type(exc).__name__})") from None
    return info.duration_s


def _probe_files(settings: Settings, files: list[Upload]) -> None:
    if len(files) > settings.walk_max_frames:
        raise PayloadTooLarge(f"{len(files)} frames in one walk; the limit is {settings.walk_max_frames}")
    for upload in files:
        if len(upload.data) > settings.max_upload_bytes:
            raise PayloadTooLarge(
                f"{upload.filename}: file is {len(upload.data)} bytes; the limit is {settings.max_upload_bytes}"
            )
        try:
            info = decode.probe(upload.data)
        except WayfinderError as exc:
            raise images.named_error(upload.filename, exc) from exc
        if info.width * info.height > settings.max_image_pixels:
            raise PayloadTooLarge(
                f"{upload.filename}: {info.width}x{info.height} pixels; the limit is {settings.max_image_pixels}"
            )


@dataclass(frozen=True)
class OdometryOptions:
    """What the mapper tells about the walk for its proposed edges and layout (learn=propose).

    ``steps``: the pedometer's count for the whole walk. ``step_length_m``: metres a
    step. ``fov_degrees``: the camera's field of view across the frame's long side
    (default a phone's, ``OdometryConfig.fov_degrees``).
    """

    steps: int | None = None
    step_length_m: float | None = None
    fov_degrees: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"steps": self.steps, "step_length_m": self.step_length_m, "fov_degrees": self.fov_degrees}

    @property
    def given(self) -> bool:
        return any(value is not None for value in self.to_dict().values())


@dataclass(frozen=True)
class WalkRequest:
    """One walk upload: exactly one of ``video`` and ``files``; ``mode`` "map" (with
    ``tag`` and/or ``segments``) or "propose" (untagged, with optional ``odometry``)."""

    mode: str = "map"
    tag: str | None = None
    segments: list[Segment] | None = None
    name: str | None = None
    video: Upload | None = None
    files: list[Upload] | None = None
    odometry: OdometryOptions = OdometryOptions()


def _check_request(session: Session, registry: IndexRegistry, building_id: int, request: WalkRequest) -> None:
    """The request's own consistency and its tags; ``NotTrained`` for propose on an untrained building."""
    if request.mode not in MODES:
        raise InvalidInput(f"learn must be 'propose' or absent, got {request.mode!r}")
    if (request.video is None) == (not request.files):
        raise InvalidInput(
            "send either one 'video' file or an ordered 'files' sequence of JPEG/PNG frames, not "
            + ("both" if request.video is not None else "neither")
        )
    if request.mode == "map":
        if request.tag is None and not request.segments:
            raise InvalidInput(
                "a walk to map needs 'tag' (the place it shows) or 'segments'; "
                "for an untagged walk on a trained building send learn=propose"
            )
        if request.odometry.given:
            raise InvalidInput("steps, step_length_m and fov_degrees are for learn=propose walks only")
        _check_tags(session, building_id, request.tag, request.segments)
        return
    if request.tag is not None or request.segments:
        raise InvalidInput("learn=propose takes an untagged walk: leave out 'tag' and 'segments'")
    _check_odometry(request.odometry)
    registry.get(building_id)  # NotTrained / IndexUnavailable: nothing to localize against


def _check_odometry(options: OdometryOptions) -> None:
    if options.steps is not None and not 1 <= options.steps <= graph_service.MAX_STEPS:
        raise InvalidInput(f"steps must be within 1..{graph_service.MAX_STEPS}, got {options.steps}")
    if options.step_length_m is not None and not (
        math.isfinite(options.step_length_m) and 0.1 <= options.step_length_m <= 3.0
    ):
        raise InvalidInput(f"step_length_m must be within 0.1..3 metres, got {options.step_length_m}")
    if options.fov_degrees is not None and not (
        math.isfinite(options.fov_degrees) and 20 <= options.fov_degrees <= 150
    ):
        raise InvalidInput(f"fov_degrees must be within 20..150, got {options.fov_degrees}")


def _check_idle(session: Session, building_id: int) -> None:
    running = active_job(session, building_id, WALK)
    if running is not None:
        raise Conflict(
            f"building {building_id} is already processing a walk (job {running.id}, {running.state}); "
            "send the next one when it finishes",
            extra={"job_id": running.id},
        )


def _probe_sources(settings: Settings, request: WalkRequest) -> list[Upload]:
    """Decode-check the upload and check the segments against its length; the uploads in order."""
    files = request.files
    if request.video is not None:
        duration = _probe_upload_video(settings, request.video)
        uploads = [request.video]
    else:
        assert files is not None
        _probe_files(settings, files)
        duration = (len(files) - 1) / settings.walk_frames_fps
        uploads = files
    for i, segment in enumerate(request.segments or []):
        if duration is not None and segment.start_s > duration:
            raise InvalidInput(
                f"segments[{i}] starts at {segment.start_s} s, after the walk's end ({duration:.2f} s"
                + (f" = {len(files)} frames at {settings.walk_frames_fps:g} fps)" if files else ")")
            )
    return uploads


def _store_walk(
    session: Session, building_id: int, request: WalkRequest, uploads: list[Upload], runner: JobRunner | None
) -> Walk:
    """The walk row, its upload and its queued job."""
    name = request.name if request.name is not None and request.name.strip() else None
    walk = Walk(
        building_id=building_id,
        name=(name or "").strip() or "walk",
        mode=request.mode,
        source="video" if request.video is not None else "files",
        state="queued",
        tag=request.tag,
        segments=[s.to_dict() for s in request.segments] if request.segments else None,
    )
    session.add(walk)
    try:
        session.flush()
    except IntegrityError as exc:
        if broken_reference(exc):  # the building was deleted meanwhile
            raise NotFound(f"building {building_id} does not exist") from exc
        raise
    if name is None:
        walk.name = f"walk-{walk.id}"
    for position, upload in enumerate(uploads):
        session.add(WalkUpload(walk_id=walk.id, position=position, filename=upload.filename[:300], content=upload.data))
    params: dict[str, Any] = {"walk_id": walk.id}
    if request.mode == "propose":
        params["odometry"] = request.odometry.to_dict()
    job = create_job(session, WALK, building_id, params, runner=runner)
    walk.job_id = job.id
    session.flush()
    return walk


def create_walk(
    session: Session,
    settings: Settings,
    registry: IndexRegistry,
    building_id: int,
    request: WalkRequest,
    runner: JobRunner | None = None,
) -> Walk:
    """Validate, store the upload and queue the ``walk`` job (``walk.job_id``).

    Raises ``NotFound`` (building), ``InvalidInput`` (422: no or two sources, unknown
    tags, bad segments or odometry options, an undecodable video or image),
    ``PayloadTooLarge`` (413: too long, too many frames or pixels), ``NotTrained``
    (409, propose on an untrained building) and ``Conflict`` (409, a walk job already
    queued or running).
    """
    get_building(session, building_id)
    _check_request(session, registry, building_id, request)
    _check_idle(session, building_id)
    uploads = _probe_sources(settings, request)
    return _store_walk(session, building_id, request, uploads, runner)


def get_walk(session: Session, building_id: int, walk_id: int) -> Walk:
    get_building(session, building_id)
    walk = session.get(Walk, walk_id)
    if walk is None or walk.building_id != building_id:
        raise NotFound(f"walk {walk_id} does not exist in building {building_id}")
    return walk


def list_walks(session: Session, building_id: int) -> list[Walk]:
    get_building(session, building_id)
    return list(session.scalars(select(Walk).where(Walk.building_id == building_id).order_by(Walk.id)))


def get_keyframe(session: Session, building_id: int, walk_id: int, position: int) -> WalkKeyframe:
    """A proposed key frame (to look at before naming a new place)."""
    get_walk(session, building_id, walk_id)
    keyframe = session.scalar(
        select(WalkKeyframe).where(WalkKeyframe.walk_id == walk_id, WalkKeyframe.position == position)
    )
    if keyframe is None:
        raise NotFound(f"walk {walk_id} holds no proposed key frame {position}")
    return keyframe


def delete_walk(session: Session, building_id: int, walk_id: int) -> None:
    """Forget a walk and whatever it still holds (upload, proposed key frames).
    Images it already stored stay in the map. Refused (409) while its job is queued
    or running; a walk whose job died with the server (``recover`` marked it failed)
    is still "processing" and can be deleted."""
    walk = get_walk(session, building_id, walk_id)
    job = session.get(Job, walk.job_id) if walk.job_id is not None else None
    if walk.state in ("queued", "processing") and job is not None and job.state in ("queued", "running"):
        raise Conflict(f"walk {walk_id} is {walk.state} (job {walk.job_id}); delete it after the job finishes")
    # A statement, so that of two deletes at once the second is told, as for images.
    if rowcount(session, delete(Walk).where(Walk.id == walk.id)) == 0:
        raise NotFound(f"walk {walk_id} does not exist in building {building_id}")


# ---------------------------------------------------------------- the job


@dataclass
class _Kept:
    frame: int
    timestamp_s: float
    filename: str
    data: bytes
    label: int | None  # index into the requested segments, -1 for the walk's tag, None (propose)


class _Follow:
    """The walk's odometry beside key-frame selection; a frame it cannot use (a still of
    another size) stops it, with the reason, rather than failing the walk."""

    def __init__(self, options: OdometryOptions) -> None:
        config = odometry.OdometryConfig()
        if options.fov_degrees is not None:
            config = replace(config, fov_degrees=options.fov_degrees)
        self.odometer: odometry.Odometer | None = odometry.Odometer(config)
        self.stopped: str | None = None

    def offer(self, timestamp: float, image: np.ndarray) -> None:
        if self.odometer is None:
            return
        try:
            self.odometer.feed(timestamp, image)
        except InvalidInput as exc:
            self.odometer, self.stopped = None, exc.detail


@dataclass
class _Selection:
    kept: list[_Kept] = field(default_factory=list)
    frames_seen: int = 0
    seen_by_label: dict[int | None, int] = field(default_factory=dict)
    last_timestamp_s: float = 0.0


def _label_at(t: float, segments: list[Segment] | None, tag: str | None) -> int | None | Literal["skip"]:
    """Which request segment (index) a time falls in; -1 for the walk's ``tag``;
    "skip" for a time outside every segment of a walk without ``tag``."""
    for i, segment in enumerate(segments or []):
        if segment.start_s <= t < segment.end_s:
            return i
    return -1 if tag is not None else "skip"


def _frames(
    settings: Settings, source: str, uploads: list[WalkUpload], path: str | None
) -> Iterator[tuple[int, float, np.ndarray, str, bytes | None]]:
    """(frame index, seconds, image, filename, original bytes or None) in walk order."""
    if source == "video":
        assert path is not None
        for index, (timestamp, frame) in enumerate(video.sample_frames(path, **_video_config(settings))):
            yield index, timestamp, frame, f"frame_{index:06d}.jpg", None
        return
    config = decode.DecodeConfig(max_long_side=settings.feature_long_side, max_pixels=settings.max_image_pixels)
    for index, upload in enumerate(uploads):
        try:
            gray = decode.decode_gray(upload.content, config)
        except WayfinderError as exc:
            raise images.named_error(upload.filename, exc) from exc
        except (cv2.error, ValueError) as exc:
            raise InvalidImage(f"{upload.filename}: the image could not be decoded ({type(exc).__name__})") from exc
        yield index, index / settings.walk_frames_fps, gray, upload.filename, upload.content


def _select(
    settings: Settings,
    frames: Iterator,
    segments: list[Segment] | None,
    tag: str | None,
    expected: int | None,
    progress: Progress,
    odometer: _Follow | None = None,
) -> _Selection:
    selection = _Selection()
    # Bound at the first frame not skipped: ``current`` starts as a label no frame has.
    selector: KeyframeSelector
    current: Any = object()
    for index, timestamp, image, filename, original in frames:
        label = _label_at(timestamp, segments, tag) if (segments or tag is not None) else None
        selection.frames_seen += 1
        selection.last_timestamp_s = timestamp
        if odometer is not None:
            odometer.offer(timestamp, image)
        if expected:
            progress(min(0.7, 0.7 * selection.frames_seen / expected), f"key frames: {selection.frames_seen} frames")
        if label == "skip":
            current = label
            continue
        selection.seen_by_label[label] = selection.seen_by_label.get(label, 0) + 1
        if label != current:
            # A new place starts a new selection, so every segment keeps at least its first frame.
            selector, current = KeyframeSelector(settings.keyframe_threshold), label
        if selector.offer(gist(image)):
            data = original
            if data is None:
                ok, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
                if not ok:
                    raise InvalidInput(f"video frame {index} could not be encoded as JPEG")
                data = buffer.tobytes()
            selection.kept.append(_Kept(index, round(float(timestamp), 3), filename, data, label))
    if selection.frames_seen == 0:
        raise InvalidInput("the walk has no frames")
    return selection


def run_walk_job(context: JobContext, spec: JobSpec, progress: Progress) -> dict[str, Any]:
    """Job handler (kind ``walk``). On any failure the walk is marked failed, its
    upload is deleted and no image is stored; the error is re-raised for the job."""
    walk_id = int(spec.params["walk_id"])
    try:
        return _run(context, walk_id, progress, spec.params.get("odometry"))
    except BaseException as exc:
        detail = exc.detail if isinstance(exc, WayfinderError) else f"{type(exc).__name__}: {exc}"
        try:
            with session_scope(context.session_factory) as session:
                # Conditional: a walk another run stored or proposed meanwhile keeps its state.
                failed = rowcount(
                    session,
                    update(Walk)
                    .where(Walk.id == walk_id, Walk.state.in_(("queued", "processing")))
                    .values(state="failed", error=detail),
                )
                if failed:
                    session.execute(delete(WalkUpload).where(WalkUpload.walk_id == walk_id))
        except Exception:  # the job's own failure is the one to report
            log.exception("walk %s: could not record the failure", walk_id)
        raise


def _run(context: JobContext, walk_id: int, progress: Progress, spec_odometry: dict[str, Any] | None) -> dict[str, Any]:
    settings = context.settings
    with session_scope(context.session_factory) as session:
        walk = session.get(Walk, walk_id)
        if walk is None:
            raise NotFound(f"walk {walk_id} no longer exists")
        if walk.state not in ("queued", "processing"):  # a replayed job: the walk is done already
            raise Conflict(f"walk {walk_id} is {walk.state} already; its job has nothing left to do")
        walk.state = "processing"
        building_id, mode, source, tag, name = walk.building_id, walk.mode, walk.source, walk.tag, walk.name
        options = OdometryOptions(**(spec_odometry or {}))
        segments = [Segment(**s) for s in walk.segments] if walk.segments else None
        uploads = list(
            session.scalars(select(WalkUpload).where(WalkUpload.walk_id == walk_id).order_by(WalkUpload.position))
        )
    if not uploads:
        raise InvalidInput(f"walk {walk_id} has no uploaded data left")
    progress(0.01, "sampling frames")
    follow = _Follow(options) if mode == "propose" else None
    if source == "video":
        upload = uploads[0]
        with _VideoFile(Upload(upload.filename, upload.content)) as path:
            info = video.probe_video(path)
            expected = (math.ceil(info.duration_s * settings.walk_sample_fps) + 1) if info.duration_s else None
            frames = _frames(settings, source, uploads, path)
            selection = _select(settings, frames, segments, tag, expected, progress, follow)
    else:
        frames = _frames(settings, source, uploads, None)
        selection = _select(settings, frames, segments, tag, len(uploads), progress, follow)
    uploads.clear()  # the bytes are in the key frames now; let the rest go
    summary = {
        "walk_id": walk_id,
        "mode": mode,
        "source": source,
        "threshold": settings.keyframe_threshold,
        "sample_fps": settings.walk_sample_fps if source == "video" else settings.walk_frames_fps,
        "frames_seen": selection.frames_seen,
        "frames_kept": len(selection.kept),
        "duration_s": round(selection.last_timestamp_s, 3),
    }
    if mode == "map":
        return _store_mapped(context, walk_id, building_id, name, tag, segments, selection, summary, progress)
    assert follow is not None
    return _propose(context, walk_id, building_id, selection, summary, progress, follow, options)


def _store_mapped(
    context: JobContext,
    walk_id: int,
    building_id: int,
    name: str,
    tag: str | None,
    segments: list[Segment] | None,
    selection: _Selection,
    summary: dict[str, Any],
    progress: Progress,
) -> dict[str, Any]:
    # A map walk has a tag or segments, so each kept frame's label is one of these.
    tag_of: dict[int | None, str] = {i: s.tag for i, s in enumerate(segments or [])}
    if tag is not None:
        tag_of[-1] = tag
    items = [images.IngestItem(k.filename, k.data, tag_of[k.label], name, k.frame) for k in selection.kept]
    progress(0.75, f"extracting features of {len(items)} key frames")
    with session_scope(context.session_factory) as session:
        results = images.ingest(session, context.settings, building_id, items)
        walk = session.get(Walk, walk_id)
        if walk is None:
            raise NotFound(f"walk {walk_id} was deleted while it was processed")
        per_label: dict[int | None, dict[str, Any]] = {}
        for kept, result in zip(selection.kept, results, strict=True):
            entry = per_label.setdefault(kept.label, {"frames_kept": 0, "stored": 0, "duplicates": 0, "image_ids": []})
            entry["frames_kept"] += 1
            entry["duplicates" if result.duplicate else "stored"] += 1
            entry["image_ids"].append(result.image.id)
        empty = {"frames_kept": 0, "stored": 0, "duplicates": 0, "image_ids": []}
        report = {
            **summary,
            "stored": sum(not r.duplicate for r in results),
            "duplicates": sum(r.duplicate for r in results),
            "image_ids": [r.image.id for r in results],
            "segments": [
                {"index": i, **s.to_dict(), "frames_seen": selection.seen_by_label.get(i, 0), **per_label.get(i, empty)}
                for i, s in enumerate(segments or [])
            ],
        }
        if tag is not None:
            report["outside_segments" if segments else "tagged"] = {
                "tag": tag,
                "frames_seen": selection.seen_by_label.get(-1, 0),
                **per_label.get(-1, empty),
            }
        walk.state, walk.result, walk.error = "stored", report, None
        session.execute(delete(WalkUpload).where(WalkUpload.walk_id == walk_id))
    return report


def _propose(
    context: JobContext,
    walk_id: int,
    building_id: int,
    selection: _Selection,
    summary: dict[str, Any],
    progress: Progress,
    follow: _Follow,
    options: OdometryOptions,
) -> dict[str, Any]:
    settings = context.settings
    serving = context.registry.get(building_id)
    with context.session_factory() as session:
        place_graph = load_graph(session, building_id)
    chosen = parse_tests(None, 1)
    answers: list[tuple[str | None, str | None, str, float]] = []
    for i, kept in enumerate(selection.kept):
        views = describe(serving, settings, [(kept.filename, kept.data)])
        body = answer(serving, place_graph, settings, views, chosen)
        # Only a "localized" answer names a known place; uncertain and not_found are "nothing known".
        localized = body["status"] == "localized"
        answers.append(
            (
                body["tag"] if localized else None,
                body["name"] if localized else None,
                body["status"],
                float(body["confidence"]),
            )
        )
        progress(0.7 + 0.25 * (i + 1) / len(selection.kept), f"localizing key frame {i + 1}/{len(selection.kept)}")

    proposal_segments: list[dict[str, Any]] = []
    for position, (kept, (label, place_name, status, confidence)) in enumerate(
        zip(selection.kept, answers, strict=True)
    ):
        if not proposal_segments or proposal_segments[-1]["tag"] != label:
            proposal_segments.append(
                {
                    "index": len(proposal_segments),
                    "matched": label is not None,
                    "tag": label,
                    "name": place_name,
                    "keyframes": [],
                    "confidences": [],
                    "statuses": {},
                    "start_s": kept.timestamp_s,
                }
            )
        segment = proposal_segments[-1]
        segment["keyframes"].append(position)
        segment["confidences"].append(confidence)
        segment["statuses"][status] = segment["statuses"].get(status, 0) + 1
        kept.label = segment["index"]
    for i, segment in enumerate(proposal_segments):
        following = proposal_segments[i + 1]["start_s"] if i + 1 < len(proposal_segments) else None
        segment["end_s"] = following if following is not None else round(selection.last_timestamp_s, 3)
        confidences = segment.pop("confidences")
        segment["frames"] = len(segment["keyframes"])
        segment["confidence"] = round(sum(confidences) / len(confidences), 4)
    proposal = {
        **summary,
        "index_version": serving.version,
        "segments": proposal_segments,
        "matched": [s["index"] for s in proposal_segments if s["matched"]],
        "unmatched": [s["index"] for s in proposal_segments if not s["matched"]],
        **_walked(follow, options, place_graph, proposal_segments, selection.kept),
    }
    progress(0.97, "saving the proposal")
    with session_scope(context.session_factory) as session:
        walk = session.get(Walk, walk_id)
        if walk is None:
            raise NotFound(f"walk {walk_id} was deleted while it was processed")
        for position, kept in enumerate(selection.kept):
            session.add(
                WalkKeyframe(
                    walk_id=walk_id,
                    position=position,
                    frame=kept.frame,
                    timestamp_s=kept.timestamp_s,
                    segment=int(kept.label or 0),
                    filename=kept.filename[:300],
                    content=kept.data,
                )
            )
        walk.state, walk.proposal, walk.error = "proposed", proposal, None
        session.execute(delete(WalkUpload).where(WalkUpload.walk_id == walk_id))
    return proposal


def _walked(
    follow: _Follow,
    options: OdometryOptions,
    place_graph: BuildingGraph,
    segments: list[dict[str, Any]],
    kept: list[_Kept],
) -> dict[str, Any]:
    """The proposal's ``path``, ``proposed_edges`` and ``proposed_layout`` (see ``confirm_walk``).

    Edges join consecutive matched segments naming different places (an unmatched stretch
    between them is walked as part of the edge); a pair of places met twice keeps its first
    edge. The layout is the path's frame moved onto the places that have coordinates
    (``odometry.fit_layout``), for every segment whose place has none.
    """
    if follow.odometer is None:
        return {"path": {"error": follow.stopped}, "proposed_edges": [], "proposed_layout": []}
    config = follow.odometer.config
    track = follow.odometer.track()
    visits = [odometry.Visit(s["start_s"], s["end_s"]) for s in segments]
    walked = odometry.propose(track, visits, config, options.steps, options.step_length_m)
    anchors = np.array([[p.x, p.y] for p in walked.places], np.float64).reshape(-1, 2)
    known = {
        i: xy
        for i, s in enumerate(segments)
        if s["tag"] in place_graph and (xy := place_graph.place(s["tag"]).position) is not None
    }
    frame = odometry.fit_layout(anchors, known)
    laid = frame.apply(anchors)
    positions, headings = odometry.locate(track, [k.timestamp_s for k in kept])
    keyframe_xy = frame.apply(positions * walked.metres_per_moving_s)

    def heading(value: float) -> float:
        return round((value + frame.rotation_degrees) % 360.0, 1)

    matched = [i for i, s in enumerate(segments) if s["matched"]]
    places = odometry.propose(track, [visits[i] for i in matched], config, options.steps, options.step_length_m)
    edges: list[dict[str, Any]] = []
    joined: set[frozenset[str]] = set()
    for edge in places.edges:
        a, b = segments[matched[edge.source]], segments[matched[edge.target]]
        pair = frozenset((a["tag"], b["tag"]))
        if len(pair) < 2 or pair in joined:
            continue
        joined.add(pair)
        edges.append(
            {
                "from": a["tag"],
                "to": b["tag"],
                "from_segment": a["index"],
                "to_segment": b["index"],
                "steps": edge.steps,
                "distance_m": edge.distance_m,
                "turn": edge.turn_degrees,
                "unsure": edge.unsure,
            }
        )
    kinds = [p.kind for p in track.pairs]
    return {
        "path": {
            "scale": walked.scale,
            "total_steps": walked.total_steps,
            "step_length_m": walked.metres_per_step,
            "moving_s": walked.moving_s,
            "frames": len(track),
            "pairs": {kind: kinds.count(kind) for kind in odometry.MOTION_KINDS},
            "unsure": [list(span) for span in walked.unsure_spans],
            "bridged": [list(span) for span in walked.bridged_spans],
            "keyframes": [
                {
                    "position": position,
                    "time_s": k.timestamp_s,
                    "x": round(float(xy[0]), 2),
                    "y": round(float(xy[1]), 2),
                    "heading": heading(float(h)),
                }
                for position, (k, xy, h) in enumerate(zip(kept, keyframe_xy, headings))
            ],
            "segments": [
                {
                    "index": s["index"],
                    "tag": s["tag"],
                    "time_s": fix.time_s,
                    "x": round(float(xy[0]), 2),
                    "y": round(float(xy[1]), 2),
                    "heading": heading(fix.heading_degrees),
                    "steps_at": round(fix.steps_at, 1),
                }
                for s, fix, xy in zip(segments, walked.places, laid)
            ],
        },
        "proposed_edges": edges,
        "proposed_layout": _layout(segments, laid, known),
    }


def _layout(segments: list[dict[str, Any]], laid: np.ndarray, known: dict[int, Any]) -> list[dict[str, Any]]:
    """x/y for the segments whose place has none: a place's first segment, and every unmatched one."""
    layout, placed = [], set()
    for i, (segment, xy) in enumerate(zip(segments, laid)):
        if i in known or (segment["tag"] is not None and segment["tag"] in placed):
            continue
        if segment["tag"] is not None:
            placed.add(segment["tag"])
        layout.append(
            {
                "segment": segment["index"],
                "tag": segment["tag"],
                "x": round(float(xy[0]), 2),
                "y": round(float(xy[1]), 2),
            }
        )
    return layout


def _turn_words(turn: float | None) -> str:
    if turn is None:
        return "no turn known"
    if abs(turn) < STRAIGHT_DEGREES:
        return f"straight on ({turn:+.0f} deg)"
    if abs(turn) > AROUND_DEGREES:
        return f"turn around ({turn:+.0f} deg)"
    return f"turn {'left' if turn > 0 else 'right'} {abs(turn):.0f} deg"


def proposal_lines(proposal: dict[str, Any]) -> list[str]:
    """A proposal for people: its segments, proposed edges (with turns) and coordinates."""
    lines = []
    path = proposal.get("path") or {}
    where = {s["index"]: s for s in path.get("segments", [])}
    for segment in proposal.get("segments", []):
        place = where.get(segment["index"], {})
        at = f" at ({place['x']:.1f}, {place['y']:.1f}) m" if place else ""
        name = segment["tag"] if segment["matched"] else "unmatched (a new place?)"
        lines.append(
            f"segment {segment['index']}: {name}, {segment['start_s']:.1f}-{segment['end_s']:.1f} s, "
            f"{segment['frames']} key frames{at}"
        )
    if path.get("error"):
        lines.append(f"no path: {path['error']}")
    for edge in proposal.get("proposed_edges", []):
        unsure = " (unsure)" if edge["unsure"] else ""
        lines.append(f"edge {edge['from']} -> {edge['to']}: {edge['steps']} steps, {_turn_words(edge['turn'])}{unsure}")
    for point in proposal.get("proposed_layout", []):
        lines.append(
            f"layout: segment {point['segment']} ({point['tag'] or 'unmatched'}) at x={point['x']}, y={point['y']}"
        )
    if path.get("unsure"):
        lines.append("unsure (frames lost): " + ", ".join(f"{a:.1f}-{b:.1f} s" for a, b in path["unsure"]))
    return lines


def proposal_graph(proposal: dict[str, Any]) -> dict[str, Any]:
    """The proposal as a graph document to review: ``nodes`` (matched places and, as
    ``segment-<i>``, the unmatched segments) with the proposed x/y, and ``edges``."""
    layout = {p["segment"]: p for p in proposal.get("proposed_layout", [])}
    nodes, seen = [], set()
    for segment in proposal.get("segments", []):
        tag = segment["tag"] if segment["matched"] else f"segment-{segment['index']}"
        if tag in seen:
            continue
        seen.add(tag)
        point = layout.get(segment["index"])
        nodes.append(
            {
                "tag": tag,
                "name": segment["name"] or f"unmatched segment {segment['index']}",
                "x": point["x"] if point else None,
                "y": point["y"] if point else None,
            }
        )
    edges = [{"from": e["from"], "to": e["to"], "steps": e["steps"]} for e in proposal.get("proposed_edges", [])]
    return {"nodes": nodes, "edges": edges}


# ---------------------------------------------------------------- confirm


def _check_edges_and_layout(
    building_id: int, tags: set[str], edges: Sequence[EdgeDecision], layout: Sequence[PlaceXY]
) -> None:
    for i, edge in enumerate(edges):
        for end in (edge.from_tag, edge.to_tag):
            if end not in tags:
                raise InvalidInput(
                    f"edges[{i}]: {end!r} is not a node of building {building_id} nor a new place of this walk",
                    extra={"tag": end},
                )
    seen: set[str] = set()
    for i, point in enumerate(layout):
        if point.tag not in tags:
            raise InvalidInput(
                f"layout[{i}].tag {point.tag!r} is not a node of building {building_id} nor a new place of this walk",
                extra={"tag": point.tag},
            )
        if point.tag in seen:
            raise InvalidInput(f"layout[{i}]: {point.tag!r} is placed twice", extra={"tag": point.tag})
        seen.add(point.tag)


def _change_graph(
    session: Session,
    building_id: int,
    new_places: list[NewPlaceSpec],
    edges: Sequence[EdgeDecision],
    layout: Sequence[PlaceXY],
) -> dict[str, Any]:
    """New places, confirmed edges and coordinates in one graph replacement; what changed."""
    # The building's row first: the graph read next is the one this replacement follows.
    hold_building(session, building_id, graph_version=Building.graph_version)
    current_nodes, current_edges = graph_service.get_graph(session, building_id)
    xy = {p.tag: (p.x, p.y) for p in layout}
    nodes = [graph_service.NodeSpec(n.tag, n.name, n.floor, *xy.get(n.tag, (n.x, n.y))) for n in current_nodes]
    nodes += [graph_service.NodeSpec(p.tag, p.name, p.floor, *xy.get(p.tag, (None, None))) for p in new_places]
    specs = [graph_service.EdgeSpec(a, b, e.steps, e.via, e.bidirectional) for e, a, b in current_edges]
    specs += [graph_service.EdgeSpec(p.tag, c.tag, c.steps, c.via) for p in new_places for c in p.connect_to]
    report = []
    for edge in edges:
        pair = {edge.from_tag, edge.to_tag}
        same = [i for i, e in enumerate(specs) if {e.from_tag, e.to_tag} == pair and e.via == edge.via]
        if same:
            for i in same:
                specs[i] = replace(specs[i], steps=edge.steps)
        else:
            specs.append(graph_service.EdgeSpec(edge.from_tag, edge.to_tag, edge.steps, edge.via))
        report.append(
            {"from": edge.from_tag, "to": edge.to_tag, "steps": edge.steps, "action": "updated" if same else "added"}
        )
    graph_service.replace_graph(session, building_id, nodes, specs)
    return {"edges": report, "layout": [{"tag": p.tag, "x": p.x, "y": p.y} for p in layout]}


def confirm_walk(
    session: Session,
    settings: Settings,
    building_id: int,
    walk_id: int,
    decisions: list[Decision],
    edges: Sequence[EdgeDecision] = (),
    layout: Sequence[PlaceXY] = (),
) -> Walk:
    """Store the confirmed segments of a proposal in the caller's transaction.

    Segments not listed are skipped. New places, the confirmed ``edges`` (an edge
    between two places already joined on foot replaces its steps) and ``layout`` (x/y
    of existing or new places) change the graph in one replacement (validated as ``PUT
    /graph`` validates, the graph's version counts up) before the key frames are stored.
    Raises ``Conflict`` (the walk is not awaiting confirmation), ``InvalidInput`` /
    ``InvalidGraph`` (422: bad index, unknown or taken tag, bad edge or coordinates).
    """
    # Claimed first, by the transaction's first statement (a write: it waits for any other
    # writer rather than reading a snapshot that one could change): of two confirms at once,
    # the second finds the walk stored and gets 409, where it used to store the same places
    # again and fail on their unique tags with a 500. An error later rolls the claim back.
    claimed = rowcount(
        session,
        update(Walk)
        .where(Walk.id == walk_id, Walk.building_id == building_id, Walk.state == "proposed")
        .values(state="stored"),
    )
    walk = get_walk(session, building_id, walk_id)
    if claimed != 1 or not walk.proposal:
        raise Conflict(f"walk {walk_id} is {walk.state}, not awaiting confirmation")
    proposed = walk.proposal["segments"]
    seen: set[int] = set()
    for i, decision in enumerate(decisions):
        if not 0 <= decision.index < len(proposed):
            raise InvalidInput(
                f"segments[{i}].index {decision.index} is not a proposed segment (0..{len(proposed) - 1})"
            )
        if decision.index in seen:
            raise InvalidInput(f"segments[{i}]: segment {decision.index} is listed twice")
        seen.add(decision.index)

    existing = set(graph_service.nodes_by_tag(session, building_id))
    new_places = [d.new_place for d in decisions if d.new_place is not None]
    new_tags: set[str] = set()
    for place in new_places:
        if place.tag in existing:
            raise InvalidInput(
                f"new place {place.tag!r} is already a node of building {building_id}; "
                'confirm the segment with "tag" instead',
                extra={"tag": place.tag},
            )
        if place.tag in new_tags:
            raise InvalidInput(f"new place {place.tag!r} is given twice", extra={"tag": place.tag})
        new_tags.add(place.tag)
    for i, decision in enumerate(decisions):
        if decision.tag is not None and decision.tag not in existing | new_tags:
            raise InvalidInput(
                f"segments[{i}].tag {decision.tag!r} is not a node of building {building_id}",
                extra={"tag": decision.tag},
            )
    _check_edges_and_layout(building_id, existing | new_tags, edges, layout)
    graph_report: dict[str, Any] = {"edges": [], "layout": []}
    if new_places or edges or layout:
        graph_report = _change_graph(session, building_id, new_places, edges, layout)

    # Not skipped: exactly one of tag and new_place is set (Decision), which mypy cannot see.
    tag_for = {d.index: (d.tag or d.new_place.tag) for d in decisions if not d.skip}  # type: ignore[union-attr]
    keyframes = list(
        session.scalars(select(WalkKeyframe).where(WalkKeyframe.walk_id == walk_id).order_by(WalkKeyframe.position))
    )
    chosen = [k for k in keyframes if k.segment in tag_for]
    items = [images.IngestItem(k.filename, k.content, tag_for[k.segment], walk.name, k.frame) for k in chosen]
    results = images.ingest(session, settings, building_id, items) if items else []
    by_segment: dict[int, dict[str, Any]] = {}
    for kept, result in zip(chosen, results, strict=True):
        entry = by_segment.setdefault(kept.segment, {"stored": 0, "duplicates": 0, "image_ids": []})
        entry["duplicates" if result.duplicate else "stored"] += 1
        entry["image_ids"].append(result.image.id)
    decided = {d.index: d for d in decisions}
    report_segments = []
    for segment in proposed:
        choice = decided.get(segment["index"])
        action = "skip" if choice is None or choice.skip else "new_place" if choice.new_place else "tag"
        report_segments.append(
            {
                "index": segment["index"],
                "action": action,
                "tag": tag_for.get(segment["index"]),
                "frames": segment["frames"],
                **by_segment.get(segment["index"], {"stored": 0, "duplicates": 0, "image_ids": []}),
            }
        )
    walk.result = {
        "walk_id": walk_id,
        "mode": "propose",
        "confirmed": True,
        "stored": sum(not r.duplicate for r in results),
        "duplicates": sum(r.duplicate for r in results),
        "image_ids": [r.image.id for r in results],
        "created_places": [p.tag for p in new_places],
        "segments": report_segments,
        **graph_report,
    }
    walk.state = "stored"
    session.execute(delete(WalkKeyframe).where(WalkKeyframe.walk_id == walk_id))
    session.flush()
    return walk
