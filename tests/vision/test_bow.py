"""bow: the inverted file against dense tf-idf computed by hand with numpy."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from app.vision import bow

VOCAB = 64


def _word_lists(seed: int, n_images: int = 40, vocab: int = VOCAB) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    lists = []
    for i in range(n_images):
        n = int(rng.integers(0, 120))
        # Zipf-ish: some words are common, some rare, so idf varies.
        words = np.minimum(rng.zipf(1.3, n) - 1, vocab - 1) if i % 2 else rng.integers(0, vocab, n)
        lists.append(words.astype(np.int64))
    lists.append(np.zeros(0, np.int64))  # an image without words
    lists.append(np.full(7, 5))  # one word only
    return lists


def _dense_counts(word_lists, vocab: int = VOCAB) -> np.ndarray:
    counts = np.zeros((len(word_lists), vocab))
    for i, words in enumerate(word_lists):
        for w in words:
            if 0 <= w < vocab:
                counts[i, w] += 1
    return counts


def _dense_tfidf(counts: np.ndarray, idf: np.ndarray, sqrt_tf: bool) -> np.ndarray:
    tf = np.sqrt(counts) if sqrt_tf else counts
    weights = tf * idf
    norms = np.linalg.norm(weights, axis=-1, keepdims=True)
    return np.divide(weights, norms, out=np.zeros_like(weights), where=norms > 0)


def _dense_idf(counts: np.ndarray) -> np.ndarray:
    n = counts.shape[0]
    df = (counts > 0).sum(axis=0)
    return np.where(df > 0, np.log(n / np.maximum(df, 1)), 0.0)


def _as_dense(vector: bow.SparseVector, vocab: int = VOCAB) -> np.ndarray:
    out = np.zeros(vocab)
    np.add.at(out, vector.words, vector.weights)
    return out


@pytest.mark.parametrize("sqrt_tf", [True, False])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_score_equals_brute_force_dense_cosine(seed, sqrt_tf):
    lists = _word_lists(seed)
    index = bow.InvertedIndex.from_word_lists(lists, VOCAB, bow.BowConfig(sqrt_tf=sqrt_tf))
    counts = _dense_counts(lists)
    idf = _dense_idf(counts)
    np.testing.assert_allclose(index.idf, idf, rtol=1e-6, atol=1e-7)
    database = _dense_tfidf(counts, idf, sqrt_tf)
    rng = np.random.default_rng(100 + seed)
    for _ in range(10):
        query_words = rng.integers(0, VOCAB, int(rng.integers(1, 150)))
        query_counts = _dense_counts([query_words])[0]
        query = _dense_tfidf(query_counts, idf, sqrt_tf)
        expected = database @ query
        vector = index.vectorize(query_words)
        np.testing.assert_allclose(_as_dense(vector), query, atol=1e-6)
        scores = index.score(vector)
        assert scores.shape == (len(lists),) and scores.dtype == np.float32
        np.testing.assert_allclose(scores, expected, atol=1e-5)
        assert np.all(scores <= 1 + 1e-5)
    # A database image as its own query scores 1 (if it has any informative word).
    for row in range(len(lists)):
        if np.linalg.norm(database[row]) > 0:
            assert index.score(index.vectorize(lists[row]))[row] == pytest.approx(1.0, abs=1e-5)


def test_vectorize_is_unit_ascending_and_hand_computed():
    # 3 images; word 0 in all (idf 0), word 1 in one, word 2 in two.
    lists = [np.array([0, 1, 1, 1, 1]), np.array([0, 2]), np.array([0, 2, 2])]
    index = bow.InvertedIndex.from_word_lists(lists, 4)
    np.testing.assert_allclose(index.idf, [0.0, np.log(3), np.log(1.5), 0.0], rtol=1e-6)
    vector = index.vectorize(np.array([2, 1, 0, 1, 1, 1]))  # tf: w1=4, w2=1; w0 has idf 0
    a, b = np.sqrt(4) * np.log(3), 1.0 * np.log(1.5)
    assert vector.words.tolist() == [1, 2]
    assert vector.words.dtype == np.int32 and vector.weights.dtype == np.float32
    np.testing.assert_allclose(vector.weights, np.array([a, b]) / np.hypot(a, b), rtol=1e-6)


def test_vectorize_of_empty_is_empty():
    index = bow.InvertedIndex.from_word_lists(_word_lists(3), VOCAB)
    vector = index.vectorize(np.zeros(0, np.int64))
    assert vector.words.shape == (0,) and vector.weights.shape == (0,)
    assert np.array_equal(index.score(vector), np.zeros(index.n_images, np.float32))
    assert index.postings_touched(vector) == 0


def test_out_of_range_words_are_dropped():
    index = bow.InvertedIndex.from_word_lists(_word_lists(4), VOCAB)
    clean = np.array([3, 3, 7, 10, 10, 10])
    noisy = np.array([-1, 3, VOCAB, 3, 7, -1, 10, 10, VOCAB + 100, 10])
    a, b = index.vectorize(clean), index.vectorize(noisy)
    assert np.array_equal(a.words, b.words) and np.array_equal(a.weights, b.weights)
    only_bad = index.vectorize(np.array([-1, VOCAB, 10**6]))
    assert only_bad.words.size == 0
    ids, counts = bow.word_counts(noisy, VOCAB)
    assert ids.tolist() == [3, 7, 10] and counts.tolist() == [2.0, 1.0, 3.0]


def test_building_drops_out_of_range_words():
    lists = _word_lists(5)
    noisy = [np.concatenate([w, [-1, VOCAB, VOCAB + 3]]) for w in lists]
    a = bow.InvertedIndex.from_word_lists(lists, VOCAB)
    b = bow.InvertedIndex.from_word_lists(noisy, VOCAB)
    assert (a.counts != b.counts).nnz == 0


def test_postings_touched_is_sum_of_document_frequencies():
    lists = _word_lists(6)
    index = bow.InvertedIndex.from_word_lists(lists, VOCAB)
    counts = _dense_counts(lists)
    df = (counts > 0).sum(axis=0)
    rng = np.random.default_rng(7)
    for _ in range(10):
        vector = index.vectorize(rng.integers(0, VOCAB, 60))
        assert index.postings_touched(vector) == int(df[vector.words].sum())
        # Only images sharing a query word can score above zero.
        sharing = (counts[:, vector.words] > 0).any(axis=1)
        assert not np.any(index.score(vector)[~sharing])


def test_bytes_round_trip_gives_identical_scores():
    lists = _word_lists(8)
    for sqrt_tf in (True, False):
        index = bow.InvertedIndex.from_word_lists(lists, VOCAB, bow.BowConfig(sqrt_tf=sqrt_tf))
        again = bow.InvertedIndex.from_bytes(index.to_bytes())
        assert again.config == index.config
        assert (again.n_images, again.vocabulary_size) == (index.n_images, index.vocabulary_size)
        assert np.array_equal(again.idf, index.idf)
        rng = np.random.default_rng(9)
        for _ in range(5):
            words = rng.integers(0, VOCAB, 50)
            assert np.array_equal(again.score(again.vectorize(words)), index.score(index.vectorize(words)))


def test_image_vector_equals_row_of_dense_matrix():
    lists = _word_lists(10)
    index = bow.InvertedIndex.from_word_lists(lists, VOCAB)
    counts = _dense_counts(lists)
    database = _dense_tfidf(counts, _dense_idf(counts), True)
    for row in range(len(lists)):
        vector = index.image_vector(row)
        assert vector.words.dtype == np.int32 and vector.weights.dtype == np.float32
        np.testing.assert_allclose(_as_dense(vector), database[row], atol=1e-6)
        assert np.all(vector.weights != 0)  # no explicit zeros stored


def test_image_vector_words_are_ascending():
    index = bow.InvertedIndex.from_word_lists(_word_lists(10), VOCAB)
    for row in range(index.n_images):
        words = index.image_vector(row).words
        assert np.all(np.diff(words) > 0), f"row {row}: {words[:8]}"


def test_empty_index():
    index = bow.InvertedIndex.from_word_lists([], VOCAB)
    assert index.n_images == 0
    assert index.score(index.vectorize(np.array([1, 2]))).shape == (0,)


def test_counts_matrix_with_duplicate_entries_is_summed():
    rows, cols = np.array([0, 0, 1, 2]), np.array([3, 3, 3, 1])
    coo = sp.coo_matrix((np.ones(4), (rows, cols)), shape=(3, 5))
    index = bow.InvertedIndex(coo.tocsr())
    dense = coo.toarray()
    np.testing.assert_allclose(index.idf, _dense_idf(dense), rtol=1e-6)
    assert index.counts[0, 3] == 2


def test_a_csr_counts_matrix_with_duplicate_entries_is_summed() -> None:
    """A CSR matrix built from (data, indices, indptr) keeps duplicate entries as they are
    (unlike a COO one converted to CSR): they must count once towards the document
    frequency, or the idf of a repeated word is too low and every score changes."""
    # Image 0 has word 3 twice as two entries, image 1 word 3 once, image 2 word 1 once.
    counts = sp.csr_matrix((np.ones(4, np.float32), np.array([3, 3, 3, 1]), np.array([0, 2, 3, 4])), shape=(3, 5))
    assert counts.nnz == 4 and not counts.has_canonical_format
    index = bow.InvertedIndex(counts)
    np.testing.assert_allclose(index.idf, [0.0, np.log(3), 0.0, np.log(1.5), 0.0], rtol=1e-6)
    assert index.counts[0, 3] == 2
    # Image 0's vector is word 3 alone (unit weight), so its own score is 1.
    assert index.image_vector(0).words.tolist() == [3]
    np.testing.assert_allclose(index.image_vector(0).weights, [1.0], rtol=1e-6)
