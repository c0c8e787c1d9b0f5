"""Training a building's index: vocabulary (faiss k-means), words, tf-idf, inverted file.

``train_building`` is the use case; it runs synchronously (the CLI's local mode)
or inside the job runner (``run_train_job``). The new vocabulary and index are
stored in one transaction that also points the building at them; only after that
commit is the serving index swapped. A failure anywhere leaves the previous
index stored and serving.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import session_scope
from app.errors import Conflict, TooFewImages
from app.models import Image, ImageFeatures, MapIndexRecord, Node, Vocabulary, utcnow
from app.services.buildings import get_building
from app.services.jobs import JobContext, JobSpec, Progress
from app.serving import ServingIndex
from app.services.localization import adjacency, load_graph, localizer_config
from app.vision import features, localizer, vocabulary
from app.vision.map_index import ImageEntry, MapIndex

__all__ = ["TrainResult", "check_trainable", "train_building", "run_train_job", "TRAIN"]

TRAIN = "train"


@dataclass(frozen=True)
class TrainResult:
    building_id: int
    index_id: int
    version: int
    vocabulary_id: int
    vocabulary_size: int
    n_images: int
    n_descriptors: int
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def check_trainable(session: Session, settings: Settings, building_id: int) -> tuple[int, int]:
    """(images, descriptors) of the building; ``TooFewImages`` if training cannot start."""
    n_images, n_descriptors = session.execute(
        select(func.count(Image.id), func.coalesce(func.sum(ImageFeatures.n_keypoints), 0))
        .join(ImageFeatures, ImageFeatures.image_id == Image.id)
        .where(Image.building_id == building_id)
    ).one()
    if n_images < settings.min_training_images:
        raise TooFewImages(
            f"building {building_id} has {n_images} images; training needs at least {settings.min_training_images}"
        )
    if n_descriptors == 0:
        raise TooFewImages(f"the {n_images} images of building {building_id} have no keypoints to train on")
    return int(n_images), int(n_descriptors)


def _load_entries(session: Session, building_id: int) -> tuple[list[ImageEntry], dict[str, Any]]:
    rows = session.execute(
        select(Image.id, Node.tag, Image.walk, Image.order, ImageFeatures.keypoints,
               ImageFeatures.descriptors, ImageFeatures.config)
        .join(Node, Node.id == Image.node_id)
        .join(ImageFeatures, ImageFeatures.image_id == Image.id)
        .where(Image.building_id == building_id)
        .order_by(Image.id)
    )
    entries: list[ImageEntry] = []
    feature_config: dict[str, Any] = {}
    for image_id, tag, walk, order, kp_blob, desc_blob, config in rows:
        keypoints, descriptors = features.from_blobs(kp_blob, desc_blob)
        entries.append(ImageEntry(image_id, tag, keypoints, descriptors, walk, order))
        feature_config = feature_config or dict(config or {})
    return entries, feature_config


def train_building(
    session_factory: sessionmaker[Session],
    settings: Settings,
    building_id: int,
    vocabulary_size: int | None = None,
    progress: Progress | None = None,
) -> tuple[TrainResult, ServingIndex]:
    """Train, store and return the new index (not yet swapped into any registry).

    Progress: 0.05 loaded, 0.05-0.80 k-means, 0.80-0.95 word assignment, then save.
    Raises ``NotFound``, ``TooFewImages``, or whatever the vision stages raise.
    """
    report = progress or (lambda fraction, message: None)
    started = time.perf_counter()
    report(0.0, "loading features")
    with session_scope(session_factory) as session:
        get_building(session, building_id)
        check_trainable(session, settings, building_id)
        entries, feature_config = _load_entries(session, building_id)
        graph = load_graph(session, building_id)
    n_descriptors = sum(int(e.descriptors.shape[0]) for e in entries)
    size = vocabulary_size or vocabulary.choose_size(n_descriptors)
    config = vocabulary.VocabularyConfig(size=size)
    report(0.05, f"loaded {len(entries)} images, {n_descriptors} descriptors; vocabulary of {size} words")

    def on_stage(stage: str, fraction: float) -> None:
        if stage == "kmeans":
            report(round(0.05 + 0.55 * fraction, 4), f"k-means ({size} words)")
        elif stage == "assign":
            report(round(0.60 + 0.15 * fraction, 4), "assigning visual words")
        else:
            report(0.75, "building the inverted index")

    map_index = MapIndex.build(entries, config, progress=on_stage, extra_config={"features": feature_config})
    report(0.76, "calibrating confidence on the map's own images")
    localizer_cfg = localizer_config(settings)
    map_index.calibration = localizer.self_calibrate(
        map_index, adjacency(graph), localizer_cfg,
        progress=lambda fraction: report(round(0.76 + 0.19 * fraction, 4), "calibrating confidence"),
    )
    map_index.config["localizer"] = localizer_cfg.to_dict()
    report(0.96, "saving")
    with session_scope(session_factory) as session:
        building = get_building(session, building_id)
        present = set(session.scalars(select(Image.id).where(Image.building_id == building_id)))
        gone = [e.image_id for e in entries if e.image_id not in present]
        if gone:
            raise Conflict(f"{len(gone)} images were deleted during training (e.g. {gone[0]}); train again")
        stored_vocabulary = Vocabulary(
            building_id=building_id,
            size=int(map_index.quantizer.size),
            config=config.to_dict(),
            centroids=map_index.centroids_bytes(),
            n_descriptors=n_descriptors,
        )
        session.add(stored_vocabulary)
        session.flush()
        previous = session.scalar(
            select(func.max(MapIndexRecord.version)).where(MapIndexRecord.building_id == building_id)
        )
        record = MapIndexRecord(
            building_id=building_id,
            version=int(previous or 0) + 1,
            vocabulary_id=stored_vocabulary.id,
            blob=map_index.to_bytes(),
            config=map_index.config,
            n_images=map_index.size,
        )
        session.add(record)
        session.flush()
        building.serving_index_id = record.id
        session.flush()
        result = TrainResult(
            building_id=building_id,
            index_id=record.id,
            version=record.version,
            vocabulary_id=stored_vocabulary.id,
            vocabulary_size=int(map_index.quantizer.size),
            n_images=map_index.size,
            n_descriptors=n_descriptors,
            seconds=round(time.perf_counter() - started, 3),
        )
        trained_at = record.created_at
    serving = ServingIndex(
        building_id=building_id,
        version=result.version,
        index_id=result.index_id,
        map_index=map_index,
        loaded_at=utcnow(),
        trained_at=trained_at,
    )
    return result, serving


def run_train_job(context: JobContext, spec: JobSpec, progress: Progress) -> dict[str, Any]:
    """Job handler: train, commit, then swap the serving index."""
    assert spec.building_id is not None
    result, serving = train_building(
        context.session_factory, context.settings, spec.building_id,
        vocabulary_size=spec.params.get("vocabulary_size"), progress=progress,
    )
    context.registry.swap(spec.building_id, serving)
    return result.to_dict()
