"""Training a building's index: vocabulary (faiss k-means), words, tf-idf, inverted file.

``train_building`` is the use case; it runs synchronously (the CLI's local mode)
or inside the job runner (``run_train_job``). The new vocabulary and index are
stored in one transaction that also points the building at them; only after that
commit is the serving index swapped. A failure anywhere leaves the previous
index stored and serving.

``update_building`` is the incremental mode: no k-means. It takes the serving index,
quantizes the images stored since with its vocabulary and match projection, drops
the deleted ones, rebuilds the tf-idf and the FAB-MAP places of the affected tags on
the kept Chow-Liu tree (``MapIndex.updated``), keeps the confidence calibration (a
new tag gets the calibration's default place reliability, its overall positive
rate, and the inlier floor of a place no look-alike probe covered,
``StatusConfig.unprobed_min_inliers``), and stores a new index version on the same
vocabulary, swapped in the same way. Its config's ``update`` block records what
changed since the last full training; ``app.services.buildings.retrain_advice``
reads it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import read_large_binary, rowcount, session_scope
from app.errors import Conflict, TooFewImages
from app.models import Building, Image, ImageFeatures, MapIndexRecord, Node, Vocabulary, utcnow
from app.navigation.graph import BuildingGraph
from app.services.buildings import get_building, hold_building
from app.services.images import describe_as, reanalyse, stale_feature_ids
from app.services.jobs import JobContext, JobSpec, Progress
from app.services.localization import adjacency, load_graph, localizer_config
from app.services.serving import ServingIndex, load_serving_index
from app.vision import features, vocabulary
from app.vision.calibration import CalibrationSampling, self_calibrate
from app.vision.fabmap import FabMapConfig
from app.vision.map_index import ImageEntry, MapIndex, UpdateStats

__all__ = [
    "TrainResult",
    "check_trainable",
    "check_extendable",
    "train_building",
    "update_building",
    "run_train_job",
    "TRAIN",
    "MODES",
    "NO_INDEX_TO_EXTEND",
    "TrainingConfig",
    "TRAINING",
]

log = logging.getLogger(__name__)

TRAIN = "train"
MODES = ("full", "incremental")
NO_INDEX_TO_EXTEND = "no trained index to extend; run a full training"


@dataclass(frozen=True)
class TrainingConfig:
    """Training's tuned constants (not operator settings): FAB-MAP's detector model
    (``fabmap``, the paper's p(z | e) values) and its places, one per mapped image
    (``fabmap_places="image"``, measured best on ie-tower-dev) or one per tag ("tag")."""

    fabmap: FabMapConfig = field(default_factory=FabMapConfig)
    fabmap_places: str = "image"

    def __post_init__(self) -> None:
        if self.fabmap_places not in ("image", "tag"):
            raise ValueError(f"fabmap_places must be 'image' or 'tag', not {self.fabmap_places!r}")


#: What every training builds with.
TRAINING = TrainingConfig()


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
    mode: str = "full"
    base_index_id: int | None = None
    images_added: int = 0
    images_removed: int = 0
    # Images whose features were extracted again first (made with other feature settings).
    images_reanalysed: int = 0
    # What the training changed of what was asked, in words (a vocabulary_size reduced).
    notes: list[str] = field(default_factory=list)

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


def _check_words_tell_images_apart(map_index: MapIndex) -> None:
    """``TooFewImages`` when every visual word is in every image (idf 0 for all): every
    tf-idf vector is then zero, and the index would answer every photo "not found". Seen
    with a tiny ``vocabulary_size`` over images of one place, or with near-copies of one view."""
    idf = map_index.inverted.idf
    if idf.size and not (idf > 0).any():
        raise TooFewImages(
            f"each of the {idf.size} visual words is in every one of the {map_index.size} images, so no word "
            "tells them apart and no photo could be matched; map photos of other places, or train with a "
            "larger vocabulary_size (or the default)"
        )


def check_extendable(session: Session, building_id: int) -> int:
    """The serving index id an incremental training would extend; ``Conflict`` if none."""
    building = get_building(session, building_id)
    if building.serving_index_id is None:
        raise Conflict(NO_INDEX_TO_EXTEND)
    return int(building.serving_index_id)


def _entry_query(building_id: int):
    return (
        select(
            Image.id,
            Node.tag,
            Image.walk,
            Image.order,
            ImageFeatures.keypoints,
            ImageFeatures.descriptors,
            ImageFeatures.config,
        )
        .join(Node, Node.id == Image.node_id)
        .join(ImageFeatures, ImageFeatures.image_id == Image.id)
        .where(Image.building_id == building_id)
        .order_by(Image.id)
    )


def _grid_by_size(
    session: Session, building_id: int, image_ids: Iterable[int], feature_record: dict[str, Any]
) -> dict[int, bool]:
    """Whether each of ``image_ids`` was described on the dense grid at ingest, judged
    by its original size and the feature settings it was analysed with."""
    wanted = {int(i) for i in image_ids}
    config = features.config_from_record(feature_record or {})
    rows = session.execute(select(Image.id, Image.width, Image.height).where(Image.building_id == building_id))
    return {
        int(image_id): features.described_on_grid(width, height, config)
        for image_id, width, height in rows
        if image_id in wanted
    }


def _described_again(
    session_factory: sessionmaker[Session],
    settings: Settings,
    entries: list[ImageEntry],
    image_ids: list[int],
    feature_record: dict[str, Any],
    on_grid: bool,
) -> list[ImageEntry]:
    """``entries``, those of ``image_ids`` described again from their stored originals on
    the grid or at detections as ``on_grid`` says, so that one index holds one kind of
    descriptor (a grid descriptor and a detection's hardly ever match). In memory only:
    the stored features stay as ingest made them, and each training decides again. The
    originals are read ``REANALYSE_BATCH`` at a time, so memory stays bounded."""
    if not image_ids:
        return entries
    config = features.config_from_record(feature_record or {})
    described: dict[int, features.Features] = {}
    with ThreadPoolExecutor(max_workers=max(1, settings.cpu_workers)) as pool:
        for start in range(0, len(image_ids), REANALYSE_BATCH):
            with session_scope(session_factory) as session:
                originals = session.execute(
                    select(Image.id, Image.content).where(Image.id.in_(image_ids[start : start + REANALYSE_BATCH]))
                ).all()
            for (image_id, _), feats in zip(
                originals, pool.map(lambda row: describe_as(row[1], settings, config, on_grid), originals), strict=True
            ):
                described[int(image_id)] = feats
    return [
        replace(e, keypoints=described[e.image_id].keypoints, descriptors=described[e.image_id].descriptors)
        if e.image_id in described
        else e
        for e in entries
    ]


def _load_entries(session: Session, building_id: int) -> tuple[list[ImageEntry], dict[str, Any]]:
    rows = session.execute(_entry_query(building_id))
    entries: list[ImageEntry] = []
    feature_config: dict[str, Any] = {}
    for image_id, tag, walk, order, kp_blob, desc_blob, config in rows:
        keypoints, descriptors = features.from_blobs(kp_blob, desc_blob)
        entries.append(ImageEntry(image_id, tag, keypoints, descriptors, walk, order))
        feature_config = feature_config or dict(config or {})
    return entries, feature_config


def _load_some_entries(
    session: Session, building_id: int, image_ids: list[int]
) -> tuple[list[ImageEntry], list[dict[str, Any]]]:
    """The entries of ``image_ids`` (ascending id) and each one's feature config.
    Chunks keep the IN list under SQLite's bound-parameter limit."""
    entries: list[ImageEntry] = []
    configs: list[dict[str, Any]] = []
    for start in range(0, len(image_ids), 500):
        chunk = image_ids[start : start + 500]
        for image_id, tag, walk, order, kp_blob, desc_blob, config in session.execute(
            _entry_query(building_id).where(Image.id.in_(chunk))
        ):
            keypoints, descriptors = features.from_blobs(kp_blob, desc_blob)
            entries.append(ImageEntry(image_id, tag, keypoints, descriptors, walk, order))
            configs.append(dict(config or {}))
    return entries, configs


def _store_serving_record(
    session: Session, building: Building, vocabulary_id: int, map_index: MapIndex, blob: bytes
) -> MapIndexRecord:
    """Store ``map_index`` (serialised as ``blob``, before the transaction, so that the lock
    is not held meanwhile) as the building's next index version and make it the serving one.

    The caller holds the write lock already (a row written in this transaction), so no
    other training's version lands between reading the last version and adding this one."""
    previous = session.scalar(select(func.max(MapIndexRecord.version)).where(MapIndexRecord.building_id == building.id))
    record = MapIndexRecord(
        building_id=building.id,
        version=int(previous or 0) + 1,
        vocabulary_id=vocabulary_id,
        blob=blob,
        config=map_index.config,
        n_images=map_index.size,
    )
    session.add(record)
    session.flush()
    building.serving_index_id = record.id
    session.flush()
    return record


def _claim_switch_over(session: Session, building_id: int, based_on: int) -> None:
    """Take the building's row for an incremental version built on index ``based_on``, or
    raise ``Conflict`` when another index serves now.

    One conditional write: a plain read of the serving index, then the insert, left a
    window in which a full training (the CLI beside a server, say) could commit, and the
    update built on the older index would have replaced it. The write also takes SQLite's
    write lock (PostgreSQL's lock on the row) until the commit."""
    claimed = rowcount(
        session,
        update(Building)
        .where(Building.id == building_id, Building.serving_index_id == based_on)
        .values(serving_index_id=based_on)
        .execution_options(synchronize_session=False),
    )
    if claimed != 1:
        raise Conflict(f"the serving index of building {building_id} changed during the update; train again")


def _record_description(map_index: MapIndex, by_size: dict[int, bool], on_grid: bool, described_again: int) -> None:
    """Record in the index's config how its images are described: ``on_grid`` (read by
    ``MapIndex.on_grid``), how many images their own size put on the grid
    (``grid_images``), and how many this training described again the map's way."""
    map_index.config["on_grid"] = bool(on_grid)
    map_index.config["grid_images"] = sum(by_size.values())
    map_index.config["described_again"] = int(described_again)


#: Images re-analysed per transaction, so that uploads are not locked out for long.
REANALYSE_BATCH = 32


def _reanalyse_in_batches(
    session_factory: sessionmaker[Session], settings: Settings, image_ids: list[int], report: Progress
) -> None:
    """Bring images made with other feature settings up to this server's before a full
    training, so that one index never mixes two kinds of descriptors. Each batch commits
    on its own; an interrupted run leaves the rest for the next training."""
    if not image_ids:
        return
    with ThreadPoolExecutor(max_workers=max(1, settings.cpu_workers)) as pool:
        for start in range(0, len(image_ids), REANALYSE_BATCH):
            report(0.0, f"re-analysing {len(image_ids)} images made with other feature settings ({start} done)")
            with session_scope(session_factory) as session:
                reanalyse(session, settings, image_ids[start : start + REANALYSE_BATCH], pool.map)


def _store_serving_index_whole(session_factory: sessionmaker[Session], building_id: int) -> None:
    """Store a format-1 serving index (an older release's) as format 2 before its images'
    features are re-analysed.

    A format-1 blob has no keypoints or match codes: loading it rebuilds them from the
    stored features, which the re-analysis overwrites batch by batch. Had the training then
    failed, or had another process loaded the index meanwhile, the previous index could no
    longer be loaded ("750 keypoints but 1100 words") and the building answered 409 where
    it should have kept serving. The format-2 blob carries the same index whole.
    """
    with session_scope(session_factory) as session:
        index_id = get_building(session, building_id).serving_index_id
        if index_id is None:
            return
        blob = read_large_binary(session, select(MapIndexRecord.blob).where(MapIndexRecord.id == index_id))
        if blob is None or MapIndex.carries_matching(blob):
            return
        whole = load_serving_index(session, building_id, index_id).map_index.to_bytes()
        session.get_one(MapIndexRecord, index_id).blob = whole
        session.flush()


def train_building(
    session_factory: sessionmaker[Session],
    settings: Settings,
    building_id: int,
    vocabulary_size: int | None = None,
    progress: Progress | None = None,
) -> tuple[TrainResult, ServingIndex]:
    """Train, store and return the new index (not yet swapped into any registry).

    Images whose features were made with other feature settings than this server's are
    analysed again first, from their stored originals (``images_reanalysed``).
    Progress: 0.05 loaded, 0.05-0.80 k-means, 0.80-0.95 word assignment, then save.
    A ``vocabulary_size`` above the number of descriptors gets one word per descriptor,
    which the progress message, the log and ``TrainResult.notes`` say.
    Raises ``NotFound``, ``TooFewImages``, or whatever the vision stages raise.
    """
    report = progress or (lambda fraction, message: None)
    started = time.perf_counter()
    stale = _reanalyse_stale(session_factory, settings, building_id, report)
    report(0.0, "loading features")
    loaded = _load_for_training(session_factory, settings, building_id, report)
    n_descriptors = sum(int(e.descriptors.shape[0]) for e in loaded.entries)
    size = vocabulary_size or vocabulary.choose_size(n_descriptors)
    config = vocabulary.VocabularyConfig(size=size)
    notes = _vocabulary_notes(building_id, size, n_descriptors)
    report(
        0.05,
        f"loaded {len(loaded.entries)} images, {n_descriptors} descriptors; vocabulary of {size} words"
        + "".join(f"; {note}" for note in notes),
    )
    map_index = _build_index(loaded, config, report)
    _check_words_tell_images_apart(map_index)
    # Before self-calibration: it localizes as serving will, and the order of verified
    # images follows the grid.
    _record_description(map_index, loaded.by_size, loaded.on_grid, len(loaded.other_way))
    report(0.76, "calibrating confidence on the map's own images")
    _calibrate(map_index, settings, loaded.graph, report)
    report(0.96, "saving")
    result, trained_at = _store_trained(
        session_factory, building_id, loaded.entries, config, map_index, n_descriptors, len(stale), started, notes
    )
    return result, _serving(result, map_index, trained_at)


def _serving(result: TrainResult, map_index: MapIndex, trained_at: Any) -> ServingIndex:
    """The new index as a registry serves it, loaded now."""
    return ServingIndex(
        building_id=result.building_id,
        version=result.version,
        index_id=result.index_id,
        map_index=map_index,
        loaded_at=utcnow(),
        trained_at=trained_at,
    )


def _reanalyse_stale(
    session_factory: sessionmaker[Session], settings: Settings, building_id: int, report: Progress
) -> list[int]:
    """Check the building can train, then describe again the images whose features were made
    with other feature settings than this server's (their ids are returned)."""
    with session_scope(session_factory) as session:
        get_building(session, building_id)
        check_trainable(session, settings, building_id)
        stale = stale_feature_ids(session, building_id)
    if stale:
        _store_serving_index_whole(session_factory, building_id)
    _reanalyse_in_batches(session_factory, settings, stale, report)
    return stale


@dataclass
class _Loaded:
    """A building's images ready to train on, all described one way (``on_grid``);
    ``other_way``: the images described again for that, ``by_size`` as ``_grid_by_size``."""

    entries: list[ImageEntry]
    feature_config: dict[str, Any]
    graph: BuildingGraph
    by_size: dict[int, bool]
    on_grid: bool
    other_way: list[int]


def _load_for_training(
    session_factory: sessionmaker[Session], settings: Settings, building_id: int, report: Progress
) -> _Loaded:
    with session_scope(session_factory) as session:
        check_trainable(session, settings, building_id)
        entries, feature_config = _load_entries(session, building_id)
        by_size = _grid_by_size(session, building_id, (e.image_id for e in entries), feature_config)
        # Photos asked of the map are described as most of its images are (``MapIndex.on_grid``).
        on_grid = sum(by_size.values()) > len(entries) / 2
        other_way = sorted(i for i, grid in by_size.items() if grid != on_grid)
        graph = load_graph(session, building_id)
    if other_way:
        report(
            0.0,
            f"describing {len(other_way)} images {'on the grid' if on_grid else 'at detections'}, "
            "as most of the map's images are",
        )
    entries = _described_again(session_factory, settings, entries, other_way, feature_config, on_grid)
    return _Loaded(entries, feature_config, graph, by_size, on_grid, other_way)


def _vocabulary_notes(building_id: int, size: int, n_descriptors: int) -> list[str]:
    """What the job says about its vocabulary: k-means fits at most one word per
    descriptor (``vocabulary.train``), so a larger size is reduced to their number."""
    if size <= n_descriptors:
        return []
    note = (
        f"vocabulary_size {size} reduced to {n_descriptors} words, one per descriptor: "
        "the images hold no more descriptors to fit words to"
    )
    log.warning("building %s: %s", building_id, note)
    return [note]


def _build_index(loaded: _Loaded, config: vocabulary.VocabularyConfig, report: Progress) -> MapIndex:
    """k-means, word assignment, the inverted file and FAB-MAP (progress 0.05-0.75)."""

    def on_stage(stage: str, fraction: float) -> None:
        if stage == "kmeans":
            report(round(0.05 + 0.55 * fraction, 4), f"k-means ({config.size} words)")
        elif stage == "assign":
            report(round(0.60 + 0.15 * fraction, 4), "assigning visual words")
        else:
            report(0.75, "building the inverted index")

    return MapIndex.build(
        loaded.entries,
        config,
        progress=on_stage,
        extra_config={"features": loaded.feature_config},
        fabmap_config=TRAINING.fabmap,
        fabmap_places=TRAINING.fabmap_places,
    )


def _calibrate(map_index: MapIndex, settings: Settings, graph: BuildingGraph, report: Progress) -> None:
    """Self-calibration on the map's own images (progress 0.76-0.95), recorded with the
    localizer configuration and the sampling it was made with."""
    localizer_cfg = localizer_config(settings)
    sampling = CalibrationSampling()
    map_index.calibration = self_calibrate(
        map_index,
        adjacency(graph),
        localizer_cfg,
        sampling,
        progress=lambda fraction: report(round(0.76 + 0.19 * fraction, 4), "calibrating confidence"),
    )
    map_index.config["localizer"] = localizer_cfg.to_dict()
    map_index.config["calibration_sampling"] = sampling.to_dict()
    map_index.config["mode"] = "full"


def _store_trained(
    session_factory: sessionmaker[Session],
    building_id: int,
    entries: list[ImageEntry],
    config: vocabulary.VocabularyConfig,
    map_index: MapIndex,
    n_descriptors: int,
    n_reanalysed: int,
    started: float,
    notes: list[str],
) -> tuple[TrainResult, Any]:
    """Store the vocabulary and the index as the building's serving version; returns the
    result and the record's creation time. ``Conflict`` when images went meanwhile."""
    blob = map_index.to_bytes()
    with session_scope(session_factory) as session:
        # Held first: without it, on PostgreSQL, two trainings finishing at once both read
        # the same last version (a unique-key error), or deadlocked against an update. The
        # value written is a column no key refers through: rewriting serving_index_id would
        # check its foreign key, and a building whose serving index row is missing must
        # still be able to train anew.
        hold_building(session, building_id, graph_version=Building.graph_version)
        building = get_building(session, building_id)
        present = set(session.scalars(select(Image.id).where(Image.building_id == building_id)))
        gone = [e.image_id for e in entries if e.image_id not in present]
        if gone:
            raise Conflict(f"{len(gone)} images were deleted during training (e.g. {gone[0]}); train again")
        stored_vocabulary = Vocabulary(
            building_id=building_id,
            size=int(map_index.quantizer.size),
            # The fit of the vocabulary to its own training descriptors, the baseline of
            # the retrain advice (also in the index config, carried by incremental versions).
            config={**config.to_dict(), "quantization": map_index.config.get("quantization")},
            centroids=map_index.centroids_bytes(),
            n_descriptors=n_descriptors,
        )
        session.add(stored_vocabulary)
        session.flush()
        record = _store_serving_record(session, building, stored_vocabulary.id, map_index, blob)
        result = TrainResult(
            building_id=building_id,
            index_id=record.id,
            version=record.version,
            vocabulary_id=stored_vocabulary.id,
            vocabulary_size=int(map_index.quantizer.size),
            n_images=map_index.size,
            n_descriptors=n_descriptors,
            images_reanalysed=n_reanalysed,
            seconds=round(time.perf_counter() - started, 3),
            notes=notes,
        )
        return result, record.created_at


def _update_record(base: ServingIndex, base_config: dict[str, Any], stats: UpdateStats) -> dict[str, Any]:
    """The ``update`` block of an incremental index's config: this step, and the running
    totals since the last full training that the retrain advice reads."""
    previous = base_config.get("update") or {}
    removed = sorted(set(stats.removed_ids) | set(base.dropped_images))
    descriptors = int(previous.get("added_descriptors_since_full", 0)) + stats.added_descriptors
    distance_sum = float(previous.get("added_distance_sum_since_full", 0.0))
    if stats.added_mean_distance is not None:
        distance_sum += stats.added_mean_distance * stats.added_descriptors
    return {
        "mode": "incremental",
        "base_index_id": base.index_id,
        "base_version": base.version,
        "images_added": len(stats.added_ids),
        "images_removed": len(removed),
        "added_image_ids": stats.added_ids,
        "removed_image_ids": removed,
        "new_tags": stats.new_tags,
        "affected_tags": stats.affected_tags,
        "added_descriptors": stats.added_descriptors,
        "added_mean_distance": stats.added_mean_distance,
        "full_index_id": int(previous.get("full_index_id", base.index_id)),
        "images_at_full": int(previous.get("images_at_full", base_config.get("n_images", base.map_index.size))),
        "added_since_full": int(previous.get("added_since_full", 0)) + len(stats.added_ids),
        "removed_since_full": int(previous.get("removed_since_full", 0)) + len(removed),
        "added_descriptors_since_full": descriptors,
        "added_distance_sum_since_full": round(distance_sum, 6),
        "added_mean_distance_since_full": round(distance_sum / descriptors, 6) if descriptors else None,
    }


def update_building(
    session_factory: sessionmaker[Session],
    settings: Settings,
    building_id: int,
    progress: Progress | None = None,
    base: ServingIndex | None = None,
) -> tuple[TrainResult, ServingIndex]:
    """Incremental training: the serving index plus the images stored since, minus the
    deleted ones, on the same vocabulary; stored as a new version (not yet swapped).

    ``base``: the index in memory (the registry's), used when it is the building's
    serving index; otherwise that index is loaded from the database. Raises
    ``NotFound``, ``TooFewImages``, ``Conflict`` (no index to extend; images of other
    feature settings; the index or images changed meanwhile), or what loading raises.
    """
    report = progress or (lambda fraction, message: None)
    started = time.perf_counter()
    report(0.0, "loading the serving index and the new images")
    with session_scope(session_factory) as session:
        check_trainable(session, settings, building_id)
        index_id = check_extendable(session, building_id)
        if base is None or base.index_id != index_id or base.building_id != building_id:
            base = load_serving_index(session, building_id, index_id)
        vocabulary_id = session.get_one(MapIndexRecord, index_id).vocabulary_id
        present = set(session.scalars(select(Image.id).where(Image.building_id == building_id)))
        in_index = {int(i) for i in base.map_index.image_ids}
        entries, configs = _load_some_entries(session, building_id, sorted(present - in_index))
        removed = sorted(in_index - present)
        kept_ids = (in_index & present) | {e.image_id for e in entries}
        base_config = base.map_index.config
        wanted = base_config.get("features")
        odd = [e.image_id for e, c in zip(entries, configs, strict=True) if wanted and c != wanted]
        if odd:
            raise Conflict(
                f"{len(odd)} new images (e.g. {odd[0]}) were analysed with other feature settings "
                "than the index; run a full training"
            )
        by_size = _grid_by_size(session, building_id, kept_ids, wanted or {})
        on_grid = base.map_index.on_grid
        new_ids = {e.image_id for e in entries}
        other_way = sorted(i for i in new_ids if by_size.get(i, on_grid) != on_grid)
    entries = _described_again(session_factory, settings, entries, other_way, wanted or {}, on_grid)
    loaded_s = time.perf_counter() - started
    report(0.2, f"quantizing {len(entries)} new images, dropping {len(removed)}")
    map_index, stats = base.map_index.updated(entries, removed)
    updated_s = time.perf_counter() - started - loaded_s
    _record_description(map_index, by_size, on_grid, len(other_way))
    map_index.config["mode"] = "incremental"
    map_index.config["update"] = _update_record(base, base_config, stats)
    # Where the time goes: loading (features of the new images, or the whole index when
    # it is not in memory) and the update itself (mostly quantizing the new descriptors).
    map_index.config["update"]["seconds"] = {"load": round(loaded_s, 3), "update": round(updated_s, 3)}
    report(0.9, "saving")
    blob = map_index.to_bytes()
    with session_scope(session_factory) as session:
        building = get_building(session, building_id)
        _claim_switch_over(session, building_id, index_id)
        still = set(session.scalars(select(Image.id).where(Image.building_id == building_id)))
        gone = [i for i in stats.added_ids if i not in still]
        if gone:
            raise Conflict(f"{len(gone)} images were deleted during training (e.g. {gone[0]}); train again")
        record = _store_serving_record(session, building, vocabulary_id, map_index, blob)
        result = TrainResult(
            building_id=building_id,
            index_id=record.id,
            version=record.version,
            vocabulary_id=vocabulary_id,
            vocabulary_size=int(map_index.quantizer.size),
            n_images=map_index.size,
            n_descriptors=int(map_index.config["n_descriptors"]),
            seconds=round(time.perf_counter() - started, 3),
            mode="incremental",
            base_index_id=index_id,
            images_added=len(stats.added_ids),
            images_removed=int(map_index.config["update"]["images_removed"]),
        )
        trained_at = record.created_at
    return result, _serving(result, map_index, trained_at)


def run_train_job(context: JobContext, spec: JobSpec, progress: Progress) -> dict[str, Any]:
    """Job handler: train (``params["mode"]``: "full" or "incremental"), commit, then
    swap the serving index."""
    assert spec.building_id is not None
    if spec.params.get("mode", "full") == "incremental":
        current, _ = context.registry.peek(spec.building_id)
        result, serving = update_building(
            context.session_factory, context.settings, spec.building_id, progress=progress, base=current
        )
    else:
        result, serving = train_building(
            context.session_factory,
            context.settings,
            spec.building_id,
            vocabulary_size=spec.params.get("vocabulary_size"),
            progress=progress,
        )
    context.registry.swap(spec.building_id, serving)
    return result.to_dict()
