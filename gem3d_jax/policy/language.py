"""Language for the policy: a word tokenizer built from the task instructions, and two text encoders.

No CLIP weights can be downloaded, so the default encoder is a learned embedding over the (small) vocabulary
of the task instructions, plus learned positions. The CLIP slot is :class:`PrecomputedTextFeatures`: per-sentence
token features ``(L_s, C_f)`` computed offline (e.g. CLIP RN50's ``[77, 512]`` token embeddings, as PerAct uses)
are loaded from a ``.npz`` file (key = sentence, value = array) and projected to the token width.

Tokenisation rule: lower-case, split on whitespace (``"Close the red jar"`` -> ``["close", "the", "red", "jar"]``),
id 0 is the pad token ``<pad>``, real words get ids 1..V-1 in sorted order (so the ids do not depend on the
order in which the sentences were passed). Every sentence becomes ``ids (L,) int32`` and ``mask (L,) bool`` with
``L = max_len`` fixed (pad positions have id 0 and mask False).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Iterable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from gem3d_jax.policy.perceiver import fan_in_uniform

__all__ = [
    "PAD",
    "Tokenizer",
    "UnknownWordError",
    "LearnedLanguageEncoder",
    "TextFeatureTable",
    "load_text_features",
    "PrecomputedTextFeatures",
    "split_words",
]

PAD = "<pad>"


class UnknownWordError(KeyError):
    """A word that is not in the tokenizer's vocabulary (a KeyError: the name is unknown)."""

    def __str__(self) -> str:  # KeyError would print the repr of the message; print it plainly
        return str(self.args[0]) if self.args else ""


def split_words(sentence: str) -> list[str]:
    """The tokenisation rule: lower-case, split on whitespace."""
    if not isinstance(sentence, str):
        raise ValueError(f"a sentence must be a str, got {type(sentence).__name__}: {sentence!r}")
    return sentence.lower().split()


class Tokenizer:
    """Word-level tokenizer over the vocabulary of a list of instruction sentences.

    Args:
      sentences: the task instruction sentences (all templates x variations); their words form the vocabulary.
      max_len: fixed token sequence length L (paper/PerAct: CLIP's 77; we default to 16 because our longest
        instruction has fewer than 10 words and every extra token costs a position in the Perceiver's sequence).
    """

    def __init__(self, sentences: Iterable[str], max_len: int = 16):
        if isinstance(sentences, str):
            raise ValueError("sentences must be a list of str, got a single str")
        sentences = list(sentences)
        if not sentences:
            raise ValueError("sentences is empty: the vocabulary needs at least one sentence")
        if isinstance(max_len, bool) or not isinstance(max_len, (int, np.integer)) or max_len <= 0:
            raise ValueError(f"max_len must be a positive int, got {max_len!r}")
        words = sorted({w for s in sentences for w in split_words(s)})
        if PAD in words:
            raise ValueError(f"the pad token {PAD!r} cannot be a word of a sentence")
        self.max_len = int(max_len)
        self.vocab: tuple[str, ...] = (PAD, *words)
        self._ids = {w: i for i, w in enumerate(self.vocab)}
        self.sentences: tuple[str, ...] = tuple(dict.fromkeys(sentences))  # unique, order kept
        for s in self.sentences:
            self.encode(s)  # raises early when a sentence is longer than max_len

    @property
    def vocab_size(self) -> int:
        """Number of token ids including the pad token."""
        return len(self.vocab)

    def encode(self, sentence: str) -> tuple[np.ndarray, np.ndarray]:
        """sentence -> (ids (L,) int32, mask (L,) bool). Raises UnknownWordError / ValueError."""
        words = split_words(sentence)
        if len(words) > self.max_len:
            raise ValueError(f"sentence {sentence!r} has {len(words)} words, more than max_len={self.max_len}")
        ids = np.zeros((self.max_len,), np.int32)
        for n, w in enumerate(words):
            if w not in self._ids:
                raise UnknownWordError(
                    f"unknown word {w!r} in sentence {sentence!r}; the vocabulary has {self.vocab_size} entries "
                    f"(built from {len(self.sentences)} sentences)")
            ids[n] = self._ids[w]
        mask = np.zeros((self.max_len,), bool)
        mask[: len(words)] = True
        return ids, mask

    def encode_batch(self, sentences: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """B sentences -> (ids (B, L) int32, mask (B, L) bool)."""
        pairs = [self.encode(s) for s in sentences]
        if not pairs:
            return np.zeros((0, self.max_len), np.int32), np.zeros((0, self.max_len), bool)
        return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])

    def decode(self, ids, mask=None) -> str:
        """ids (L,) (and optional mask (L,)) -> the lower-case sentence (pad positions dropped)."""
        ids = np.asarray(ids).reshape(-1)
        keep = ids != 0 if mask is None else np.asarray(mask, bool).reshape(-1)
        return " ".join(self.vocab[int(i)] for i, k in zip(ids, keep) if k)

    def to_dict(self) -> dict:
        """JSON-serialisable description (saved beside checkpoints); :meth:`from_dict` rebuilds it."""
        return {"sentences": list(self.sentences), "max_len": self.max_len}

    @classmethod
    def from_dict(cls, d: dict) -> "Tokenizer":
        return cls(d["sentences"], max_len=d["max_len"])


class LearnedLanguageEncoder(nnx.Module):
    """Default language encoder: learned word embedding + learned positions.

    ids (B, L) int32, mask (B, L) bool -> (tokens (B, L, C), mask (B, L) bool), C = ``dim``.
    Pad positions still get an embedding (id 0) and a position; the mask tells attention to ignore them.
    """

    def __init__(self, vocab_size: int, max_len: int, dim: int, *, rngs: nnx.Rngs):
        self.vocab_size = int(vocab_size)
        self.max_len = int(max_len)
        # N(0, 1) as PyTorch's nn.Embedding (the sequence's positional encoding is N(0, 1) too, PerAct).
        self.embed = nnx.Embed(self.vocab_size, dim, embedding_init=nnx.initializers.normal(1.0), rngs=rngs)
        self.pos = nnx.Param(0.02 * jax.random.normal(rngs.params(), (self.max_len, dim)))

    def __call__(self, ids: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        if ids.shape[-1] != self.max_len:
            raise ValueError(f"lang_ids must have length {self.max_len}, got shape {tuple(ids.shape)}")
        x = self.embed(ids) + self.pos[...]
        return x, mask.astype(bool)


@dataclasses.dataclass(frozen=True)
class TextFeatureTable:
    """Precomputed text features for S known sentences, aligned with a tokenizer.

    ids: (S, L) int32 the tokenizer's ids of each sentence (used to find a batch sentence's row);
    feats: (S, L, C_f) float32 features, zero beyond each sentence's own length L_s;
    mask: (S, L) bool, True on the first L_s positions.
    """

    sentences: tuple[str, ...]
    ids: np.ndarray
    feats: np.ndarray
    mask: np.ndarray

    @property
    def feat_dim(self) -> int:
        return int(self.feats.shape[-1])


def load_text_features(path: str | os.PathLike, tokenizer: Tokenizer) -> TextFeatureTable:
    """Loads a ``.npz`` of per-sentence token features: key = sentence, value (L_s, C_f) (or (C_f,) = one token).

    Every sentence of the file must tokenize with ``tokenizer`` (else UnknownWordError), have L_s <= max_len and
    the same C_f as the others (else ValueError); each tokenizer sentence missing from the file raises KeyError.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ValueError(f"text feature file {path!r} does not exist")
    with np.load(path, allow_pickle=False) as z:
        raw = {k: np.asarray(z[k], np.float32) for k in z.files}
    if not raw:
        raise ValueError(f"text feature file {path!r} holds no sentence")
    by_norm = {" ".join(split_words(k)): v for k, v in raw.items()}
    L = tokenizer.max_len
    dims = {(v if v.ndim == 2 else v[None]).shape[-1] for v in by_norm.values()}
    if len(dims) != 1:
        raise ValueError(f"text features in {path!r} have different widths {sorted(dims)}")
    (cf,) = dims
    sentences = tokenizer.sentences
    ids = np.zeros((len(sentences), L), np.int32)
    feats = np.zeros((len(sentences), L, cf), np.float32)
    mask = np.zeros((len(sentences), L), bool)
    for n, s in enumerate(sentences):
        key = " ".join(split_words(s))
        if key not in by_norm:
            raise KeyError(f"sentence {s!r} has no features in {path!r} ({len(by_norm)} sentences there)")
        f = by_norm[key]
        f = f[None] if f.ndim == 1 else f
        if f.ndim != 2 or f.shape[0] > L:
            raise ValueError(f"features of {s!r} have shape {f.shape}; need (L_s, C) with L_s <= max_len={L}")
        if not np.all(np.isfinite(f)):
            raise ValueError(f"features of {s!r} in {path!r} contain NaN or Inf")
        ids[n] = tokenizer.encode(s)[0]
        feats[n, : f.shape[0]] = f
        mask[n, : f.shape[0]] = True
    return TextFeatureTable(sentences=sentences, ids=ids, feats=feats, mask=mask)


class FrozenTable(nnx.Variable):
    """A non-trainable array carried in the model state (not an nnx.Param, so the optimiser never sees it)."""


class PrecomputedTextFeatures(nnx.Module):
    """The CLIP slot: looks up a sentence's precomputed token features and projects them to the token width.

    ids (B, L) int32, mask (B, L) -> (tokens (B, L, C), mask (B, L) bool). The row is found by comparing ``ids``
    with the table's token ids (exact match of the whole sequence); a sentence not in the table gets zero features
    and an all-False mask (the host-side check is :func:`load_text_features` / the tokenizer).
    """

    def __init__(self, table: TextFeatureTable, dim: int, *, rngs: nnx.Rngs):
        self.max_len = int(table.ids.shape[1])
        self.table_ids = FrozenTable(jnp.asarray(table.ids))
        self.table_feats = FrozenTable(jnp.asarray(table.feats))
        self.table_mask = FrozenTable(jnp.asarray(table.mask))
        self.proj = nnx.Linear(table.feat_dim, dim, kernel_init=fan_in_uniform, rngs=rngs)

    def __call__(self, ids: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        del mask  # the table's own per-sentence mask replaces the tokenizer's (feature length != word count)
        if ids.shape[-1] != self.max_len:
            raise ValueError(f"lang_ids must have length {self.max_len}, got shape {tuple(ids.shape)}")
        match = jnp.all(ids[:, None, :] == self.table_ids[...][None], axis=-1)  # (B, S)
        found = jnp.any(match, axis=-1)
        row = jnp.argmax(match, axis=-1)
        feats = jnp.where(found[:, None, None], self.table_feats[...][row], 0.0)
        m = self.table_mask[...][row] & found[:, None]
        return self.proj(feats), m
