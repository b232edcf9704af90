"""Pairs to match by image retrieval: a bag of visual words of the folder's own features, no downloaded tree.

COLMAP's vocabulary-tree matcher needs a tree trained elsewhere (a download).
Here the words are a k-means (faiss, on the descriptors' principal axes as
in :mod:`.nn_matching`) of a sample of the folder's own descriptors; each
image is the tf-idf weighted histogram of its features' nearest words
(Sivic & Zisserman 2003, Nistér & Stewénius 2006 without the tree), and two
images are as similar as the cosine of their histograms. Each image is paired
with its ``neighbours`` most similar images and, in name order, its next
``sequential_overlap`` ones (photos taken in a row), so that an unordered
folder of hundreds of photos costs ``N (neighbours + overlap)`` pairs at most
rather than ``N (N - 1) / 2``. Recall against exhaustive matching on the
shared sets: docs/run.md, "Matching".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .nn_matching import Vocabulary

__all__ = ["RetrievalOptions", "word_histograms", "similarities", "retrieval_pairs"]


@dataclass(frozen=True, kw_only=True)
class RetrievalOptions:
    """Vocabulary and pairing of image retrieval."""

    words: int = 4096  # visual words (fewer when the folder has fewer descriptors)
    dims: int = 32  # principal axes the words live on
    sample_per_word: int = 10
    kmeans_iterations: int = 8
    neighbours: int = 20  # most similar images each image is paired with
    sequential_overlap: int = 10  # each image is also paired with its next ones in name order


def word_histograms(descriptors: Sequence[np.ndarray], vocabulary: Vocabulary) -> np.ndarray:
    """(num_images, words) counts of each image's descriptors by nearest word."""
    out = np.zeros((len(descriptors), vocabulary.size))
    for k, d in enumerate(descriptors):
        if len(d):
            words = vocabulary.nearest_cells(vocabulary.project(d), 1)[:, 0]
            out[k] = np.bincount(words, minlength=vocabulary.size)
    return out


def similarities(histograms: np.ndarray) -> np.ndarray:
    """(n, n) cosine similarities of tf-idf weighted histograms; 0 on the diagonal and for images without words.

    >>> s = similarities(np.array([[2.0, 0, 1], [2, 0, 1], [0, 3, 0]]))
    >>> bool(s[0, 1] > 0.99), float(s[0, 2]), float(s[0, 0])
    (True, 0.0, 0.0)
    """
    h = np.asarray(histograms, dtype=np.float64)
    n = len(h)
    documents = np.maximum((h > 0).sum(axis=0), 1)
    idf = np.log(max(n, 1) / documents)
    tf = h / np.maximum(h.sum(axis=1, keepdims=True), 1.0)
    w = tf * idf
    norms = np.linalg.norm(w, axis=1, keepdims=True)
    w = np.divide(w, norms, out=np.zeros_like(w), where=norms > 0)
    s = w @ w.T
    np.fill_diagonal(s, 0.0)
    return s


def retrieval_pairs(descriptors: dict[int, np.ndarray], names: dict[int, str], options: RetrievalOptions =
                    RetrievalOptions(), *, rng: np.random.Generator) -> tuple[list[tuple[int, int]], np.ndarray]:
    """Image-id pairs (id1 < id2) to match, and the (n, n) similarities in sorted-name order of the ids.

    ``descriptors``: image id -> (N, 128) uint8; ``names``: image id -> file name.
    """
    ids = sorted(descriptors, key=lambda i: names[i])
    n = len(ids)
    pairs: set[tuple[int, int]] = set()
    for k in range(n):
        for j in range(k + 1, min(n, k + 1 + options.sequential_overlap)):
            pairs.add((min(ids[k], ids[j]), max(ids[k], ids[j])))
    with_features = [d for d in (descriptors[i] for i in ids) if len(d)]
    if not with_features:
        return sorted(pairs), np.zeros((n, n))
    vocabulary = Vocabulary.train(with_features, options.words, rng=rng, sample_per_cell=options.sample_per_word,
                                  iterations=options.kmeans_iterations, dims=options.dims)
    s = similarities(word_histograms([descriptors[i] for i in ids], vocabulary))
    order = np.argsort(-s, axis=1, kind="stable")
    for k in range(n):
        for j in order[k, :options.neighbours]:
            if j != k and s[k, j] > 0:
                pairs.add((min(ids[k], ids[j]), max(ids[k], ids[j])))
    return sorted(pairs), s
