"""Bag of visual words: tf-idf vectors and an inverted file with cosine scoring.

The index keeps two sparse matrices over the same weights: ``by_word`` (W x N, one
row per word, i.e. the posting lists) for scoring, and ``by_image`` (N x W) for
reading back an image's own vector (query expansion). Scoring touches only the
posting lists of the query's words, so its cost grows with their length, never
with a dense scan over all images.
"""

from __future__ import annotations

import io
from dataclasses import asdict, dataclass

import numpy as np
import scipy.sparse as sp

__all__ = ["BowConfig", "SparseVector", "InvertedIndex", "word_counts"]


@dataclass(frozen=True)
class BowConfig:
    """``sqrt_tf``: damp bursty words (repeated texture) with sqrt of the count."""

    sqrt_tf: bool = True

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class SparseVector:
    """A unit-norm tf-idf vector: (M,) int32 word ids ascending, (M,) float32 weights."""

    words: np.ndarray
    weights: np.ndarray

    @classmethod
    def empty(cls) -> SparseVector:
        return cls(np.zeros(0, np.int32), np.zeros(0, np.float32))


def word_counts(words: np.ndarray, vocabulary_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(N,) int word ids -> (unique ids ascending int32, counts float32). ``-1`` is dropped."""
    words = np.asarray(words)
    words = words[(words >= 0) & (words < vocabulary_size)]
    if words.size == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.float32)
    ids, counts = np.unique(words, return_counts=True)
    return ids.astype(np.int32), counts.astype(np.float32)


def _normalise(values: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(values))
    return (values / norm).astype(np.float32) if norm > 0 else values.astype(np.float32)


class InvertedIndex:
    """tf-idf index over N images and a vocabulary of W words."""

    def __init__(self, counts: sp.csr_matrix, config: BowConfig = BowConfig()) -> None:
        """``counts``: (N, W) sparse word counts, one row per image."""
        self.config = config
        self.counts = counts.tocsr().astype(np.float32)
        self.counts.sum_duplicates()
        self.n_images, self.vocabulary_size = self.counts.shape
        document_frequency = np.bincount(self.counts.indices, minlength=self.vocabulary_size)
        self.idf = np.zeros(self.vocabulary_size, np.float32)
        present = document_frequency > 0
        self.idf[present] = np.log(self.n_images / document_frequency[present]).astype(np.float32)
        weights = self.counts.copy()
        if config.sqrt_tf:
            weights.data = np.sqrt(weights.data)
        weights = weights.multiply(self.idf[np.newaxis, :]).tocsr()
        norms = np.sqrt(np.asarray(weights.multiply(weights).sum(axis=1)).ravel())
        norms[norms == 0] = 1.0
        self.by_image: sp.csr_matrix = sp.csr_matrix(sp.diags(1.0 / norms) @ weights, dtype=np.float32)
        self.by_image.eliminate_zeros()
        self.by_image.sort_indices()
        self.by_word: sp.csr_matrix = self.by_image.T.tocsr()
        self.by_word.sort_indices()

    @classmethod
    def from_word_lists(
        cls, word_lists: list[np.ndarray], vocabulary_size: int, config: BowConfig = BowConfig()
    ) -> InvertedIndex:
        """Build from one (n_i,) int array of word ids per image."""
        rows, cols, vals = [], [], []
        for row, words in enumerate(word_lists):
            ids, counts = word_counts(words, vocabulary_size)
            rows.append(np.full(ids.shape, row, np.int32))
            cols.append(ids)
            vals.append(counts)
        if rows:
            matrix = sp.csr_matrix(
                (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                shape=(len(word_lists), vocabulary_size),
            )
        else:
            matrix = sp.csr_matrix((0, vocabulary_size), dtype=np.float32)
        return cls(matrix, config)

    def vectorize(self, words: np.ndarray) -> SparseVector:
        """(n,) int word ids of a query image -> its unit tf-idf vector."""
        ids, counts = word_counts(words, self.vocabulary_size)
        if ids.size == 0:
            return SparseVector.empty()
        tf = np.sqrt(counts) if self.config.sqrt_tf else counts
        weights = tf * self.idf[ids]
        keep = weights > 0
        return SparseVector(ids[keep], _normalise(weights[keep]))

    def image_vector(self, image_row: int) -> SparseVector:
        """The stored unit vector of image ``image_row``."""
        start, end = self.by_image.indptr[image_row], self.by_image.indptr[image_row + 1]
        return SparseVector(
            self.by_image.indices[start:end].astype(np.int32), self.by_image.data[start:end].astype(np.float32)
        )

    def score(self, query: SparseVector) -> np.ndarray:
        """Cosine similarity of ``query`` with every image: (N,) float32.

        Only the posting lists of the query's words are read.
        """
        if query.words.size == 0 or self.n_images == 0:
            return np.zeros(self.n_images, np.float32)
        postings = self.by_word[query.words]
        return np.asarray(postings.T @ query.weights, dtype=np.float32).ravel()

    def postings_touched(self, query: SparseVector) -> int:
        """How many (word, image) entries scoring ``query`` reads."""
        if query.words.size == 0:
            return 0
        lengths = self.by_word.indptr[query.words + 1] - self.by_word.indptr[query.words]
        return int(lengths.sum())

    def to_bytes(self) -> bytes:
        buffer = io.BytesIO()
        c = self.counts
        np.savez_compressed(
            buffer,
            indptr=c.indptr.astype(np.int64),
            indices=c.indices.astype(np.int32),
            data=c.data.astype(np.float32),
            shape=np.array(c.shape, np.int64),
            sqrt_tf=np.array([self.config.sqrt_tf]),
        )
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, blob: bytes) -> InvertedIndex:
        with np.load(io.BytesIO(blob)) as z:
            shape = tuple(int(v) for v in z["shape"])
            counts = sp.csr_matrix((z["data"], z["indices"], z["indptr"]), shape=shape)
            config = BowConfig(sqrt_tf=bool(z["sqrt_tf"][0]))
        return cls(counts, config)
