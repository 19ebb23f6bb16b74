"""The MIL-NCE S3D text tower (Miech et al., HowTo100M), and its loader for released weights.

The released ``s3d_howto100m.pth`` holds the whole video-text model; the text tower's
parameters are the ones under ``text_module.``: ``word_embd`` (word2vec, 300-d), ``fc1``
(300 -> 2048) and ``fc2`` (2048 -> 512). ``s3d_dict.npy`` lists the vocabulary; word ``i`` of
the list has token id ``i + 1`` (id 0 is padding, and its embedding row takes part in the max,
as in the reference implementation).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from schemas import InputError

PREFIX = "text_module."
WORD_PATTERN = re.compile(r"[\w']+")


class S3DText(nn.Module):
    """Sentence -> 512-d embedding: word embeddings, fc1 + ReLU, max over words, fc2."""

    def __init__(
        self,
        vocabulary: Sequence[str],
        word_dim: int = 300,
        hidden_dim: int = 2048,
        out_dim: int = 512,
        max_words: int = 16,
    ):
        super().__init__()
        self.word_to_token = {word: i + 1 for i, word in enumerate(vocabulary)}
        self.max_words = max_words
        self.word_embd = nn.Embedding(len(vocabulary) + 1, word_dim)
        self.fc1 = nn.Linear(word_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, out_dim)

    def tokenize(self, sentences: Sequence[str]) -> torch.Tensor:
        """Sentences -> token ids [B, max_words]: lowercased words, unknown ones dropped."""
        ids = torch.zeros(len(sentences), self.max_words, dtype=torch.long)
        for row, sentence in enumerate(sentences):
            words = WORD_PATTERN.findall(str(sentence).lower())
            tokens = [self.word_to_token[w] for w in words if w in self.word_to_token]
            tokens = tokens[: self.max_words]
            ids[row, : len(tokens)] = torch.tensor(tokens, dtype=torch.long)
        return ids

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        """ids [B, max_words] int64 -> embeddings [B, out_dim] float32."""
        x = torch.relu(self.fc1(self.word_embd(ids)))  # [B, max_words, hidden]
        return self.fc2(x.max(dim=1).values)

    @torch.no_grad()
    def encode(self, sentences: Sequence[str]) -> np.ndarray:
        """Sentences -> float32 [B, out_dim]."""
        return self.forward(self.tokenize(sentences)).numpy().astype(np.float32)


def load_vocabulary(path: Path) -> list[str]:
    """The word list of ``s3d_dict.npy`` (a 1-d array of strings).

    The released file may be an object array, which numpy stores pickled: it is read by the
    restricted loader of ``features.safe_load`` (arrays and plain values only, no code run).
    """
    from pipeline.files.safe_load import load_object

    if not Path(path).is_file():
        raise InputError(path, "no such dictionary file", "dictionary")
    words = load_object(path)
    if not isinstance(words, np.ndarray):
        raise InputError(path, f"expected an array of words, found {type(words).__name__}", "words")
    if words.ndim != 1 or len(words) == 0:
        raise InputError(path, f"expected a 1-d list of words, got shape {words.shape}", "words")
    if words.dtype.kind not in "UO" or not all(isinstance(w, str) for w in words.tolist()):
        raise InputError(path, f"expected strings, found {words.dtype} values", "words")
    return words.tolist()


def text_state_dict(state: dict[str, torch.Tensor], path: Path) -> dict[str, torch.Tensor]:
    """The text tower's parameters: the ``text_module.`` keys unprefixed (or an unprefixed dict)."""
    if "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    prefixed = {k[len(PREFIX) :]: v for k, v in state.items() if k.startswith(PREFIX)}
    text = prefixed or state
    for key in ("word_embd.weight", "fc1.weight", "fc1.bias", "fc2.weight", "fc2.bias"):
        if key not in text:
            raise InputError(path, "missing text tower parameter", PREFIX + key)
    return {k: v for k, v in text.items() if k.split(".")[0] in ("word_embd", "fc1", "fc2")}


def load_s3d_text(weights: Path, dictionary: Path) -> S3DText:
    """Build the tower with the shapes the weights carry and load them (no pickled code run)."""
    if not Path(weights).is_file():
        raise InputError(weights, "no such weights file", "weights")
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a file it cannot read
        raise InputError(weights, f"not a torch state dict ({exc})", "weights") from exc
    text = text_state_dict(state, weights)
    vocabulary = load_vocabulary(dictionary)
    n_tokens, word_dim = text["word_embd.weight"].shape
    if n_tokens < len(vocabulary) + 1:
        raise InputError(
            dictionary,
            f"{len(vocabulary)} words but the weights embed only {n_tokens - 1}",
            "words",
        )
    hidden_dim, out_dim = text["fc1.weight"].shape[0], text["fc2.weight"].shape[0]
    model = S3DText(vocabulary, word_dim, hidden_dim, out_dim)
    # the released embedding table may hold more rows than the dictionary has words
    model.word_embd = nn.Embedding(n_tokens, word_dim)
    model.load_state_dict(text)
    return model.eval()
