"""The FAST action tokenizer: an orthonormal DCT-II along time, coefficients scaled and rounded
half to even, one character per coefficient (row-major over (T, D)), and a byte-level BPE.

Token ids equal the reference processor's (physical-intelligence/fast) bit for bit, except
where a scaled DCT coefficient is exactly a half-integer (step-like dims such as a 0/1 gripper):
there scipy's FFT and our matrix DCT can round off to different sides of the tie (< 0.1 % of
coefficients on such data, none on smooth data). ``save`` / ``load`` use the reference's
transformers-4.x file layout, so a tokenizer fitted by either side loads in the other. Unlike
the reference, a token sequence that does not decode is an error (or, with ``strict=False``, a
repaired chunk flagged invalid), never a silent all-zero action.
Chunks are expected normalised to about [−1, 1]; FAST does not normalise.
"""

from os import PathLike
from typing import Literal, final, overload

import numpy as np
import numpy.typing as npt

__all__ = ["FastTokenizer"]

_Path = str | PathLike[str]
_Tokens = list[list[int]]

@final
class FastTokenizer:
    """A fitted FAST tokenizer. Immutable; safe to share between threads."""

    @staticmethod
    def fit(chunks: npt.ArrayLike, scale: float = 10.0, vocab_size: int = 1024) -> FastTokenizer:
        """Fits ``min_token`` and the BPE to action chunks, as the reference's ``fit``.

        Args:
            chunks: (N, T, D) float32 or float64, any strides (copied to float64).
            scale: factor applied to the DCT coefficients before rounding.
            vocab_size: BPE vocabulary size (the trained vocabulary may hold one more entry).

        Returns:
            The tokenizer; ``time_horizon`` and ``action_dim`` record T and D.

        Raises:
            AbotError: wrong shape, no chunks, NaN/inf (naming chunk and element), scale not
                positive, or a coefficient range ``max − min`` above ``vocab_size``.
            TypeError: an array of a non-float dtype.
        """

    def encode(self, chunks: npt.ArrayLike) -> _Tokens:
        """Token ids of each chunk, in parallel without the GIL for large batches.

        Args:
            chunks: (N, T, D) or one chunk (T, D), float32 or float64.

        Returns:
            One list of ids per chunk (one list for a (T, D) input too).

        Raises:
            AbotError: wrong shape, NaN/inf, or coefficients the vocabulary cannot spell (the
                reference drops their bytes silently; here the chunk is named).
            TypeError: an array of a non-float dtype.
        """

    @overload
    def decode(
        self,
        tokens: _Tokens,
        time_horizon: int,
        action_dim: int,
        *,
        strict: Literal[True] = True,
    ) -> npt.NDArray[np.float64]: ...
    @overload
    def decode(
        self,
        tokens: _Tokens,
        time_horizon: int,
        action_dim: int,
        *,
        strict: Literal[False],
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]: ...
    @overload
    def decode(
        self, tokens: _Tokens, time_horizon: int, action_dim: int, *, strict: bool = True
    ) -> npt.NDArray[np.float64] | tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
        """Actions from token ids (the inverse DCT of the decoded coefficients).

        Args:
            tokens: one sequence of int ids per chunk (lists, tuples or int arrays).
            time_horizon: T of every chunk (the tokens do not carry it).
            action_dim: D of every chunk.
            strict: raise on the first chunk that does not decode (default); with False,
                skip unknown ids and invalid bytes, zero-pad or truncate to T·D instead.

        Returns:
            Strict: actions (N, T, D) float64. Relaxed: ``(actions, valid)`` with ``valid``
            (N,) bool, True exactly where strict decoding succeeds (with the same values).

        Raises:
            AbotError: T or D below 1; strict only: a chunk whose ids are negative or outside
                the vocabulary, whose bytes are not UTF-8, or that decodes to other than T·D
                coefficients (the message names the chunk and the fault).
            TypeError: tokens that are not sequences of ints.
        """

    def save(self, directory: _Path) -> None:
        """Writes processor_config.json, tokenizer.json, tokenizer_config.json and
        special_tokens_map.json (the reference's layout) into ``directory``, creating it.

        Raises:
            AbotError: a file that cannot be written (naming it).
        """

    @staticmethod
    def load(directory: _Path) -> FastTokenizer:
        """Reads a tokenizer saved by :meth:`save` or by the reference processor; the tokenizer
        files may also sit in ``bpe_tokenizer/`` (the transformers ≥ 5 layout).

        Raises:
            AbotError: a missing, unreadable or corrupt file, a missing or invalid field, or a
                tokenizer that is not a byte-level BPE; the message names the file.
        """

    @property
    def scale(self) -> float:
        """The factor applied to DCT coefficients before rounding."""

    @property
    def vocab_size(self) -> int:
        """The vocabulary size asked for at fit."""

    @property
    def min_token(self) -> int:
        """The smallest rounded scaled coefficient seen at fit (character 0 stands for it)."""

    @property
    def time_horizon(self) -> int | None:
        """T of the chunks seen at fit; None for a reference file that did not record it."""

    @property
    def action_dim(self) -> int | None:
        """D of the chunks seen at fit; None for a reference file that did not record it."""

    @property
    def bpe_vocab_size(self) -> int:
        """Number of ids the BPE knows: valid ids are ``0 .. bpe_vocab_size - 1``."""
