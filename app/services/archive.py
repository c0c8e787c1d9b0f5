"""A building as one portable zip archive: export it from one instance, import it into another.

Layout (format version 1)::

    manifest.json                   ArchiveManifest (app.schemas.archive)
    images/000000.jpg               original bytes of image 0 (.png for PNG)
    features/000000.keypoints       float32 (n, 2), as ``features.to_blobs`` writes them
    features/000000.descriptors     uint8 (n, 128) raw SIFT
    index/vocabulary.f32            float32 (k, 128) centroids
    index/map_index.npz             ``MapIndex.to_bytes()`` of the serving index, as stored
                                    but for the images deleted since, and without its
                                    keypoints and match codes (``MapIndex.without_matching``)
                                    when the archived features rebuild them

``manifest.files`` lists every other member with its uncompressed size and sha256;
import refuses an archive whose members differ from that list in any way.

Image ids are not portable: the index blob names its images by their id in the
exporting database. Each manifest image carries that id as ``source_id``; import
stores the images (getting new ids), rebuilds the index from the blob with the
features keyed by ``source_id`` (recomputing the match codes from them), swaps in the
new ids and stores the re-serialised blob. An index some of whose images' features do
not rebuild it (an image described again the map's way, as a tiny frame in a map of
photos is; one analysed again by a full training that failed or still runs) carries its
own keypoints and codes, which import checks for shape and dtype. The rows, words,
tf-idf, projection and calibration are untouched, so the imported building answers
exactly as the exported one.

Import reads every member in memory (nothing is extracted to disk) within bounds
taken from ``Settings``: the archive and the sum of its members' uncompressed sizes
at most ``max_request_bytes``, each image at most ``max_upload_bytes`` and
``max_image_pixels``. Everything is written in the caller's transaction; the
serving index is swapped in after it commits.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import re
import zipfile
import zlib
from dataclasses import dataclass
from functools import partial

import cv2
import numpy as np
from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.config import Settings
from app.db import ON_COMMIT, head_revision
from app.errors import Conflict, InvalidInput, PayloadTooLarge, WayfinderError
from app.models import Image, ImageFeatures, MapIndexRecord, Node, Vocabulary, utcnow
from app.schemas.archive import (
    ARCHIVE_FORMAT,
    ArchiveBuilding,
    ArchiveFeatures,
    ArchiveFile,
    ArchiveImage,
    ArchiveIndex,
    ArchiveManifest,
    ArchiveVocabulary,
)
from app.schemas.graph import EdgeIn, GraphIn, NodeIn
from app.services import graph as graph_service
from app.services import localization
from app.services.buildings import create_building, get_building, retrain_advice
from app.services.serving import IndexRegistry, ServingIndex
from app.vision import decode, features, ranking
from app.vision.map_index import MapIndex

__all__ = ["FORMAT_VERSION", "MANIFEST", "ExportedArchive", "ImportOutcome", "export_building", "import_building"]

FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)
MANIFEST = "manifest.json"
#: A manifest is text about the members; this bound only stops a giant JSON parse.
MAX_MANIFEST_BYTES = 64 * 1024 * 1024
MAX_MEMBERS = 500_000
_CENTROID_BYTES = 128 * 4
_EXTENSION = {"image/jpeg": "jpg", "image/png": "png"}


@dataclass(frozen=True)
class ExportedArchive:
    filename: str
    data: bytes


@dataclass(frozen=True)
class ImportOutcome:
    building_id: int
    name: str
    source_name: str
    image_count: int
    node_count: int
    index_version: int | None
    vocabulary_size: int | None


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# ---------------------------------------------------------------- export


def _filename(building_id: int, name: str) -> str:
    slug = re.sub(r"[^A-Za-z0-9]+", "-", name).strip("-").lower()[:60] or "building"
    return f"wayfinder-building-{building_id}-{slug}.zip"


def _archived_index_blob(record: MapIndexRecord, vocabulary: Vocabulary, images: list[ArchiveImage]) -> bytes:
    """The serving index's blob as the archive carries it.

    An image deleted since the training is still in the stored blob (the index keeps
    matching it from memory until the next training) but not in the archive: it is left
    out, as loading the index leaves it out. The keypoints and match codes are left out
    too when the archived features rebuild them exactly (they would add half the
    features' size again), and kept when some image's features do not fit the index: one
    described again the map's way (a tiny frame in a map of photos, or the reverse), or
    analysed again by a full training that failed or is still running.
    """
    blob = record.blob
    archived = {image.source_id: image.features for image in images if image.features is not None}
    matching = MapIndex.carries_matching(blob)
    counts = MapIndex.stored_word_counts(blob)
    if not set(counts) <= set(archived):
        if not matching:
            raise Conflict(
                "the serving index is of an older format and some of its images were deleted since; "
                "run a training, then export"
            )
        centroids = MapIndex.centroids_from_bytes(vocabulary.centroids)
        blob = MapIndex.from_bytes(blob, centroids, drop_missing=True, present=set(archived)).to_bytes()
        counts = {image_id: count for image_id, count in counts.items() if image_id in archived}
    wanted = (record.config or {}).get("features")
    fits = all(
        archived[image_id].n_keypoints == count and (not wanted or archived[image_id].config == wanted)
        for image_id, count in counts.items()
    )
    if fits:
        return MapIndex.without_matching(blob)
    if not matching:
        raise Conflict(
            "some images of the serving index were analysed again since it was trained, and an index "
            "of this older format is rebuilt from their features; run a training, then export"
        )
    return blob


def export_building(session: Session, building_id: int) -> ExportedArchive:
    """The building, its graph, images, features and serving index as one zip (``NotFound``)."""
    building = get_building(session, building_id)
    nodes, edges = graph_service.get_graph(session, building_id)
    graph = GraphIn(
        nodes=[NodeIn(tag=n.tag, name=n.name, floor=n.floor, x=n.x, y=n.y) for n in nodes],
        edges=[EdgeIn(from_=a, to=b, steps=e.steps, via=e.via, bidirectional=e.bidirectional) for e, a, b in edges],
    )
    members: dict[str, bytes] = {}
    images: list[ArchiveImage] = []
    rows = session.execute(
        select(Image, Node.tag, ImageFeatures)
        .join(Node, Node.id == Image.node_id)
        .outerjoin(ImageFeatures, ImageFeatures.image_id == Image.id)
        .where(Image.building_id == building_id)
        .order_by(Image.id)
    )
    for position, (image, tag, stored) in enumerate(rows):
        content = f"images/{position:06d}.{_EXTENSION.get(image.content_type, 'bin')}"
        members[content] = image.content
        archived_features = None
        if stored is not None:
            kp_name, desc_name = f"features/{position:06d}.keypoints", f"features/{position:06d}.descriptors"
            members[kp_name], members[desc_name] = stored.keypoints, stored.descriptors
            archived_features = ArchiveFeatures(
                n_keypoints=stored.n_keypoints,
                analysed_width=stored.analysed_width,
                analysed_height=stored.analysed_height,
                config=dict(stored.config or {}),
                keypoints=kp_name,
                descriptors=desc_name,
            )
        images.append(
            ArchiveImage(
                source_id=image.id,
                tag=tag,
                walk=image.walk,
                order=image.order,
                content_type=image.content_type,
                width=image.width,
                height=image.height,
                byte_size=image.byte_size,
                sha256=image.sha256,
                created_at=image.created_at,
                content=content,
                features=archived_features,
            )
        )
    index = None
    record = session.get(MapIndexRecord, building.serving_index_id) if building.serving_index_id else None
    if record is not None:
        vocabulary = session.get(Vocabulary, record.vocabulary_id)
        if vocabulary is not None:
            members["index/vocabulary.f32"] = vocabulary.centroids
            # The features are in the archive already; the codes would add half their size again.
            blob = _archived_index_blob(record, vocabulary, images)
            members["index/map_index.npz"] = blob
            index = ArchiveIndex(
                version=record.version,
                created_at=record.created_at,
                n_images=int(MapIndex.stored_image_ids(blob).shape[0]),
                config=dict(record.config or {}),
                blob="index/map_index.npz",
                vocabulary=ArchiveVocabulary(
                    size=vocabulary.size,
                    n_descriptors=vocabulary.n_descriptors,
                    config=dict(vocabulary.config or {}),
                    centroids="index/vocabulary.f32",
                ),
            )
    manifest = ArchiveManifest(
        format=ARCHIVE_FORMAT,
        format_version=FORMAT_VERSION,
        exported_at=utcnow(),
        schema_revision=head_revision(),
        building=ArchiveBuilding(name=building.name, created_at=building.created_at),
        graph=graph,
        images=images,
        index=index,
        files={name: ArchiveFile(size=len(data), sha256=_sha256(data)) for name, data in members.items()},
    )
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr(MANIFEST, manifest.model_dump_json(by_alias=True, indent=1), zipfile.ZIP_DEFLATED)
        for name, data in members.items():
            # JPEG and PNG are compressed already; deflating them again only costs time.
            method = zipfile.ZIP_STORED if name.startswith("images/") else zipfile.ZIP_DEFLATED
            archive.writestr(name, data, method)
    return ExportedArchive(_filename(building.id, building.name), buffer.getvalue())


# ---------------------------------------------------------------- import: reading the zip safely


class _Archive:
    """The members of an untrusted zip, read in memory with bounded sizes and checked names."""

    def __init__(self, data: bytes, settings: Settings) -> None:
        self.limit = settings.max_request_bytes
        if len(data) > self.limit:
            raise PayloadTooLarge(f"archive is {len(data)} bytes; the limit is {self.limit}")
        try:
            self.zip = zipfile.ZipFile(io.BytesIO(data))
            infos = self.zip.infolist()
        except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, EOFError, OSError) as exc:
            raise InvalidInput(f"archive: not a readable zip file ({exc})") from exc
        if len(infos) > MAX_MEMBERS:
            raise PayloadTooLarge(f"archive has {len(infos)} members; the limit is {MAX_MEMBERS}")
        self.infos: dict[str, zipfile.ZipInfo] = {}
        declared = 0
        for info in infos:
            name = info.filename
            if not _safe_name(name):
                raise InvalidInput(
                    f"archive member {name!r}: absolute paths, '..', backslashes and drive letters are refused"
                )
            if name in self.infos:
                raise InvalidInput(f"archive member {name!r} appears twice")
            if info.is_dir():
                continue
            if info.flag_bits & 0x1:
                raise InvalidInput(f"archive member {name!r} is encrypted")
            if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                raise InvalidInput(f"archive member {name!r}: only stored or deflated members are accepted")
            declared += info.file_size
            if declared > self.limit:
                raise PayloadTooLarge(
                    f"archive members declare more than {self.limit} bytes uncompressed "
                    f"(at {name!r}); the limit is {self.limit}"
                )
            self.infos[name] = info
        self.read_total = 0

    def read(self, name: str, limit: int | None = None) -> bytes:
        """The member's bytes; its declared size is checked against ``limit`` before reading,
        and the actual size against the declared one while reading."""
        info = self.infos.get(name)
        if info is None:
            raise InvalidInput(f"archive: member {name!r} is missing")
        if limit is not None and info.file_size > limit:
            raise PayloadTooLarge(f"archive member {name!r} is {info.file_size} bytes; the limit is {limit}")
        try:
            with self.zip.open(info) as handle:
                data = handle.read(info.file_size + 1)
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError) as exc:
            raise InvalidInput(f"archive member {name!r} is corrupt ({exc})") from exc
        if len(data) != info.file_size:
            raise InvalidInput(f"archive member {name!r} holds {len(data)} bytes but declares {info.file_size}")
        self.read_total += len(data)
        if self.read_total > self.limit:  # a second line of defence behind the declared sizes
            raise PayloadTooLarge(f"archive expands to more than {self.limit} bytes; the limit is {self.limit}")
        return data


def _safe_name(name: str) -> bool:
    """Relative, forward slashes only, no ``..`` or empty segments, no drive letter or NUL."""
    if not name or name.startswith("/") or any(c in name for c in ("\\", ":", "\x00")):
        return False
    return not any(part in ("", ".", "..") for part in name.rstrip("/").split("/"))


def _read_manifest(archive: _Archive) -> ArchiveManifest:
    raw = archive.read(MANIFEST, MAX_MANIFEST_BYTES)
    try:
        document = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise InvalidInput(f"{MANIFEST}: not valid JSON ({type(exc).__name__}: {exc})") from exc
    if not isinstance(document, dict):
        raise InvalidInput(f"{MANIFEST}: must be a JSON object")
    if document.get("format") != ARCHIVE_FORMAT:
        raise InvalidInput(f"{MANIFEST}: format must be {ARCHIVE_FORMAT!r}, got {document.get('format')!r}")
    version = document.get("format_version")
    if version not in SUPPORTED_VERSIONS or isinstance(version, bool):
        raise InvalidInput(
            f"{MANIFEST}: unknown format_version {version!r}; this server reads "
            f"{', '.join(map(str, SUPPORTED_VERSIONS))}"
        )
    try:
        return ArchiveManifest.model_validate(document)
    except ValidationError as exc:
        problems = [f"{'.'.join(str(p) for p in error['loc'])}: {error['msg']}" for error in exc.errors()[:5]]
        raise InvalidInput(f"{MANIFEST}: " + "; ".join(problems)) from exc


class _Members:
    """Reads members named by the manifest, checking size and sha256 against ``files``."""

    def __init__(self, archive: _Archive, manifest: ArchiveManifest) -> None:
        present = set(archive.infos) - {MANIFEST}
        listed = set(manifest.files)
        extra, missing = sorted(present - listed), sorted(listed - present)
        if extra:
            raise InvalidInput(f"archive member {extra[0]!r} is not listed in {MANIFEST} files")
        if missing:
            raise InvalidInput(f"archive: member {missing[0]!r} listed in {MANIFEST} is missing")
        self.archive, self.files = archive, manifest.files

    def read(self, name: str, what: str, limit: int | None = None) -> bytes:
        expected = self.files.get(name)
        if expected is None:
            raise InvalidInput(f"{what}: member {name!r} is not listed in {MANIFEST} files")
        data = self.archive.read(name, limit)
        if len(data) != expected.size:
            raise InvalidInput(f"{what}: member {name!r} is {len(data)} bytes, the manifest says {expected.size}")
        if _sha256(data) != expected.sha256:
            raise InvalidInput(f"{what}: checksum mismatch for {name!r} (sha256 differs from the manifest)")
        return data


# ---------------------------------------------------------------- import: writing the building


def _check_recipe(config: object, where: str) -> None:
    """``InvalidInput`` naming the field unless ``config`` is a feature recipe within the
    bounds the server's own recipes keep (``features.FeatureConfig`` checks them): photos
    asked of the building are described with it, and its next training too."""
    if config is None:
        return
    if not isinstance(config, dict):
        raise InvalidInput(f"{where}: must be an object, not {type(config).__name__}")
    try:
        features.config_from_record(config)
    except (TypeError, ValueError) as exc:
        raise InvalidInput(f"{where}.{exc}", extra={"field": f"{where}.{str(exc).split(' ', 1)[0]}"}) from exc


def _check_images(manifest: ArchiveManifest) -> None:
    if manifest.index is not None:
        _check_recipe(manifest.index.config.get("features"), "index.config.features")
    tags = {node.tag for node in manifest.graph.nodes}
    seen_ids: set[int] = set()
    seen_hashes: dict[str, int] = {}
    for i, image in enumerate(manifest.images):
        label = f"images[{i}]"
        if image.tag not in tags:
            raise InvalidInput(f"{label}: tag {image.tag!r} is not a node of the archive's graph")
        if image.source_id in seen_ids:
            raise InvalidInput(f"{label}: source_id {image.source_id} appears twice")
        if image.sha256 in seen_hashes:
            raise InvalidInput(f"{label}: the same bytes as images[{seen_hashes[image.sha256]}]")
        seen_ids.add(image.source_id)
        seen_hashes[image.sha256] = i
        if image.features is not None:
            _check_recipe(image.features.config, f"{label}.features.config")


def _image_row(
    members: _Members, settings: Settings, building_id: int, node: Node, i: int, entry: ArchiveImage
) -> tuple[Image, tuple[np.ndarray, np.ndarray] | None]:
    label = f"images[{i}]"
    data = members.read(entry.content, label, settings.max_upload_bytes)
    if len(data) != entry.byte_size or _sha256(data) != entry.sha256:
        raise InvalidInput(f"{label}: the bytes of {entry.content!r} do not match its byte_size/sha256")
    try:
        info = decode.probe(data)
    except WayfinderError as exc:
        raise InvalidInput(f"{label}: {exc.detail}") from exc
    if f"image/{info.format}" != entry.content_type or (info.width, info.height) != (entry.width, entry.height):
        raise InvalidInput(
            f"{label}: the file is image/{info.format} {info.width}x{info.height}, the manifest "
            f"says {entry.content_type} {entry.width}x{entry.height}"
        )
    if info.width * info.height > settings.max_image_pixels:
        raise PayloadTooLarge(f"{label}: {info.width}x{info.height} pixels; the limit is {settings.max_image_pixels}")
    image = Image(
        building_id=building_id,
        node_id=node.id,
        walk=entry.walk,
        order=entry.order,
        content=data,
        content_type=entry.content_type,
        width=entry.width,
        height=entry.height,
        sha256=entry.sha256,
        byte_size=entry.byte_size,
        created_at=entry.created_at or utcnow(),
    )
    arrays = None
    if entry.features is not None:
        spec = entry.features
        kp_blob = members.read(spec.keypoints, f"{label}.features")
        desc_blob = members.read(spec.descriptors, f"{label}.features")
        try:
            kp, desc = features.from_blobs(kp_blob, desc_blob)
        except ValueError as exc:
            raise InvalidInput(f"{label}.features: {exc}") from exc
        if kp.shape[0] != spec.n_keypoints:
            raise InvalidInput(f"{label}.features: {kp.shape[0]} keypoints stored, n_keypoints says {spec.n_keypoints}")
        image.features = ImageFeatures(
            n_keypoints=spec.n_keypoints,
            keypoints=kp_blob,
            descriptors=desc_blob,
            analysed_width=spec.analysed_width,
            analysed_height=spec.analysed_height,
            config=dict(spec.config),
        )
        arrays = (kp, desc)
    return image, arrays


def _rebuild_index(
    members: _Members,
    spec: ArchiveIndex,
    manifest: ArchiveManifest,
    arrays: dict[int, tuple[np.ndarray, np.ndarray]],
    new_ids: dict[int, int],
) -> tuple[MapIndex, bytes, bytes]:
    """(index, its blob, the centroid bytes): the archived index with its image ids mapped
    from ``source_id`` to the new ids."""
    centroid_bytes = members.read(spec.vocabulary.centroids, "index.vocabulary")
    if len(centroid_bytes) == 0 or len(centroid_bytes) % _CENTROID_BYTES:
        raise InvalidInput(
            f"index.vocabulary: {len(centroid_bytes)} bytes is not a whole number of 128-dimensional float32 centroids"
        )
    centroids = MapIndex.centroids_from_bytes(centroid_bytes)
    if centroids.shape[0] != spec.vocabulary.size:
        raise InvalidInput(
            f"index.vocabulary: {centroids.shape[0]} centroids, the manifest says {spec.vocabulary.size}"
        )
    if not np.isfinite(centroids).all():
        raise InvalidInput("index.vocabulary: centroids hold NaN or infinite values")
    blob = members.read(spec.blob, "index")
    try:
        # An index some of whose images' features do not rebuild it carries its own matching.
        map_index = (
            MapIndex.from_bytes(blob, centroids, present=set(arrays))
            if MapIndex.carries_matching(blob)
            else MapIndex.from_bytes(blob, centroids, arrays)
        )
    except Exception as exc:  # untrusted arrays: any failure (ValueError names the damage) is the archive's
        raise InvalidInput(f"index: {exc}") from exc
    # The blob's own recipe, not the manifest's, is what localize describes photos with.
    _check_recipe(map_index.config.get("features"), "index.blob.config.features")
    if not isinstance(map_index.config.get("on_grid", False), bool):
        raise InvalidInput(f"index.blob.config.on_grid must be true or false, not {map_index.config['on_grid']!r}")
    _check_shapes(map_index)
    tag_of = {image.source_id: image.tag for image in manifest.images}
    for row, (source_id, tag) in enumerate(zip(map_index.image_ids.tolist(), map_index.tags, strict=True)):
        if tag_of.get(int(source_id)) != tag:
            raise InvalidInput(
                f"index: row {row} (image {source_id}) is tagged {tag!r} in the index but "
                f"{tag_of.get(int(source_id))!r} in the manifest"
            )
    if map_index.size != spec.n_images:
        raise InvalidInput(f"index: {map_index.size} images in the blob, n_images says {spec.n_images}")
    map_index.image_ids = np.array([new_ids[int(source_id)] for source_id in map_index.image_ids], np.int64)
    return map_index, map_index.to_bytes(), centroid_bytes


def _check_shapes(map_index: MapIndex) -> None:
    """What ``MapIndex.from_bytes`` does not check but localization indexes by: one row per
    image everywhere, and word ids inside the vocabulary."""
    n, words = map_index.size, map_index.quantizer.size
    lengths = {
        "tags": len(map_index.tags),
        "walks": len(map_index.walks),
        "orders": len(map_index.orders),
        "words": len(map_index.words),
        "tf-idf rows": map_index.inverted.n_images,
    }
    for what, length in lengths.items():
        if length != n:
            raise InvalidInput(f"index: {length} {what} for {n} images")
    for row, ids in enumerate(map_index.words):
        if ids.size and (int(ids.min()) < 0 or int(ids.max()) >= words):
            raise InvalidInput(f"index: row {row} has word ids outside the {words}-word vocabulary")


def _test_photo() -> bytes:
    """A 640x480 JPEG of blurred noise: a photo as a phone sends one, with texture for SIFT."""
    noise = np.random.default_rng(0).integers(0, 256, (60, 80), dtype=np.uint8)
    image = cv2.GaussianBlur(cv2.resize(noise, (640, 480), interpolation=cv2.INTER_CUBIC), (0, 0), 1.5)
    return cv2.imencode(".jpg", image)[1].tobytes()


def _smoke_test(
    serving: ServingIndex, session: Session, settings: Settings, building_id: int, probe: tuple[np.ndarray, np.ndarray]
) -> None:
    """Ask the imported index two questions before accepting it: one of its own images (as
    stored), and a photo decoded and described with the index's own recipe, as every
    localize will be. An archive whose parts are each well-formed but do not fit together
    is refused here rather than failing every later localize."""
    keypoints, descriptors = probe
    try:
        stored = localization.View(
            int(keypoints.shape[0]),
            ranking.encode(
                serving.map_index, keypoints, descriptors, localization.localizer_config(settings).query_ef_search
            ),
            0.0,
            0.0,
        )
        photo = localization.describe(serving, settings, [("a test photo", _test_photo())], threads=1)[0]
        graph = localization.load_graph(session, building_id)
        finite = all(
            math.isfinite(
                localization.answer(serving, graph, settings, [view], localization.parse_tests(None, 1))["confidence"]
            )
            for view in (stored, photo)
        )
        # What reading the building reports of its index (GET /v1/buildings) must work too.
        retrain_advice(serving.map_index.config)
    except Exception as exc:  # any failure here is the archive's, reported as such
        raise InvalidInput(
            f"index: the archived index cannot answer a test query ({type(exc).__name__}: {exc})"
        ) from exc
    if not finite:
        raise InvalidInput("index: the archived index answers a test query with a non-finite confidence")


def _store_index(
    session: Session,
    settings: Settings,
    building_id: int,
    spec: ArchiveIndex,
    manifest: ArchiveManifest,
    members: _Members,
    arrays: dict[int, tuple[np.ndarray, np.ndarray]],
    new_ids: dict[int, int],
) -> ServingIndex:
    """Store the archived vocabulary and index (remapped to ``new_ids``), tested with one query."""
    map_index, blob, centroid_bytes = _rebuild_index(members, spec, manifest, arrays, new_ids)
    vocabulary = Vocabulary(
        building_id=building_id,
        size=spec.vocabulary.size,
        config=dict(spec.vocabulary.config),
        centroids=centroid_bytes,
        n_descriptors=spec.vocabulary.n_descriptors,
    )
    session.add(vocabulary)
    session.flush()
    record = MapIndexRecord(
        building_id=building_id,
        version=spec.version,
        vocabulary_id=vocabulary.id,
        blob=blob,
        config=dict(spec.config),
        n_images=map_index.size,
        created_at=spec.created_at or utcnow(),
    )
    session.add(record)
    session.flush()
    serving = ServingIndex(
        building_id=building_id,
        version=record.version,
        index_id=record.id,
        map_index=map_index,
        loaded_at=utcnow(),
        trained_at=record.created_at,
    )
    if map_index.size:
        source_of = {image_id: source_id for source_id, image_id in new_ids.items()}
        _smoke_test(serving, session, settings, building_id, arrays[source_of[int(map_index.image_ids[0])]])
    return serving


def import_building(
    session: Session, settings: Settings, registry: IndexRegistry, data: bytes, name: str | None = None
) -> ImportOutcome:
    """Load an ``export_building`` archive as a new building named ``name`` (default: the
    archive's). Flushes only; the serving index is swapped in after the caller commits.

    Raises ``InvalidInput`` (422) for anything wrong with the archive, naming it;
    ``PayloadTooLarge`` (413) over a size limit; ``Conflict`` (409) if the name is taken;
    ``InvalidGraph`` (422) if the graph fails validation.
    """
    archive = _Archive(data, settings)
    manifest = _read_manifest(archive)
    members = _Members(archive, manifest)
    _check_images(manifest)
    if name is not None and not name.strip():
        raise InvalidInput("name must not be empty")
    building = create_building(session, name if name is not None else manifest.building.name)
    graph_service.replace_graph(session, building.id, *graph_service.specs_of(manifest.graph))
    nodes = graph_service.nodes_by_tag(session, building.id)
    stored: list[tuple[int, Image]] = []
    arrays: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for i, entry in enumerate(manifest.images):
        image, image_arrays = _image_row(members, settings, building.id, nodes[entry.tag], i, entry)
        session.add(image)
        stored.append((entry.source_id, image))
        if image_arrays is not None:
            arrays[entry.source_id] = image_arrays
    session.flush()
    new_ids = {source_id: image.id for source_id, image in stored}

    serving = None
    if manifest.index is not None:
        serving = _store_index(session, settings, building.id, manifest.index, manifest, members, arrays, new_ids)
        building.serving_index_id = serving.index_id
        session.flush()
        # Only once the rows are committed may localize use them (a rollback must leave nothing serving).
        session.info.setdefault(ON_COMMIT, []).append(partial(registry.swap, building.id, serving))
    return ImportOutcome(
        building_id=building.id,
        name=building.name,
        source_name=manifest.building.name,
        image_count=len(stored),
        node_count=len(nodes),
        index_version=serving.version if serving else None,
        vocabulary_size=int(serving.map_index.quantizer.size) if serving else None,
    )
