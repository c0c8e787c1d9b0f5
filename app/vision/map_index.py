"""The trained map of one building as arrays: vocabulary, inverted file and the
per-image features that verification needs.

``MapIndex.build`` runs the training stages (k-means, word assignment, tf-idf, and
the FAB-MAP appearance model over the same words: a Chow-Liu tree and one place per
tag); ``to_bytes``/``from_bytes`` keep it all as one blob, the images' keypoints
and float16 match codes included, so loading reads arrays and recomputes nothing
(format 2). A format-1 blob (no matching arrays) loads with the images' stored
features handed back in, as does an archive import, which trusts no stored codes.

``MapIndex.updated`` is the incremental path: new images are quantized with the
index's own vocabulary and match projection (no k-means), deleted ones dropped, the
tf-idf rebuilt from every word list, and the FAB-MAP places of the affected tags
rebuilt on the kept Chow-Liu tree. ``MapIndex.rebuilt_on_vocabulary`` does the same
from scratch, as the brute-force reference it must equal.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from app.vision import bow, features, verify, vocabulary
from app.vision.fabmap import FabMap, FabMapConfig, observations

__all__ = ["MapIndex", "ImageEntry", "UpdateStats", "quantization_distances"]

FORMAT_VERSION = 2
# The npz members that let an index load without the images' features (format 2).
_MATCHING_MEMBERS = ("keypoints", "match_codes")

# Descriptors per faiss search: one call over many images keeps BLAS at throughput.
_CHUNK = 100_000


def quantization_distances(descriptors: np.ndarray, centroids: np.ndarray, words: np.ndarray) -> np.ndarray:
    """(N,) float32 Euclidean distance of each (N, 128) float32 RootSIFT row to its
    word's centroid ((k, 128) float32, ``words`` (N,) int32; a ``-1`` word gives NaN).

    RootSIFT rows have unit norm, so distances lie in [0, 2]; their mean says how well
    a vocabulary fits a set of descriptors (the retrain advice compares new images'
    mean with the training descriptors').
    """
    out = np.full(descriptors.shape[0], np.nan, np.float32)
    for start in range(0, descriptors.shape[0], _CHUNK):
        x = descriptors[start : start + _CHUNK]
        w = words[start : start + _CHUNK]
        ok = w >= 0
        diff = x[ok] - centroids[w[ok]]
        out[start : start + _CHUNK][ok] = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    return out


@dataclass(frozen=True)
class UpdateStats:
    """What ``MapIndex.updated`` changed. ``added_mean_distance``: mean quantization
    distance of the added descriptors (None when none was added). ``new_tags``: tags
    the previous index did not have (their confidence uses the calibration's default
    place reliability). ``affected_tags``: tags whose FAB-MAP place was rebuilt."""

    added_ids: list[int]
    removed_ids: list[int]
    added_descriptors: int
    added_mean_distance: float | None
    new_tags: list[str]
    affected_tags: list[str]


@dataclass
class ImageEntry:
    """One mapped image: (n, 2) float32 keypoints and (n, 128) uint8 raw SIFT."""

    image_id: int
    tag: str
    keypoints: np.ndarray
    descriptors: np.ndarray
    walk: str | None = None
    order: int | None = None


@dataclass
class MapIndex:
    """Everything localization reads, in memory.

    ``image_ids``: (N,) int64. ``tags``: N place tags. ``words``: N arrays (n_i,) int32,
    aligned with each image's keypoints. ``descriptors``: N arrays (n_i, d) float32, the
    match codes (``verify.pack_codes``) of RootSIFT projected by ``projection``, widened
    from float16 (``verify.widened_codes``: the same values, so ``to_bytes`` stores the
    codes unchanged; read them with ``verify.unpack_codes``).
    ``keypoints``: N arrays (n_i, 2) float32. ``calibration``: the confidence model's
    parameters (see ``confidence``), fitted after training; empty means the built-in
    default.
    ``fabmap``: the FAB-MAP model (None for an index trained without it); its places
    are labelled by ``fabmap_tags``: one per row, or one per distinct tag
    (``fabmap_places``).
    ``config["grid_images"]``: how many of the images their own size put on the dense
    grid (``features.described_on_grid``), as training counted them; read by
    ``grid_share``. ``config["on_grid"]``: whether the index describes every image on the
    grid (training describes the minority again the majority's way); read by ``on_grid``.
    """

    centroids: np.ndarray
    quantizer: vocabulary.Quantizer
    inverted: bow.InvertedIndex
    image_ids: np.ndarray
    tags: list[str]
    walks: list[str | None]
    orders: list[int | None]
    words: list[np.ndarray]
    keypoints: list[np.ndarray]
    descriptors: list[np.ndarray]
    projection: verify.MatchProjection
    config: dict = field(default_factory=dict)
    calibration: dict = field(default_factory=dict)
    fabmap: FabMap | None = None
    fabmap_tags: list[str] = field(default_factory=list)

    def centroids_bytes(self) -> bytes:
        """The vocabulary as raw float32 bytes (k * 128 * 4)."""
        return np.ascontiguousarray(self.centroids, np.float32).tobytes()

    @staticmethod
    def centroids_from_bytes(blob: bytes) -> np.ndarray:
        return np.frombuffer(blob, np.float32).reshape(-1, 128).copy()

    @property
    def size(self) -> int:
        return int(self.image_ids.shape[0])

    @property
    def grid_share(self) -> float:
        """The share of the images whose own size put them on the dense grid at ingest
        (0 when unrecorded)."""
        return float(self.config.get("grid_images", 0)) / self.size if self.size else 0.0

    @property
    def on_grid(self) -> bool:
        """Whether the images are described on the dense grid (an index trained before
        ``config["on_grid"]`` was recorded: most of them). A photo asked of the map is
        then described on the grid too, whatever its size, and one asked of any other map
        at detections: grid descriptors and detections' hardly ever match."""
        if "on_grid" in self.config:
            return bool(self.config["on_grid"])
        return self.grid_share > 0.5

    def row_of(self) -> dict[int, int]:
        return {int(image_id): row for row, image_id in enumerate(self.image_ids)}

    @classmethod
    def build(
        cls,
        entries: list[ImageEntry],
        vocabulary_config: vocabulary.VocabularyConfig,
        bow_config: bow.BowConfig = bow.BowConfig(),
        match_dims: int = 64,
        progress: Callable[[str, float], None] | None = None,
        extra_config: dict | None = None,
        fabmap_config: FabMapConfig | None = FabMapConfig(),
        fabmap_places: str = "image",
    ) -> MapIndex:
        """Train a vocabulary on all entries' RootSIFT, assign words, build tf-idf and
        (unless ``fabmap_config`` is None) the FAB-MAP model, with one place per image
        (``fabmap_places="image"``, measured best on ie-tower-dev) or per tag ("tag").

        ``progress(stage, fraction)`` is called with stages "kmeans", "assign", "index".
        """
        report = progress or (lambda stage, fraction: None)
        rootsift = [features.root_sift(e.descriptors) for e in entries]
        all_descriptors = np.concatenate(rootsift, axis=0) if rootsift else np.zeros((0, 128), np.float32)
        centroids = vocabulary.train(all_descriptors, vocabulary_config, lambda f: report("kmeans", f))
        quantizer = vocabulary.Quantizer(centroids, hnsw=vocabulary_config.hnsw)
        # One search per chunk of many images: per-image calls leave faiss's BLAS
        # far from its throughput (measured 3 vs 15 GFLOPS on this machine).
        chunk = _CHUNK
        flat_words = np.zeros(all_descriptors.shape[0], np.int32)
        for start in range(0, all_descriptors.shape[0], chunk):
            flat_words[start : start + chunk] = quantizer.assign(all_descriptors[start : start + chunk])
            report("assign", min(1.0, (start + chunk) / max(1, all_descriptors.shape[0])))
        distances = quantization_distances(all_descriptors, centroids, flat_words)
        lengths = np.array([d.shape[0] for d in rootsift], np.int64)
        words = list(np.split(flat_words, np.cumsum(lengths)[:-1])) if len(rootsift) else []
        report("assign", 1.0)
        inverted = bow.InvertedIndex.from_word_lists(words, quantizer.size, bow_config)
        projection = verify.MatchProjection.fit(all_descriptors, match_dims, seed=vocabulary_config.seed)
        tags = [e.tag for e in entries]
        appearance, fabmap_tags = (
            build_fabmap(words, tags, quantizer.size, fabmap_config, fabmap_places)
            if fabmap_config is not None and entries
            else (None, [])
        )
        report("index", 1.0)
        config = {
            "format_version": FORMAT_VERSION,
            "vocabulary": vocabulary_config.to_dict(),
            "bow": bow_config.to_dict(),
            "n_images": len(entries),
            "n_descriptors": int(all_descriptors.shape[0]),
            "vocabulary_size": int(quantizer.size),
            "match_dims": projection.dims,
            "fabmap": None
            if appearance is None
            else {
                **appearance.config.to_dict(),
                "places": fabmap_places,
                "tree_total_mi": round(appearance.tree.total_mi, 6),
            },
            # The baseline the retrain advice compares later additions with.
            "quantization": {"train_mean_distance": _nanmean(distances), "n_descriptors": int(distances.size)},
        }
        config.update(extra_config or {})
        return cls(
            centroids=centroids,
            quantizer=quantizer,
            inverted=inverted,
            image_ids=np.array([e.image_id for e in entries], np.int64),
            tags=tags,
            walks=[e.walk for e in entries],
            orders=[e.order for e in entries],
            words=words,
            keypoints=[np.ascontiguousarray(e.keypoints, np.float32) for e in entries],
            descriptors=[_held_codes(projection, r) for r in rootsift],
            projection=projection,
            config=config,
            fabmap=appearance,
            fabmap_tags=fabmap_tags,
        )

    # -- incremental updates ------------------------------------------------------

    def _encode(self, entries: Sequence[ImageEntry]) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
        """Words (n_i,) int32 and widened match codes (n_i, d) float32 per entry with
        this index's quantizer and projection, and the (sum n_i,) float32 quantization
        distances."""
        rootsift = [features.root_sift(e.descriptors) for e in entries]
        flat = np.concatenate(rootsift, axis=0) if rootsift else np.zeros((0, 128), np.float32)
        flat_words = np.zeros(flat.shape[0], np.int32)
        for start in range(0, flat.shape[0], _CHUNK):
            flat_words[start : start + _CHUNK] = self.quantizer.assign(flat[start : start + _CHUNK])
        distances = quantization_distances(flat, self.centroids, flat_words)
        lengths = np.array([r.shape[0] for r in rootsift], np.int64)
        words = list(np.split(flat_words, np.cumsum(lengths)[:-1])) if rootsift else []
        return words, [_held_codes(self.projection, r) for r in rootsift], distances

    def _derived(
        self,
        image_ids: np.ndarray,
        tags: list[str],
        walks: list,
        orders: list,
        words: list[np.ndarray],
        keypoints: list[np.ndarray],
        descriptors: list[np.ndarray],
        fabmap: FabMap | None,
        fabmap_tags: list[str],
    ) -> MapIndex:
        """A new index on this one's vocabulary, projection and calibration, with the
        tf-idf rebuilt from ``words``: the idf depends on every image, so there is no
        cheaper exact update (experiments/incremental.py times it)."""
        config = json.loads(json.dumps(self.config))  # a deep copy: the serving index keeps its own
        config["n_images"] = int(image_ids.shape[0])
        config["n_descriptors"] = int(sum(int(w.shape[0]) for w in words))
        # The vocabulary (centroids, quantizer) and the projection are shared, not copied.
        return replace(
            self,
            inverted=bow.InvertedIndex.from_word_lists(words, self.quantizer.size, self.inverted.config),
            image_ids=image_ids,
            tags=tags,
            walks=walks,
            orders=orders,
            words=words,
            keypoints=keypoints,
            descriptors=descriptors,
            config=config,
            calibration=json.loads(json.dumps(self.calibration)),
            fabmap=fabmap,
            fabmap_tags=fabmap_tags,
        )

    def _fabmap_copy(self) -> FabMap | None:
        """A private copy of the FAB-MAP model (same tree, places and samples): the
        serving index keeps answering with the original while the copy changes."""
        return None if self.fabmap is None else FabMap.from_bytes(self.fabmap.to_bytes())

    def updated(
        self, added: Sequence[ImageEntry], removed: Iterable[int] = (), refresh_marginals: bool = True
    ) -> tuple[MapIndex, UpdateStats]:
        """This index with ``added`` images and without the ``removed`` image ids, on
        the same vocabulary: no k-means, no new projection, no new Chow-Liu tree.

        Kept rows keep their order, words and descriptors; added rows follow in the
        given order. The inverted file is rebuilt from all word lists (the idf changes
        with every image). FAB-MAP: the places of the tags that gained or lost images
        are removed and re-added from all their images (so they move to the end of
        ``fabmap_tags``); with ``refresh_marginals`` the tree's marginals and
        conditionals are re-estimated from all images (same structure) and every place
        rebuilt on them. The confidence calibration is kept as it is. ``self`` is not
        changed. Raises ``ValueError`` if an added image id is already in the index.
        """
        removed_ids = {int(i) for i in removed} & {int(i) for i in self.image_ids}
        present = {int(i) for i in self.image_ids} - removed_ids
        for e in added:
            if int(e.image_id) in present:
                raise ValueError(f"image {e.image_id} is already in the index")
            present.add(int(e.image_id))
        keep = [r for r, image_id in enumerate(self.image_ids) if int(image_id) not in removed_ids]
        new_words, new_descriptors, distances = self._encode(added)
        tags = [self.tags[r] for r in keep] + [e.tag for e in added]
        words = [self.words[r] for r in keep] + new_words
        image_ids = np.array([int(self.image_ids[r]) for r in keep] + [int(e.image_id) for e in added], np.int64)
        affected = list(
            dict.fromkeys(
                [self.tags[r] for r in range(self.size) if int(self.image_ids[r]) in removed_ids]
                + [e.tag for e in added]
            )
        )
        fabmap, fabmap_tags = self._fabmap_copy(), list(self.fabmap_tags)
        if fabmap is not None and self.fabmap_places == "image":
            # One place per row, in row order: drop the removed rows' places, append the new.
            kept = set(keep)
            fabmap.remove_places([r for r in range(self.size) if r not in kept])
            fabmap.add_places(new_words)
            fabmap_tags = list(tags)
            if refresh_marginals:
                fabmap.refresh_marginals(observations(words, self.quantizer.size))
        elif fabmap is not None:
            affected_set = set(affected)
            fabmap.remove_places([p for p, t in enumerate(fabmap_tags) if t in affected_set])
            fabmap_tags = [t for t in fabmap_tags if t not in affected_set]
            rows = [r for r, t in enumerate(tags) if t in affected_set]
            fabmap.add_places([words[r] for r in rows], groups=[tags[r] for r in rows])
            fabmap_tags += list(dict.fromkeys(tags[r] for r in rows))
            if refresh_marginals:
                fabmap.refresh_marginals(observations(words, self.quantizer.size))
        index = self._derived(
            image_ids,
            tags,
            [self.walks[r] for r in keep] + [e.walk for e in added],
            [self.orders[r] for r in keep] + [e.order for e in added],
            words,
            [self.keypoints[r] for r in keep] + [np.ascontiguousarray(e.keypoints, np.float32) for e in added],
            [self.descriptors[r] for r in keep] + new_descriptors,
            fabmap,
            fabmap_tags,
        )
        if fabmap is not None:
            index.config["fabmap"] = {
                **(index.config.get("fabmap") or {}),
                "marginals": "refreshed" if refresh_marginals else "kept",
            }
        known = set(self.tags)
        stats = UpdateStats(
            added_ids=[int(e.image_id) for e in added],
            removed_ids=sorted(removed_ids),
            added_descriptors=int(distances.size),
            added_mean_distance=_nanmean(distances) if distances.size else None,
            new_tags=[t for t in dict.fromkeys(e.tag for e in added) if t not in known],
            affected_tags=affected,
        )
        return index, stats

    def rebuilt_on_vocabulary(self, entries: Sequence[ImageEntry], refresh_marginals: bool = True) -> MapIndex:
        """From scratch on this index's vocabulary, projection, Chow-Liu tree (and
        new-place samples) and calibration: every entry quantized, the tf-idf and
        every FAB-MAP place built anew. The brute-force reference ``updated`` must
        equal, and what a rebuild without k-means would give."""
        words, descriptors, _ = self._encode(entries)
        tags = [e.tag for e in entries]
        fabmap, fabmap_tags = self._fabmap_copy(), []
        if fabmap is not None:
            fabmap.remove_places(np.arange(fabmap.n_places))
            if refresh_marginals:
                fabmap.refresh_marginals(observations(words, self.quantizer.size))
            per_image = self.fabmap_places == "image"
            fabmap.add_places(words, groups=None if per_image else tags)
            fabmap_tags = list(tags) if per_image else list(dict.fromkeys(tags))
        return self._derived(
            np.array([e.image_id for e in entries], np.int64),
            tags,
            [e.walk for e in entries],
            [e.order for e in entries],
            words,
            [np.ascontiguousarray(e.keypoints, np.float32) for e in entries],
            descriptors,
            fabmap,
            fabmap_tags,
        )

    @property
    def fabmap_places(self) -> str:
        """ "image" (one FAB-MAP place per row) or "tag" (one per distinct tag)."""
        return str((self.config.get("fabmap") or {}).get("places", "tag"))

    @staticmethod
    def stored_image_ids(blob: bytes) -> np.ndarray:
        """(N,) int64 image ids of a ``to_bytes`` blob (``ValueError`` if unreadable)."""
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as z:
                return z["image_ids"].astype(np.int64)
        except Exception as exc:
            raise ValueError(f"index blob is unreadable: {exc!r}") from exc

    @staticmethod
    def stored_word_counts(blob: bytes) -> dict[int, int]:
        """``{image id: its number of words}`` (one a keypoint) of a ``to_bytes`` blob
        (``ValueError`` if unreadable)."""
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as z:
                return dict(zip(z["image_ids"].astype(np.int64).tolist(), z["word_lengths"].astype(np.int64).tolist()))
        except Exception as exc:
            raise ValueError(f"index blob is unreadable: {exc!r}") from exc

    @staticmethod
    def carries_matching(blob: bytes) -> bool:
        """Whether a ``to_bytes`` blob holds the keypoints and match codes (format 2),
        so ``from_bytes`` needs no image features (``ValueError`` if unreadable)."""
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as z:
                return all(name in z.files for name in _MATCHING_MEMBERS)
        except Exception as exc:
            raise ValueError(f"index blob is unreadable: {exc!r}") from exc

    @staticmethod
    def without_matching(blob: bytes) -> bytes:
        """The blob without its keypoints and match codes (what an archive carries: the
        images' features are in it already, and an import recomputes the codes)."""
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as z:
                members = {name: z[name] for name in z.files if name not in _MATCHING_MEMBERS}
        except Exception as exc:
            raise ValueError(f"index blob is unreadable: {exc!r}") from exc
        buffer = io.BytesIO()
        np.savez(buffer, **members)
        return buffer.getvalue()

    def to_bytes(self) -> bytes:
        """Everything but the centroids: word ids, keypoints and float16 match codes per
        image (flat, split by ``word_lengths``), tf-idf counts, projection, FAB-MAP,
        config and tags.

        The centroids are the vocabulary, stored on their own and shared by
        incremental versions.
        """
        lengths = np.array([w.shape[0] for w in self.words], np.int64)
        flat_words = np.concatenate(self.words) if self.words else np.zeros(0, np.int32)
        dims = self.projection.dims
        flat_keypoints = (
            np.concatenate(self.keypoints).astype(np.float32, copy=False)
            if self.keypoints
            else np.zeros((0, 2), np.float32)
        )
        flat_codes = (
            np.concatenate(self.descriptors).astype(verify.CODE_DTYPE, copy=False)
            if self.descriptors
            else np.zeros((0, dims), verify.CODE_DTYPE)
        )
        meta = {
            "config": self.config,
            "tags": self.tags,
            "walks": self.walks,
            "orders": self.orders,
            "calibration": self.calibration,
            "fabmap_tags": self.fabmap_tags,
        }
        optional: dict[str, Any] = (
            {} if self.fabmap is None else {"fabmap": np.frombuffer(self.fabmap.to_bytes(), np.uint8)}
        )
        buffer = io.BytesIO()
        np.savez(
            buffer,
            **optional,
            image_ids=self.image_ids.astype(np.int64),
            word_lengths=lengths,
            words=flat_words.astype(np.int32),
            keypoints=flat_keypoints.reshape(-1, 2),
            match_codes=flat_codes.reshape(-1, dims),
            inverted=np.frombuffer(self.inverted.to_bytes(), np.uint8),
            projection=np.frombuffer(self.projection.to_bytes(), np.uint8),
            meta=np.frombuffer(json.dumps(meta).encode(), np.uint8),
        )
        return buffer.getvalue()

    @classmethod
    def from_bytes(
        cls,
        blob: bytes,
        centroids: np.ndarray,
        images: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
        drop_missing: bool = False,
        present: Collection[int] | None = None,
    ) -> MapIndex:
        """Rebuild from ``to_bytes`` output and the (k, 128) float32 vocabulary.

        Keypoints and match codes come from the blob itself, or, when ``images`` is
        given (``images[image_id] = (keypoints, raw SIFT)`` as ``features.from_blobs``
        gives them; required for a format-1 blob), are recomputed from those features
        and the blob's projection, and every image must be there. Without ``images``,
        ``present`` names the image ids that still exist (None: all of them).

        Raises ``ValueError`` if the blob is malformed, an image's keypoint count
        disagrees with its word ids, or an image is missing. With ``drop_missing`` a
        missing image (deleted since the index was stored) is left out instead,
        exactly as ``updated(removed=...)`` leaves it out.
        """
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as z:
                image_ids = z["image_ids"].astype(np.int64)
                lengths = z["word_lengths"].astype(np.int64)
                flat_words = z["words"].astype(np.int32)
                inverted = bow.InvertedIndex.from_bytes(z["inverted"].tobytes())
                projection = verify.MatchProjection.from_bytes(z["projection"].tobytes())
                meta = json.loads(z["meta"].tobytes().decode())
                appearance = FabMap.from_bytes(z["fabmap"].tobytes()) if "fabmap" in z.files else None
                stored = (
                    (z["keypoints"], z["match_codes"])
                    if images is None and all(name in z.files for name in _MATCHING_MEMBERS)
                    else None
                )
            config = meta["config"]
            tags, walks, orders = list(meta["tags"]), list(meta["walks"]), list(meta["orders"])
        except Exception as exc:  # any damage to the blob is one failure to the caller
            raise ValueError(f"index blob is unreadable: {exc!r}") from exc
        centroids = np.ascontiguousarray(centroids, np.float32)
        if centroids.shape[0] != inverted.vocabulary_size:
            raise ValueError(
                f"vocabulary has {centroids.shape[0]} words but the index expects {inverted.vocabulary_size}"
            )
        if (lengths < 0).any() or int(lengths.sum()) != flat_words.shape[0] or lengths.shape != image_ids.shape:
            raise ValueError(f"word lengths do not split {flat_words.shape[0]} words over {image_ids.shape[0]} images")
        splits = np.cumsum(lengths)[:-1]
        words = np.split(flat_words, splits) if len(lengths) else []
        if stored is not None:
            keypoints, descriptors = cls._stored_matching(stored, splits, flat_words.shape[0], projection.dims)
            alive = None if present is None else {int(i) for i in present}
            missing = [] if alive is None else [int(i) for i in image_ids if int(i) not in alive]
            if missing and not drop_missing:
                raise ValueError(f"image {missing[0]} of the index no longer exists")
        elif images is None:
            raise ValueError(
                "index blob has no keypoints or match codes (format 1): the images' features are needed to load it"
            )
        else:
            keypoints, descriptors, missing = cls._recomputed_matching(
                image_ids, words, images, projection, drop_missing
            )
        quantizer = vocabulary.Quantizer(centroids, hnsw=bool(config.get("vocabulary", {}).get("hnsw", False)))
        loaded = cls(
            centroids=centroids,
            quantizer=quantizer,
            inverted=inverted,
            image_ids=image_ids,
            tags=tags,
            walks=walks,
            orders=orders,
            words=list(words),
            keypoints=keypoints,
            descriptors=descriptors,
            projection=projection,
            config=config,
            calibration=dict(meta.get("calibration") or {}),
            fabmap=appearance,
            fabmap_tags=list(meta.get("fabmap_tags") or []),
        )
        if missing:
            loaded, _ = loaded.updated([], missing)
        return loaded

    @staticmethod
    def _stored_matching(
        stored: tuple[np.ndarray, np.ndarray], splits: np.ndarray, n_words: int, dims: int
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Per-image views of the blob's flat (M, 2) float32 keypoints and of its (M, d)
        codes (float16, or int8 from earlier versions) widened to float32."""
        flat_keypoints, flat_codes = stored
        if flat_keypoints.dtype != np.float32 or flat_keypoints.shape != (n_words, 2):
            raise ValueError(
                f"keypoints are {flat_keypoints.dtype} {flat_keypoints.shape}, expected float32 ({n_words}, 2)"
            )
        if flat_codes.dtype not in verify.CODE_DTYPES or flat_codes.shape != (n_words, dims):
            raise ValueError(
                f"match codes are {flat_codes.dtype} {flat_codes.shape}, expected float16 or int8 ({n_words}, {dims})"
            )
        return list(np.split(flat_keypoints, splits)), list(np.split(verify.widened_codes(flat_codes), splits))

    @staticmethod
    def _recomputed_matching(
        image_ids: np.ndarray,
        words: list[np.ndarray],
        images: dict[int, tuple[np.ndarray, np.ndarray]],
        projection: verify.MatchProjection,
        drop_missing: bool,
    ) -> tuple[list[np.ndarray], list[np.ndarray], list[int]]:
        """Keypoints and match codes from the images' raw SIFT, and the missing ids."""
        keypoints, descriptors = [], []
        missing: list[int] = []
        for image_id, w in zip(image_ids, words):
            if int(image_id) not in images:
                if not drop_missing:
                    raise ValueError(f"image {int(image_id)} of the index has no stored features")
                # A placeholder row, removed by ``updated``.
                missing.append(int(image_id))
                keypoints.append(np.zeros((0, 2), np.float32))
                descriptors.append(np.zeros((0, projection.dims), np.float32))
                continue
            kp, desc = images[int(image_id)]
            if kp.shape[0] != w.shape[0]:
                raise ValueError(f"image {int(image_id)}: {kp.shape[0]} keypoints but {w.shape[0]} words")
            keypoints.append(np.ascontiguousarray(kp, np.float32))
            descriptors.append(_held_codes(projection, features.root_sift(desc)))
        return keypoints, descriptors, missing


def _held_codes(projection: verify.MatchProjection, rootsift: np.ndarray) -> np.ndarray:
    """(n, 128) float32 RootSIFT -> its (n, d) match codes as a ``MapIndex`` holds them:
    projected, packed to float16 (what the blob stores), widened back to float32."""
    return verify.widened_codes(verify.pack_codes(projection.apply(rootsift)))


def _nanmean(values: np.ndarray) -> float | None:
    finite = values[np.isfinite(values)]
    return round(float(finite.mean()), 6) if finite.size else None


def build_fabmap(
    words: list[np.ndarray],
    tags: list[str],
    n_words: int,
    config: FabMapConfig = FabMapConfig(),
    places: str = "image",
) -> tuple[FabMap, list[str]]:
    """The FAB-MAP model of a map: the Chow-Liu tree learned from every image's
    words; one place per image (``places="image"``) or per distinct tag ("tag", in
    first-appearance order); the label (tag) of each place is returned. New-place
    samples are drawn from the mapped images themselves, labelled by tag.

    The paper samples images of other places; a building has only its own, so at
    query time the samples of the likeliest place are left out of the new-place term
    (``FabMap.posterior_leaving_out``).
    """
    if places not in ("image", "tag"):
        raise ValueError(f"FAB-MAP places are 'image' or 'tag', not {places!r}")
    model = FabMap.fit(observations(words, n_words), config, train_labels=tags)
    if places == "image":
        model.add_places(words)
        return model, list(tags)
    model.add_places(words, groups=tags)
    return model, list(dict.fromkeys(tags))
