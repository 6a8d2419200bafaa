"""An independent FAST action tokenizer written from shared/reference/facts.md § 3, the peer that
tests/test_fast.py and benches/bench_fast.py compare ``abot_core.fast`` against.

It follows the reference processor (physical-intelligence/fast) step by step: scipy's orthonormal
DCT-II along time, numpy rounding (half to even), a byte-level BPE from the ``tokenizers``
package, and the transformers-4.x file layout. Its decode keeps the reference's failure mode on
purpose (zeros, plus a flag here so that tests can see it) because that is what ours is checked
against. ``synthetic_chunks`` makes the realistic trajectories both files use.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from scipy.fft import dct, idct
from tokenizers import Tokenizer, decoders, pre_tokenizers, processors, trainers
from tokenizers.models import BPE

PROCESSOR_CLASS = "UniversalActionProcessor"


def byte_level_bpe() -> Tokenizer:
    """The untrained tokenizer of the reference (what ``ByteLevelBPETokenizer()`` builds)."""
    tok = Tokenizer(BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(
        add_prefix_space=False, trim_offsets=True, use_regex=True
    )
    tok.decoder = decoders.ByteLevel()
    # ByteLevelBPETokenizer's default; offsets only, the ids do not depend on it.
    tok.post_processor = processors.ByteLevel(trim_offsets=False)
    return tok


def _coefficients(chunks: np.ndarray, scale: float) -> np.ndarray:
    # (N, T, D) -> rounded scaled DCT coefficients (N, T, D)
    return np.around(dct(chunks, axis=1, norm="ortho") * scale)


def _to_text(row: np.ndarray) -> str:
    return "".join(map(chr, row.astype(int)))


class ReferenceFast:
    """The reference processor's arithmetic and file layout, with explicit T and D in decode."""

    def __init__(
        self,
        tokenizer: Tokenizer,
        *,
        scale: float = 10.0,
        vocab_size: int = 1024,
        min_token: int = 0,
        time_horizon: int | None = None,
        action_dim: int | None = None,
    ) -> None:
        self.tokenizer = tokenizer
        self.scale = scale
        self.vocab_size = vocab_size
        self.min_token = min_token
        self.time_horizon = time_horizon
        self.action_dim = action_dim

    @classmethod
    def fit(cls, chunks: np.ndarray, scale: float = 10.0, vocab_size: int = 1024) -> ReferenceFast:
        chunks = np.asarray(chunks, dtype=np.float64)  # (N, T, D)
        coeffs = _coefficients(chunks, scale).reshape(len(chunks), -1)
        max_token, min_token = int(coeffs.max()), int(coeffs.min())
        if max_token - min_token > vocab_size:
            raise ValueError(f"range {max_token - min_token} exceeds vocab_size {vocab_size}")

        def texts() -> Iterator[str]:
            for row in coeffs:
                yield _to_text(row - min_token)

        tok = byte_level_bpe()
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size,
            min_frequency=2,
            show_progress=False,
            special_tokens=[],
            initial_alphabet=[chr(i) for i in range(max_token - min_token + 1)],
            max_token_length=10000,
        )
        tok.train_from_iterator(texts(), trainer=trainer)
        _, t, d = chunks.shape
        return cls(
            tok,
            scale=scale,
            vocab_size=vocab_size,
            min_token=min_token,
            time_horizon=t,
            action_dim=d,
        )

    def _texts(self, chunks: np.ndarray) -> list[str]:
        chunks = np.asarray(chunks, dtype=np.float64)
        if chunks.ndim == 2:
            chunks = chunks[None]
        coeffs = _coefficients(chunks, self.scale).reshape(len(chunks), -1)
        return [_to_text(np.maximum(row - self.min_token, 0)) for row in coeffs]

    def encode(self, chunks: np.ndarray) -> list[list[int]]:
        """Batched through ``encode_batch`` (parallel Rust inside ``tokenizers``)."""
        return [e.ids for e in self.tokenizer.encode_batch(self._texts(chunks))]

    def encode_per_chunk(self, chunks: np.ndarray) -> list[list[int]]:
        """One tokenizer call per chunk, as the reference processor's ``__call__`` loops (it
        goes through transformers' wrapper, which only adds time to this)."""
        return [self.tokenizer.encode(text).ids for text in self._texts(chunks)]

    def decode(
        self, tokens: Sequence[Sequence[int]], time_horizon: int, action_dim: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Actions (N, T, D) and whether each chunk decoded; a failed chunk is all zeros."""
        out, ok = [], []
        for ids in tokens:
            try:
                text = self.tokenizer.decode(list(ids), skip_special_tokens=False)
                coeff = np.array([ord(c) for c in text], dtype=np.float64) + self.min_token
                coeff = coeff.reshape(time_horizon, action_dim)
                ok.append(True)
            except Exception:
                coeff = np.zeros((time_horizon, action_dim))
                ok.append(False)
            out.append(idct(coeff / self.scale, axis=0, norm="ortho"))
        return np.stack(out), np.array(ok)

    def save(self, directory: str | Path) -> None:
        path = Path(directory)
        path.mkdir(parents=True, exist_ok=True)
        config = {
            "action_dim": self.action_dim,
            "min_token": self.min_token,
            "processor_class": PROCESSOR_CLASS,
            "scale": self.scale,
            "time_horizon": self.time_horizon,
            "vocab_size": self.vocab_size,
        }
        (path / "processor_config.json").write_text(json.dumps(config, indent=2) + "\n")
        self.tokenizer.save(str(path / "tokenizer.json"))
        tok_config = {
            "added_tokens_decoder": {},
            "clean_up_tokenization_spaces": False,
            "extra_special_tokens": {},
            "model_max_length": 1000000000000000019884624838656,
            "processor_class": PROCESSOR_CLASS,
            "tokenizer_class": "PreTrainedTokenizerFast",
        }
        (path / "tokenizer_config.json").write_text(json.dumps(tok_config, indent=2) + "\n")
        (path / "special_tokens_map.json").write_text("{}\n")

    @classmethod
    def load(cls, directory: str | Path) -> ReferenceFast:
        path = Path(directory)
        config = json.loads((path / "processor_config.json").read_text())
        return cls(
            Tokenizer.from_file(str(path / "tokenizer.json")),
            scale=config["scale"],
            vocab_size=config["vocab_size"],
            min_token=config["min_token"],
            time_horizon=config.get("time_horizon"),
            action_dim=config.get("action_dim"),
        )


def synthetic_chunks(n: int, t: int, d: int, seed: int = 0) -> np.ndarray:
    """Realistic normalised action chunks (n, t, d): smooth motion on every dim but the last,
    which is a gripper that steps between open and closed; values in about [−1, 1]."""
    rng = np.random.default_rng(seed)
    time = np.linspace(0.0, 1.0, t)[None, :, None]  # (1, t, 1)
    k = 4  # harmonics per dim
    amp = rng.normal(0.0, 1.0, (n, 1, d, k)) / (1.0 + np.arange(k)) ** 1.5
    freq = rng.uniform(0.2, 2.5, (n, 1, d, k)) * (1 + np.arange(k))
    phase = rng.uniform(0.0, 2 * np.pi, (n, 1, d, k))
    motion = (amp * np.sin(2 * np.pi * freq * time[..., None] + phase)).sum(-1)
    motion += rng.normal(0.0, 0.3, (n, 1, d)) + rng.normal(0.0, 0.01, (n, t, d))
    # Gripper: open (−1) or closed (+1), switching at most once, at a random step.
    start = rng.integers(0, 2, n) * 2.0 - 1.0
    switch = rng.integers(0, 2 * t, n)
    steps = np.arange(t)[None, :]
    grip = np.where(steps < switch[:, None], start[:, None], -start[:, None])
    motion[..., -1] = grip
    # openpi's normalisation: each dim's q01..q99 over the data set to [−1, 1], no clip.
    q01, q99 = np.quantile(motion[..., :-1], [0.01, 0.99], axis=(0, 1))
    motion[..., :-1] = 2.0 * (motion[..., :-1] - q01) / np.maximum(q99 - q01, 1e-9) - 1.0
    return motion
