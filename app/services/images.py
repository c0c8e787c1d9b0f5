"""Image ingest: validate, de-duplicate and extract features, then store all or nothing.

Every file of a batch is checked and analysed before anything is written, so one
bad file leaves the database untouched. Identical bytes already stored in the
building come back as the existing image with ``duplicate=True``, which makes
re-running an import safe.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from typing import Protocol, TypeVar

import cv2
from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, defer

from app.config import Settings
from app.db import broken_reference, rowcount
from app.errors import Conflict, InvalidImage, NotFound, PayloadTooLarge, WayfinderError
from app.models import Image, ImageFeatures, Node
from app.services.buildings import get_building
from app.services.graph import node_by_tag
from app.services.jobs import active_job
from app.services.serving import IndexRegistry
from app.vision import decode, features


class _Walked(Protocol):
    """A row of a walk: ``walk_batches`` keeps one tag and one walk per run."""

    @property
    def tag(self) -> object: ...

    @property
    def walk(self) -> object: ...


T = TypeVar("T", bound=_Walked)

__all__ = [
    "walk_batches",
    "named_error",
    "IngestItem",
    "IngestResult",
    "Analysed",
    "FEATURES",
    "feature_config",
    "analyse",
    "ingest",
    "list_images",
    "get_image",
    "delete_image",
    "known_hashes",
    "sha256_hex",
    "stale_feature_ids",
    "reanalyse",
]

MapFn = Callable[[Callable, Iterable], Iterator]

#: The feature recipe every image is analysed with (long side 640, upright SIFT: chosen on
#: ie-tower-dev, docs/decisions/0005). Each image's features and each index record it.
FEATURES = features.FeatureConfig()


@dataclass(frozen=True)
class IngestItem:
    """One file to store: ``data`` is the encoded JPEG or PNG as uploaded."""

    filename: str
    data: bytes
    tag: str
    walk: str | None = None
    order: int | None = None


@dataclass(frozen=True)
class Analysed:
    info: decode.ImageInfo
    feats: features.Features


@dataclass
class IngestResult:
    image: Image
    tag: str
    keypoints: int
    duplicate: bool


def walk_batches(rows: Sequence[T], size: int, position: Callable[[T], int | None]) -> Iterator[list[T]]:
    """Runs of at most ``size`` rows with one ``tag`` and ``walk`` and consecutive
    ``position`` values: each run can be one upload request (``order`` = its first
    position). Rows are taken in the given order."""
    batch: list[T] = []
    for row in rows:
        if batch:
            last = batch[-1]
            here, before = position(row), position(last)
            follows = (here is None and before is None) or (
                here is not None and before is not None and here == before + 1
            )
            if len(batch) >= size or row.tag != last.tag or row.walk != last.walk or not follows:
                yield batch
                batch = []
        batch.append(row)
    if batch:
        yield batch


def feature_config() -> features.FeatureConfig:
    """``FEATURES``, read when called (tests replace it to act as a server with another recipe)."""
    return FEATURES


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def analyse(data: bytes, settings: Settings) -> Analysed:
    """Header checks, bounded decode and SIFT. Raises ``InvalidImage``/``PayloadTooLarge``."""
    if len(data) > settings.max_upload_bytes:
        raise PayloadTooLarge(f"file is {len(data)} bytes; the limit is {settings.max_upload_bytes}")
    info = decode.probe(data)
    return Analysed(info, describe_as(data, settings, feature_config()))


def describe_as(
    data: bytes, settings: Settings, config: features.FeatureConfig, on_grid: bool | None = None
) -> features.Features:
    """An image's features with ``config``: on the dense grid or at detections as
    ``on_grid`` says (None: by the image's size, as at ingest; ``features.extract``)."""
    decode_config = decode.DecodeConfig(max_long_side=config.long_side, max_pixels=settings.max_image_pixels)
    return features.extract(decode.decode_gray(data, decode_config), config, on_grid=on_grid)


def stale_feature_ids(session: Session, building_id: int) -> list[int]:
    """Ids (ascending) of the building's images whose stored features were made with another
    feature recipe than ``feature_config()`` (an older version's)."""
    wanted = feature_config()
    rows = session.execute(
        select(ImageFeatures.image_id, ImageFeatures.config)
        .join(Image, Image.id == ImageFeatures.image_id)
        .where(Image.building_id == building_id)
        .order_by(ImageFeatures.image_id)
    )
    return [int(image_id) for image_id, config in rows if features.config_from_record(config or {}) != wanted]


def reanalyse(session: Session, settings: Settings, image_ids: Sequence[int], map_fn: MapFn = map) -> int:
    """Extract the features of ``image_ids`` again from their stored originals, with
    ``feature_config()``, and replace the stored ones (images without stored features
    are skipped). Returns how many were redone."""
    pairs = list(
        session.execute(
            select(Image, ImageFeatures)
            .join(ImageFeatures, ImageFeatures.image_id == Image.id)
            .where(Image.id.in_(list(image_ids)))
            .order_by(Image.id)
        )
    )
    config = asdict(feature_config())
    analysed = map_fn(lambda pair: analyse(pair[0].content, settings), pairs)
    for (_, row), result in zip(pairs, analysed, strict=True):
        for name, value in _feature_columns(result.feats, config).items():
            setattr(row, name, value)
    session.flush()
    return len(pairs)


def _feature_columns(feats: features.Features, config: dict) -> dict:
    """The ``ImageFeatures`` columns that store ``feats``, made with ``config``."""
    kp_blob, desc_blob = features.to_blobs(feats)
    width, height = feats.image_size
    return {
        "n_keypoints": len(feats),
        "keypoints": kp_blob,
        "descriptors": desc_blob,
        "analysed_width": width,
        "analysed_height": height,
        "config": dict(config),
    }


def named_error(filename: str, exc: WayfinderError) -> WayfinderError:
    """The same error class with the file's name in front of the message."""
    if type(exc).__init__ is WayfinderError.__init__:
        return type(exc)(f"{filename}: {exc.detail}", extra=exc.extra)
    return exc


def known_hashes(session: Session, building_id: int, hashes: Iterable[str]) -> dict[str, Image]:
    hashes = list(set(hashes))
    found: dict[str, Image] = {}
    for start in range(0, len(hashes), 500):
        chunk = hashes[start : start + 500]
        query = (
            select(Image).options(defer(Image.content)).where(Image.building_id == building_id, Image.sha256.in_(chunk))
        )
        for image in session.scalars(query):
            found[image.sha256] = image
    return found


def ingest(
    session: Session,
    settings: Settings,
    building_id: int,
    items: list[IngestItem],
    map_fn: MapFn = map,
) -> list[IngestResult]:
    """Store ``items`` in one flush, or raise and store nothing.

    ``map_fn`` runs the CPU-bound analysis (e.g. a thread pool's ``map``).
    Raises ``NotFound`` (building or tag), ``InvalidImage`` (422), ``PayloadTooLarge`` (413).
    """
    get_building(session, building_id)
    nodes: dict[str, Node] = {}
    for item in items:
        if item.tag not in nodes:
            nodes[item.tag] = node_by_tag(session, building_id, item.tag)
    for item in items:
        if len(item.data) > settings.max_upload_bytes:
            raise PayloadTooLarge(
                f"{item.filename}: file is {len(item.data)} bytes; the limit is {settings.max_upload_bytes}"
            )
    hashes = [sha256_hex(item.data) for item in items]
    stored = known_hashes(session, building_id, hashes)
    first_of: dict[str, int] = {}
    to_analyse: list[int] = []
    for i, digest in enumerate(hashes):
        if digest not in stored and digest not in first_of:
            first_of[digest] = i
            to_analyse.append(i)

    def run(i: int) -> Analysed | WayfinderError:
        try:
            return analyse(items[i].data, settings)
        except WayfinderError as exc:
            return named_error(items[i].filename, exc)
        except (cv2.error, ValueError) as exc:  # a decoder failure is a bad file, not a server error
            return InvalidImage(f"{items[i].filename}: the image could not be decoded ({type(exc).__name__})")

    analysed = dict(zip(to_analyse, map_fn(run, to_analyse), strict=True))
    for i in to_analyse:  # report the first bad file in upload order
        if isinstance(analysed[i], WayfinderError):
            raise analysed[i]

    config = asdict(feature_config())
    results: list[IngestResult] = []
    created: dict[str, IngestResult] = {}
    tag_of_node = {node.id: tag for tag, node in nodes.items()}
    for i, (item, digest) in enumerate(zip(items, hashes, strict=True)):
        if digest in stored:
            image = stored[digest]
            tag = tag_of_node.get(image.node_id) or session.get_one(Node, image.node_id).tag
            results.append(IngestResult(image, tag, _keypoint_count(session, image.id), True))
            continue
        if digest in created:
            earlier = created[digest]
            results.append(IngestResult(earlier.image, earlier.tag, earlier.keypoints, True))
            continue
        result = analysed[i]
        assert isinstance(result, Analysed)
        image = Image(
            building_id=building_id,
            node_id=nodes[item.tag].id,
            walk=item.walk,
            order=item.order,
            content=item.data,
            content_type=f"image/{result.info.format}",
            width=result.info.width,
            height=result.info.height,
            sha256=digest,
            byte_size=len(item.data),
        )
        session.add(image)
        image_features = ImageFeatures(**_feature_columns(result.feats, config))
        created[digest] = IngestResult(image, item.tag, len(result.feats), False)
        results.append(created[digest])
        image.features = image_features
    try:
        session.flush()
    except IntegrityError as exc:
        if broken_reference(exc):
            raise NotFound(
                f"building {building_id}, or one of the places {sorted({i.tag for i in items})}, was "
                "deleted while the upload was stored; nothing was saved"
            ) from exc
        raise Conflict("another upload stored the same image at the same time; retry the request") from exc
    return results


def _keypoint_count(session: Session, image_id: int) -> int:
    return int(session.scalar(select(ImageFeatures.n_keypoints).where(ImageFeatures.image_id == image_id)) or 0)


def list_images(session: Session, building_id: int, tag: str | None = None) -> list[tuple[Image, str, int]]:
    """[(image, tag, keypoints)] ordered by id; ``tag`` filters (``NotFound`` if unknown)."""
    get_building(session, building_id)
    query = (
        select(Image, Node.tag, ImageFeatures.n_keypoints)
        .options(defer(Image.content))
        .join(Node, Node.id == Image.node_id)
        .outerjoin(ImageFeatures, ImageFeatures.image_id == Image.id)
        .where(Image.building_id == building_id)
        .order_by(Image.id)
    )
    if tag is not None:
        node_by_tag(session, building_id, tag)
        query = query.where(Node.tag == tag)
    return [(image, node_tag, int(n or 0)) for image, node_tag, n in session.execute(query)]


def get_image(session: Session, building_id: int, image_id: int) -> Image:
    image = session.get(Image, image_id)
    if image is None or image.building_id != building_id:
        get_building(session, building_id)  # an unknown building is named as such
        raise NotFound(f"image {image_id} does not exist in building {building_id}")
    return image


def delete_image(session: Session, registry: IndexRegistry, building_id: int, image_id: int) -> None:
    """Delete one image. Refused (409) while the building trains (the job reads the
    building's images).

    An image of the serving index may be deleted: that index keeps serving from memory
    (it still matches the image) until the next training, incremental or full, leaves
    it out; the building's ``index.reason`` says so meanwhile. After a restart the
    stored index loads without the deleted images (``app.services.serving.load_serving_index``).
    ``registry`` is kept for callers; the policy no longer needs it.
    """
    image = get_image(session, building_id, image_id)
    training = active_job(session, building_id, "train")
    if training is not None:
        raise Conflict(f"building {building_id} is training (job {training.id}); delete images after it finishes")
    # A statement, so that of two deletes at once the second is told (PostgreSQL answered
    # both 204, with only a warning that the ORM's delete had matched no row).
    if rowcount(session, delete(Image).where(Image.id == image.id)) == 0:
        raise NotFound(f"image {image_id} does not exist in building {building_id}")
