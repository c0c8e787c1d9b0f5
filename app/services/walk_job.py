"""The ``walk`` job: a stored walk upload becomes key frames (``walks`` has the request).

``run_walk_job`` samples the frames (``app.vision.video``), computes GIST and keeps a key
frame whenever the distance to the last key frame exceeds ``walks.KEYFRAMES.threshold``
(``app.vision.keyframes``). Then, by mode:

- ``map`` (a tagged walk): the key frames are stored as images through
  ``services.images.ingest`` (features, duplicates) in one transaction together
  with the walk's result and the deletion of its upload, so a failed job stores
  no image at all.
- ``propose`` (an untagged walk on a trained building): the walk's odometry runs beside
  the selection, and ``walk_proposal.propose`` localizes the key frames and keeps the
  proposal until ``walk_confirm.confirm_walk``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import cv2
import numpy as np
from sqlalchemy import delete, select, update

from app.config import Settings
from app.db import rowcount, session_scope
from app.errors import Conflict, InvalidImage, InvalidInput, NotFound, WayfinderError
from app.models import Walk, WalkUpload
from app.services import images, walk_proposal, walks
from app.services.jobs import JobContext, JobSpec, Progress
from app.services.walks import OdometryOptions, Segment, Upload, VideoFile, video_config
from app.vision import decode, odometry, video
from app.vision.gist import gist
from app.vision.keyframes import KeyframeSelector

__all__ = ["run_walk_job"]

log = logging.getLogger(__name__)

_JPEG_QUALITY = 90


@dataclass
class Kept:
    """A key frame the selection kept, with its bytes (the upload's, or a JPEG of the video frame)."""

    frame: int
    timestamp_s: float
    filename: str
    data: bytes
    label: int | None  # index into the requested segments, -1 for the walk's tag, None (propose)


class Follow:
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
class Selection:
    """What key-frame selection kept of a walk, and how many frames it saw (by label)."""

    kept: list[Kept] = field(default_factory=list)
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
        for index, (timestamp, frame) in enumerate(video.sample_frames(path, **video_config(settings))):
            yield index, timestamp, frame, f"frame_{index:06d}.jpg", None
        return
    config = decode.DecodeConfig(max_long_side=images.feature_config().long_side, max_pixels=settings.max_image_pixels)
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
    odometer: Follow | None = None,
) -> Selection:
    selection = Selection()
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
            selector, current = KeyframeSelector(walks.KEYFRAMES.threshold), label
        if selector.offer(gist(image)):
            data = original
            if data is None:
                ok, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
                if not ok:
                    raise InvalidInput(f"video frame {index} could not be encoded as JPEG")
                data = buffer.tobytes()
            selection.kept.append(Kept(index, round(float(timestamp), 3), filename, data, label))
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
    follow = Follow(options) if mode == "propose" else None
    if source == "video":
        upload = uploads[0]
        with VideoFile(Upload(upload.filename, upload.content)) as path:
            info = video.probe_video(path)
            expected = (math.ceil(info.duration_s * walks.KEYFRAMES.sample_fps) + 1) if info.duration_s else None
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
        "threshold": walks.KEYFRAMES.threshold,
        "sample_fps": walks.KEYFRAMES.sample_fps if source == "video" else settings.walk_frames_fps,
        "frames_seen": selection.frames_seen,
        "frames_kept": len(selection.kept),
        "duration_s": round(selection.last_timestamp_s, 3),
    }
    if mode == "map":
        return _store_mapped(context, walk_id, building_id, name, tag, segments, selection, summary, progress)
    assert follow is not None
    return walk_proposal.propose(context, walk_id, building_id, selection, summary, progress, follow, options)


def _store_mapped(
    context: JobContext,
    walk_id: int,
    building_id: int,
    name: str,
    tag: str | None,
    segments: list[Segment] | None,
    selection: Selection,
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
