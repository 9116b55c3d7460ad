"""ORB vocabulary for ORB-SLAM3: a DBoW2 tree built by hierarchical k-means over ORB
descriptors, written in DBoW2's text format, and the shipped copy resolved at run time.

DBoW2 text format (what ``TemplatedVocabulary::loadFromTextFile`` reads)::

    k L scoring weighting                      # header, e.g. "10 4 0 0" (L1 norm, TF-IDF)
    parent isLeaf d0 d1 ... d31 weight         # one line per node except the root,
    ...                                        # parents before children, no trailing newline

``d0..d31`` are the 32 bytes of the node's ORB descriptor (decimal), ``weight`` the idf
weight ``log(N / n_i)`` of a leaf (word), 0 for inner nodes. A leaf weight of exactly 0
marks a "stopped" word, so leaf weights are floored at a small positive value.

The vocabulary shipped in :mod:`ecsv_recon.data` is built by ``scripts/build_orb_vocab.py``
from synthetic renders (:mod:`ecsv_recon.synth`) and stored gzip-compressed; it is
decompressed once into a cache file (atomically) because ORB-SLAM3 reads a plain path.
"""

from __future__ import annotations

import gzip
import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.atomic import atomic_write_bytes

DATA_DIR = Path(__file__).resolve().parents[1] / "data"
SHIPPED_VOCAB = DATA_DIR / "orb_vocab.txt.gz"
MIN_LEAF_WEIGHT = 1e-3


@dataclass
class VocabTree:
    """A DBoW2 vocabulary tree.

    Attributes:
        k: branching factor; L: depth levels (the root is not a level).
        parents: ``(M,)`` int parent node id of nodes ``1..M`` (node 0 is the root).
        is_leaf: ``(M,)`` bool.
        descriptors: ``(M, 32)`` uint8 node centres.
        weights: ``(M,)`` float idf weights (0 for inner nodes, > 0 for leaves).
    """

    k: int
    L: int
    parents: np.ndarray
    is_leaf: np.ndarray
    descriptors: np.ndarray
    weights: np.ndarray

    @property
    def n_words(self) -> int:
        return int(self.is_leaf.sum())

    def to_text(self) -> str:
        """DBoW2 text (header + node lines, no trailing newline)."""
        lines = [f"{self.k} {self.L} 0 0"]
        for p, leaf, d, w in zip(self.parents, self.is_leaf, self.descriptors, self.weights):
            lines.append(f"{int(p)} {int(leaf)} " + " ".join(str(int(x)) for x in d) + f" {float(w):.6g}")
        return "\n".join(lines)


def _unpack(desc: np.ndarray) -> np.ndarray:
    """``(N, 32)`` uint8 descriptors -> ``(N, 256)`` float32 bits."""
    return np.unpackbits(desc, axis=1).astype(np.float32)


def _hamming(bits: np.ndarray, centre_bits: np.ndarray) -> np.ndarray:
    """Hamming distances ``(N, C)`` between bit rows ``(N, 256)`` and centres ``(C, 256)``."""
    return bits @ (1.0 - centre_bits).T + (1.0 - bits) @ centre_bits.T


def _kmeans_binary(bits: np.ndarray, k: int, rng: np.random.Generator, iters: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """k-means++ seeding and Lloyd iterations with bit-majority centres (Hamming metric).

    Returns:
        ``(C, 256)`` float32 centre bits (C <= k) and ``(N,)`` int assignment.
    """
    n = bits.shape[0]
    first = int(rng.integers(n))
    centres = [bits[first]]
    d2 = _hamming(bits, bits[first : first + 1])[:, 0] ** 2
    while len(centres) < k:
        total = d2.sum()
        if total <= 0:
            break  # all remaining descriptors equal an existing centre
        idx = int(rng.choice(n, p=d2 / total))
        centres.append(bits[idx])
        d2 = np.minimum(d2, _hamming(bits, bits[idx : idx + 1])[:, 0] ** 2)
    C = np.stack(centres)
    assign = np.argmin(_hamming(bits, C), axis=1)
    for _ in range(iters):
        new_C = []
        for c in range(C.shape[0]):
            members = bits[assign == c]
            new_C.append((members.mean(axis=0) > 0.5).astype(np.float32) if len(members) else C[c])
        new_C = np.stack(new_C)
        new_assign = np.argmin(_hamming(bits, new_C), axis=1)
        C = new_C
        if np.array_equal(new_assign, assign):
            break
        assign = new_assign
    # drop empty clusters
    used = np.unique(assign)
    remap = -np.ones(C.shape[0], dtype=np.int64)
    remap[used] = np.arange(used.size)
    return C[used], remap[assign]


def build_vocabulary(
    descriptors_per_image: list[np.ndarray], k: int = 10, L: int = 4, seed: int = 0, iters: int = 10
) -> VocabTree:
    """Hierarchical k-means vocabulary over ORB descriptors.

    Args:
        descriptors_per_image: one ``(n_i, 32)`` uint8 array per training image (the
            per-image grouping gives the idf weights ``log(N_images / n_images_with_word)``).
        k: branching factor (<= 20); L: levels (1..5, as ORB-SLAM3's loader allows).
        seed: the same seed and input give the same vocabulary, byte for byte.
    """
    if not 2 <= k <= 20 or not 1 <= L <= 5:
        raise ValueError(f"need 2 <= k <= 20 and 1 <= L <= 5 (got k={k}, L={L})")
    descs = [d for d in descriptors_per_image if d is not None and len(d)]
    if not descs:
        raise ValueError("no descriptors to build a vocabulary from")
    all_desc = np.concatenate(descs).astype(np.uint8)
    image_of = np.concatenate([np.full(len(d), i) for i, d in enumerate(descs)])
    bits_all = _unpack(all_desc)
    rng = np.random.default_rng(seed)

    parents: list[int] = []
    leaf: list[bool] = []
    centres: list[np.ndarray] = []
    members: list[np.ndarray] = []  # descriptor indices per node (for leaves: the word's)
    # breadth-first so that every parent line precedes its children
    queue: list[tuple[int, np.ndarray, int]] = [(0, np.arange(len(all_desc)), 0)]  # node id, members, level
    while queue:
        next_queue: list[tuple[int, np.ndarray, int]] = []
        for node_id, idx, level in queue:
            bits = bits_all[idx]
            if len(idx) <= k:
                C = bits
                assign = np.arange(len(idx))
            else:
                C, assign = _kmeans_binary(bits, k, rng, iters)
            for c in range(C.shape[0]):
                child_idx = idx[assign == c]
                child_id = len(parents) + 1
                parents.append(node_id)
                centres.append(C[c])
                members.append(child_idx)
                is_leaf = level + 1 >= L or len(child_idx) <= 1
                leaf.append(is_leaf)
                if not is_leaf:
                    next_queue.append((child_id, child_idx, level + 1))
        queue = next_queue

    n_images = len(descs)
    weights = np.zeros(len(parents))
    for i, (is_leaf, idx) in enumerate(zip(leaf, members)):
        if is_leaf:
            n_i = max(len(np.unique(image_of[idx])), 1)
            weights[i] = max(np.log(n_images / n_i), MIN_LEAF_WEIGHT)
    desc_bytes = np.packbits(np.stack(centres).astype(np.uint8), axis=1)
    return VocabTree(k, L, np.array(parents), np.array(leaf), desc_bytes, weights)


def read_vocab_header(path: Path) -> tuple[int, int, int, int]:
    """``(k, L, scoring, weighting)`` of a DBoW2 text vocabulary; InputError if malformed."""
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rt") as fh:
            first = fh.readline().split()
            second = fh.readline().split()
    except (OSError, UnicodeDecodeError, EOFError) as exc:
        raise InputError(f"cannot read ORB vocabulary ({exc})", path) from None
    try:
        k, L, s, w = (int(x) for x in first)
    except ValueError:
        raise InputError("not a DBoW2 text vocabulary (header must be 'k L scoring weighting')", path) from None
    if not (0 < k <= 20 and 1 <= L <= 10 and 0 <= s <= 5 and 0 <= w <= 3) or len(second) != 35:
        raise InputError("not a DBoW2 ORB text vocabulary (bad header or node line)", path)
    return k, L, s, w


def _cache_dir() -> Path:
    base = os.environ.get("ECSV_RECON_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "ecsv-recon"
    )
    return Path(base).resolve()


def resolve_vocabulary(vocab: Path | None = None) -> Path:
    """A plain-text vocabulary path ORB-SLAM3 can load.

    ``vocab``: a user's file (e.g. the official ``ORBvoc.txt``; ``.gz`` is decompressed to
    the cache). None: the shipped vocabulary, decompressed once into
    ``$ECSV_RECON_CACHE`` (default ``~/.cache/ecsv-recon``), named by its content hash.
    The path is absolute (ORB-SLAM3 runs in another folder).
    """
    src = (Path(vocab) if vocab is not None else SHIPPED_VOCAB).resolve()
    if not src.is_file():
        raise InputError("ORB vocabulary not found", src)
    read_vocab_header(src)
    if src.suffix != ".gz":
        return src
    data = src.read_bytes()
    digest = hashlib.sha1(data).hexdigest()[:12]
    target = _cache_dir() / f"{src.name[:-3].removesuffix('.txt')}-{digest}.txt"
    if not target.is_file():
        atomic_write_bytes(target, gzip.decompress(data))
    return target
