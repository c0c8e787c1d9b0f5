"""The trained map of one building as arrays: vocabulary, inverted file and the
per-image features that verification needs.

``MapIndex.build`` runs the training stages (k-means, word assignment, tf-idf, and
the FAB-MAP appearance model over the same words: a Chow-Liu tree and one place per
tag); ``to_bytes``/``from_bytes`` keep the trained part as one blob, while keypoints
and descriptors stay with each image and are handed back in at load time.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from app.vision import bow, features, verify, vocabulary
from app.vision.fabmap import FabMap, FabMapConfig, observations

__all__ = ["MapIndex", "ImageEntry"]

FORMAT_VERSION = 1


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
    aligned with each image's keypoints. ``descriptors``: N arrays (n_i, d) float32,
    RootSIFT projected by ``projection`` for matching. ``keypoints``: N arrays
    (n_i, 2) float32. ``calibration``: the confidence model's parameters (see
    ``confidence``), fitted after training; empty means the built-in default.
    ``fabmap``: the FAB-MAP model whose places are the distinct tags in ``fabmap_tags``
    order (None for an index trained without it).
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
    ) -> "MapIndex":
        """Train a vocabulary on all entries' RootSIFT, assign words, build tf-idf and
        (unless ``fabmap_config`` is None) the FAB-MAP model.

        ``progress(stage, fraction)`` is called with stages "kmeans", "assign", "index".
        """
        report = progress or (lambda stage, fraction: None)
        rootsift = [features.root_sift(e.descriptors) for e in entries]
        all_descriptors = (
            np.concatenate(rootsift, axis=0) if rootsift else np.zeros((0, 128), np.float32)
        )
        centroids = vocabulary.train(all_descriptors, vocabulary_config, lambda f: report("kmeans", f))
        quantizer = vocabulary.Quantizer(centroids, hnsw=vocabulary_config.hnsw)
        # One search per chunk of many images: per-image calls leave faiss's BLAS
        # far from its throughput (measured 3 vs 15 GFLOPS on this machine).
        chunk = 100_000
        flat_words = np.zeros(all_descriptors.shape[0], np.int32)
        for start in range(0, all_descriptors.shape[0], chunk):
            flat_words[start : start + chunk] = quantizer.assign(all_descriptors[start : start + chunk])
            report("assign", min(1.0, (start + chunk) / max(1, all_descriptors.shape[0])))
        lengths = np.array([d.shape[0] for d in rootsift], np.int64)
        words = list(np.split(flat_words, np.cumsum(lengths)[:-1])) if len(rootsift) else []
        report("assign", 1.0)
        inverted = bow.InvertedIndex.from_word_lists(words, quantizer.size, bow_config)
        projection = verify.MatchProjection.fit(all_descriptors, match_dims, seed=vocabulary_config.seed)
        tags = [e.tag for e in entries]
        appearance, fabmap_tags = (build_fabmap(words, tags, quantizer.size, fabmap_config)
                                   if fabmap_config is not None and entries else (None, []))
        report("index", 1.0)
        config = {
            "format_version": FORMAT_VERSION,
            "vocabulary": vocabulary_config.to_dict(),
            "bow": bow_config.to_dict(),
            "n_images": len(entries),
            "n_descriptors": int(all_descriptors.shape[0]),
            "vocabulary_size": int(quantizer.size),
            "match_dims": projection.dims,
            "fabmap": None if appearance is None else {**appearance.config.to_dict(), "places": "tag",
                                                       "tree_total_mi": round(appearance.tree.total_mi, 6)},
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
            descriptors=[projection.apply(r) for r in rootsift],
            projection=projection,
            config=config,
            fabmap=appearance,
            fabmap_tags=fabmap_tags,
        )

    def to_bytes(self) -> bytes:
        """The trained part: word ids per image, tf-idf counts, config, tags.

        The centroids are not in it (they are the vocabulary, stored on their own
        and shared by incremental versions), nor are keypoints and descriptors,
        which live with the images.
        """
        lengths = np.array([w.shape[0] for w in self.words], np.int64)
        flat_words = np.concatenate(self.words) if self.words else np.zeros(0, np.int32)
        meta = {
            "config": self.config,
            "tags": self.tags,
            "walks": self.walks,
            "orders": self.orders,
            "calibration": self.calibration,
            "fabmap_tags": self.fabmap_tags,
        }
        optional = {} if self.fabmap is None else {"fabmap": np.frombuffer(self.fabmap.to_bytes(), np.uint8)}
        buffer = io.BytesIO()
        np.savez(
            buffer,
            **optional,
            image_ids=self.image_ids.astype(np.int64),
            word_lengths=lengths,
            words=flat_words.astype(np.int32),
            inverted=np.frombuffer(self.inverted.to_bytes(), np.uint8),
            projection=np.frombuffer(self.projection.to_bytes(), np.uint8),
            meta=np.frombuffer(json.dumps(meta).encode(), np.uint8),
        )
        return buffer.getvalue()

    @classmethod
    def from_bytes(
        cls, blob: bytes, centroids: np.ndarray, images: dict[int, tuple[np.ndarray, np.ndarray]]
    ) -> "MapIndex":
        """Rebuild from ``to_bytes`` output, the (k, 128) float32 vocabulary, and
        ``images[image_id] = (keypoints, raw SIFT)`` as ``features.from_blobs`` gives.

        Raises ``ValueError`` if the blob is malformed or an image is missing or its
        keypoint count disagrees with the stored word ids.
        """
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as z:
                image_ids = z["image_ids"].astype(np.int64)
                lengths = z["word_lengths"]
                flat_words = z["words"].astype(np.int32)
                inverted = bow.InvertedIndex.from_bytes(z["inverted"].tobytes())
                projection = verify.MatchProjection.from_bytes(z["projection"].tobytes())
                meta = json.loads(z["meta"].tobytes().decode())
                appearance = FabMap.from_bytes(z["fabmap"].tobytes()) if "fabmap" in z.files else None
            config = meta["config"]
            tags, walks, orders = list(meta["tags"]), list(meta["walks"]), list(meta["orders"])
        except Exception as exc:  # any damage to the blob is one failure to the caller
            raise ValueError(f"index blob is unreadable: {exc!r}") from exc
        centroids = np.ascontiguousarray(centroids, np.float32)
        if centroids.shape[0] != inverted.vocabulary_size:
            raise ValueError(f"vocabulary has {centroids.shape[0]} words but the index expects {inverted.vocabulary_size}")
        words = np.split(flat_words, np.cumsum(lengths)[:-1]) if len(lengths) else []
        keypoints, descriptors = [], []
        for image_id, w in zip(image_ids, words):
            if int(image_id) not in images:
                raise ValueError(f"image {int(image_id)} of the index has no stored features")
            kp, desc = images[int(image_id)]
            if kp.shape[0] != w.shape[0]:
                raise ValueError(f"image {int(image_id)}: {kp.shape[0]} keypoints but {w.shape[0]} words")
            keypoints.append(np.ascontiguousarray(kp, np.float32))
            descriptors.append(projection.apply(features.root_sift(desc)))
        quantizer = vocabulary.Quantizer(centroids, hnsw=bool(config.get("vocabulary", {}).get("hnsw", False)))
        return cls(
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


def build_fabmap(
    words: list[np.ndarray], tags: list[str], n_words: int, config: FabMapConfig = FabMapConfig()
) -> tuple[FabMap, list[str]]:
    """The FAB-MAP model of a map: the Chow-Liu tree learned from every image's
    words, one place per distinct tag (in first-appearance order, returned), and
    new-place samples drawn from the mapped images themselves.

    The paper samples images of other places; a building has only its own, and a
    query that resembles one sample as much as its own place still loses only about
    ``p_new / (1 - p_new) * n_places / n_samples`` of its posterior (see ``FabMap.fit``).
    """
    model = FabMap.fit(observations(words, n_words), config)
    model.add_places(words, groups=tags)
    return model, list(dict.fromkeys(tags))
